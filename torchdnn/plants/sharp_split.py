"""The column's steady state in the sharp-split limit (component 1 only on top, component 5
only at the bottom): outputs, cut and the residual of the component balances, under
constant molar overflow (book ch. 10; ours, see :mod:`torchdnn.plants.distillation`)."""

from __future__ import annotations

import torch
from torch import Tensor


def _z5(z) -> Tensor:
    z = torch.as_tensor(z, dtype=torch.float64)
    if z.shape != (5,) or (z < 0).any() or abs(float(z.sum()) - 1) > 1e-12:
        raise ValueError(f"z: expected 5 feed fractions >= 0 summing to 1, got {z.tolist()}")
    return z


def sharp_split_outputs(z, cut) -> Tensor:
    """Outputs ``y = (x_{15,5}, x_{1,1})`` of the column at steady state when component 1
    leaves only with the distillate and component 5 only with the bottoms (component
    balances of the whole column, book 10.1 summed over the stages at steady state).

    With Table 1 this is what the column does for any internal flows >= 0.5 mol/s:
    ``K_5 = p_5 / P ~ 3e-6`` at 600 R and ``3e-4`` at the reboiler (670 R), ``K_1 ~ 60``
    at 600 R and ``300`` at the reboiler, so the rectifying section washes comp. 5 down
    and the stripping section boils comp. 1 up (measured leakage at R_L, R_V >= 0.5:
    ``x_{1,5} < 1e-20``, ``x_{15,1} < 1e-8``;
    tests/studies/column/test_reachable_set_points.py). Then ``D x_{1,1} = z_1 F`` and
    ``B x_{15,5} = z_5 F``, i.e. with the cut ``d = D / F``::

        x_{1,1} = min(1, z_1 / d),   x_{15,5} = min(1, z_5 / (1 - d))

    so that ``z_1 / x_{1,1} + z_5 / x_{15,5} = 1`` where neither is pure: both outputs are
    functions of the ONE variable ``d``; (R_L, R_V) move along this curve only.
    (Where ``d < z_1`` the top is pure comp. 1 and the surplus leaves at the bottom; there
    ``x_{15,5}`` is still ``z_5 / (1 - d)``; likewise for ``d > 1 - z_5``.)

    ``z`` (5,) overall feed composition (for ``vapour_feed="equilibrium"`` use the mixed
    feed ``(L_f z + V_f y_F) / F``); ``cut`` D/F, any shape, in (0, 1).
    Returns (..., 2) in the plant's output order (x_{15,5}, x_{1,1})."""
    zt = _z5(z)
    d = torch.as_tensor(cut, dtype=torch.float64)
    if not bool(((d > 0) & (d < 1)).all()):
        raise ValueError(f"cut: expected D/F in (0, 1), got {cut}")
    x11 = torch.clamp(zt[0] / d, max=1.0)
    x155 = torch.clamp(zt[4] / (1 - d), max=1.0)
    return torch.stack([x155, x11], -1)


def sharp_split_cut(u, feed) -> Tensor:
    """Cut ``D / F`` at steady state under constant molar overflow (``enthalpy="equimolar"``):
    ``V_2 = R_V + V_f`` (vapour constant, plus the vapour feed on the feed stage), so
    ``D = V_2 - R_L = R_V + V_f - R_L`` and ``F = L_f + V_f``. ``u`` (..., 2) = (R_L, R_V),
    ``feed`` (..., 2) = (L_f, V_f), mol/s."""
    u, feed = torch.as_tensor(u, dtype=torch.float64), torch.as_tensor(feed, dtype=torch.float64)
    if u.shape[-1] != 2 or feed.shape[-1] != 2:
        raise ValueError(f"u, feed: expected (..., 2), got {tuple(u.shape)}, {tuple(feed.shape)}")
    return (u[..., 1] + feed[..., 1] - u[..., 0]) / (feed[..., 0] + feed[..., 1])


def nearest_sharp_split(z, y_ref, *, points: int = 200001) -> tuple[Tensor, Tensor]:
    """The attainable output closest (Euclidean, mole fractions) to the set point
    ``y_ref`` (..., 2) = (x_{15,5}*, x_{1,1}*): the point of :func:`sharp_split_outputs`
    over ``d`` in (0, 1) nearest to it. A dense grid of ``points`` cuts (spacing 5e-6,
    so the distance is exact to ~1e-10) refined by one parabolic step.

    Returns ``(y_reach (..., 2), cut (...))``. ``y_ref`` on the curve returns itself."""
    if points < 101:
        raise ValueError(f"points: expected >= 101, got {points}")
    yr = torch.as_tensor(y_ref, dtype=torch.float64)
    if yr.shape[-1] != 2:
        raise ValueError(f"y_ref: expected (..., 2) = (x155*, x11*), got {tuple(yr.shape)}")
    d = torch.linspace(0.0, 1.0, points + 2, dtype=torch.float64)[1:-1]
    curve = sharp_split_outputs(z, d)                              # (K, 2)
    dist2 = ((curve - yr.unsqueeze(-2)) ** 2).sum(-1)              # (..., K)
    k = dist2.argmin(-1).clamp(1, points - 2)
    h = float(d[1] - d[0])
    f0, f1, f2 = (dist2.gather(-1, (k + j).unsqueeze(-1)).squeeze(-1) for j in (-1, 0, 1))
    den = f0 - 2 * f1 + f2
    shift = torch.where(den > 0, 0.5 * (f0 - f2) / den.clamp_min(1e-300), torch.zeros_like(den))
    best = d[k] + h * shift.clamp(-1, 1)
    return sharp_split_outputs(z, best), best


def sharp_split_residual(z, y) -> Tensor:
    """``z_1 / x_{1,1} + z_5 / x_{15,5} - 1`` for outputs ``y`` (..., 2) = (x_{15,5},
    x_{1,1}): 0 on the sharp-split curve; > 0 needs comp. 1 in the bottoms or comp. 5 in
    the distillate (leakage, which Table 1 allows only at near-zero internal flows);
    < 0 violates the component balances (more of a component out than in)."""
    zt = _z5(z)
    y = torch.as_tensor(y, dtype=torch.float64)
    return zt[0] / y[..., 1] + zt[4] / y[..., 0] - 1
