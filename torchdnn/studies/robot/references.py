"""References of the two-link arm experiments (book 8.5.2)."""

from __future__ import annotations

import torch

from torchdnn.sim.component import Component


class NeuroRobotReference(Component):
    """8.5.2 references: link 1 ``a1 sin(w1 t)`` (smooth), link 2 a square wave of +-amp2
    starting at -amp2 and switching at ``switches`` (s), each jump smoothed by a sigmoid of
    time constant ``smooth`` (s) (book 10.21), so that ``q*''`` (peak ``0.38 amp2 /
    smooth^2``) and the feedforward of 6.9 stay finite.

    Outputs ``x = (q*, q*')`` (4,), ``dx = (q*', q*'')`` (4,) and ``x_pd = (q*, 0)`` (4,)
    for the warm-up PD ``tau = -Kp (q - q*) - Kd q'`` (book 8.5.2)."""

    switches: torch.Tensor
    jumps: torch.Tensor

    output_names = ("x", "dx", "x_pd")
    feedthrough = ()

    def __init__(self, switches, *, a1: float = 0.5, w1: float = 1.0, amp2: float = 2.0,
                 smooth: float = 0.1):
        super().__init__()
        if not smooth > 0:
            raise ValueError(f"smooth: expected > 0 s, got {smooth}")
        sw = torch.as_tensor(list(switches), dtype=torch.float64)
        self.register_buffer("switches", sw)
        self.a1, self.w1, self.amp2, self.smooth = float(a1), float(w1), float(amp2), \
            float(smooth)
        # jump k: +2 amp2 for even k (from -amp2 up), -2 amp2 for odd k
        self.register_buffer("jumps", 2 * self.amp2 * (-1.0) ** torch.arange(
            len(sw), dtype=torch.float64))

    def outputs(self, t, state, inputs):
        sw, s, jump = self.switches.to(t.dtype), self.smooth, self.jumps.to(t.dtype)
        w = torch.sigmoid((t - sw) / s)
        x2 = -self.amp2 + (jump * w).sum()
        dx2 = (jump * w * (1 - w) / s).sum()
        ddx2 = (jump * w * (1 - w) * (1 - 2 * w) / s**2).sum()
        wt = self.w1 * t
        x1, dx1 = self.a1 * torch.sin(wt), self.a1 * self.w1 * torch.cos(wt)
        ddx1 = -self.a1 * self.w1**2 * torch.sin(wt)
        x = torch.stack([x1, x2, dx1, dx2]).unsqueeze(0)
        return {"x": x, "dx": torch.stack([dx1, dx2, ddx1, ddx2]).unsqueeze(0),
                "x_pd": torch.cat([x[:, :2], torch.zeros_like(x[:, :2])], -1)}


__all__ = ["NeuroRobotReference"]
