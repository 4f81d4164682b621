"""The order-2 backstepping design in closed form (Ge, Hong & Lee eqs. 4, 21, 26, 29, 33,
34; :mod:`torchdnn.control.backstepping`): the same maths as
:meth:`AdaptiveBackstepping.design <torchdnn.control.backstepping.AdaptiveBackstepping.design>`
with ``partials="analytic"`` (:mod:`torchdnn.control.backstepping_partials`), written
for n = 2 only, as few tensor operations as it takes, for the fused step
(:mod:`torchdnn.control.backstepping_fused`): no loop over steps, no per-call
constants, one forward-mode derivative (of ``gbar_1`` at the quadrature nodes and at
``x_1`` at once) and the derivative of ``U_1`` in closed form (constant ``rho``:
``dU_1/dx_1 = rho_11^2 x_1``).

Step 1 carries its two partial directions ``e_{x_1}`` and omega
(``x: 0, y_d: y_d', y_d': y_d'', W_1: W_1', I_1: I_1'``) as pairs of (B,) tensors;
``d(th z + y_d) = th`` along ``e_{x_1}`` and ``(1 - th) y_d'`` along omega. Equal to
the design to round-off (``tests/control/test_backstepping_fused.py``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.control.backstepping import AdaptiveBackstepping
from torchdnn.control.backstepping_partials import rbf_gradient


class ClosedFormDesign2(torch.nn.Module):
    """``forward(x, xd, dx, W1, W2, I, dI)`` -> ``(z, p, k, alpha, dW1, dW2)`` of the
    order-2 controller ``ctrl`` (shapes as in :meth:`AdaptiveBackstepping.design`:
    ``x`` (B, 2), ``xd`` (1 or B, >= 3), ``dx`` (B, 1), ``W_i`` (B, l_i), ``I``, ``dI``
    (B, 2); ``z``, ``p``, ``k``, ``alpha`` (B, 2))."""

    def __init__(self, ctrl: AdaptiveBackstepping):
        super().__init__()
        if ctrl.n != 2:
            raise ValueError(f"ctrl: expected order n = 2, got {ctrl.n}")
        if ctrl.rho2 is None:
            raise ValueError("ctrl: the closed form needs constant rho bounds")
        self.ctrl = ctrl
        self.nn_on = bool(ctrl.use_nn.any())
        self.s1, self.s2 = float(ctrl.sign[0]), float(ctrl.sign[1])
        self.rho11 = float(ctrl.rho2[0, 0])
        for name in ("gamma", "sigma", "eps0", "c_z", "W0"):
            self.register_buffer(name, getattr(ctrl, name).clone())
        self.register_buffer("c_u", ctrl.c_u * ctrl.compensate[:, None])
        self.register_buffer("use_nn", ctrl.use_nn.clone())
        # the centres as (d, N) and 1 / eta^2 as (N,): every loop over the nodes then
        # reads contiguous memory (a compiled loop vectorises over the nodes, not the batch)
        for i, net in enumerate(ctrl.nets):
            self.register_buffer(f"cT{i}", net.centres.T.contiguous())
            self.register_buffer(f"iw{i}", 1.0 / net.widths ** 2)

    def basis(self, i: int, Z: Tensor) -> Tensor:
        """``S(Z)`` (B, N) of step ``i``'s network (:meth:`RBFNetwork.basis`, the squared
        distance summed over the d inputs one by one)."""
        cT = getattr(self, f"cT{i}").to(Z.dtype)
        d2 = (Z.narrow(1, 0, 1) - cT.narrow(0, 0, 1)) ** 2
        for j in range(1, cT.shape[0]):
            d2 = d2 + (Z.narrow(1, j, 1) - cT.narrow(0, j, 1)) ** 2
        return torch.exp(-d2 * getattr(self, f"iw{i}").to(Z.dtype))

    def forward(self, x: Tensor, xd: Tensor, dx: Tensor, W1: Tensor, W2: Tensor, I: Tensor,
                dI: Tensor):
        ctrl = self.ctrl
        q = ctrl._nodes
        th, thw = ctrl.theta.to(x.dtype), ctrl.theta_w.to(x.dtype)
        gamma, sigma, eps0, c_z, W0, c_u, nn = (
            getattr(self, k).to(x.dtype) for k in ("gamma", "sigma", "eps0", "c_z", "W0",
                                                   "c_u", "use_nn"))
        x1, x2 = x.select(1, 0), x.select(1, 1)
        yd0, yd1, yd2 = (xd.select(1, j) for j in range(3))
        I1, I2 = I.select(1, 0), I.select(1, 1)
        U = ctrl.U(x)
        U1, U2 = U.select(1, 0), U.select(1, 1)
        # ---- step 1 (eqs. 4, 21, 26, 29)
        z1 = x1 - yd0
        p1 = (z1.abs() >= c_z.select(1, 0)).to(x.dtype)
        zs1 = z1 * p1 + (1 - p1)
        Z1 = torch.stack([x1, yd0.expand_as(x1), yd1.expand_as(x1)], -1)
        S1 = self.basis(0, Z1)
        nodes = th * z1.unsqueeze(1) + yd0.unsqueeze(1)  # (B, q)
        pts = torch.cat([nodes, x1.unsqueeze(1)], 1).unsqueeze(-1)  # (B, q + 1, 1)
        g, dg = torch.func.jvp(ctrl.gbar[0], (pts,), (torch.ones_like(pts),))  # type: ignore[misc]  # 2
        gq, dgq = g.narrow(1, 0, q), dg.narrow(1, 0, q) * thw
        gb1, dgb1 = g.select(1, q), dg.select(1, q)
        e0, c1u = eps0.select(1, 0), c_u.select(1, 0)
        Ic1 = I1.clamp_min(0)
        k1 = (1 + (gq * thw).sum(-1)) / e0 + Ic1 * c1u / zs1 ** 2
        br1 = -k1 * z1 - U1 / zs1
        if self.nn_on:
            br1 = br1 - (W1 * S1).sum(-1) * nn
        alpha1 = (self.s1 * p1) * br1 / gb1
        dW1 = ((p1 * nn) * gamma.select(1, 0)).unsqueeze(1) * (
            S1 * z1.unsqueeze(1) - sigma.narrow(1, 0, 1) * (W1 - W0.narrow(1, 0, 1)))
        # ---- step 1's partials: along e_x1 (a) and omega (b)
        dz_b = -yd1
        dzs_a, dzs_b = p1, p1 * dz_b
        dk_a = (dgq * th).sum(-1) / e0 - c1u * 2 * Ic1 / zs1 ** 3 * dzs_a
        dk_b = (dgq * (1 - th)).sum(-1) * yd1 / e0 + c1u * (
            dI.select(1, 0) * (I1 >= 0).to(x.dtype) / zs1 ** 2 - 2 * Ic1 / zs1 ** 3 * dzs_b)
        Uz = U1 / zs1 ** 2
        dbr_a = -(dk_a * z1 + k1) - (self.rho11 * x1 / zs1 - Uz * dzs_a)
        dbr_b = -(dk_b * z1 + k1 * dz_b) + Uz * dzs_b
        if self.nn_on:
            grad = rbf_gradient(ctrl.nets[0], Z1, S1, W1)
            dbr_a = dbr_a - grad.select(1, 0) * nn
            dbr_b = dbr_b - (grad.select(1, 1) * yd1 + grad.select(1, 2) * yd2
                             + (dW1 * S1).sum(-1)) * nn
        scale = self.s1 * p1 / gb1
        da1 = scale * (dbr_a - br1 / gb1 * dgb1)
        om1 = scale * dbr_b
        # ---- step 2 (eqs. 33, 34; alpha_2 = u)
        z2 = x2 - alpha1
        p2 = (z2.abs() >= c_z.select(1, 1)).to(x.dtype)
        zs2 = z2 * p2 + (1 - p2)
        Z2 = torch.stack([x1, x2, dx.select(1, 0), alpha1, da1, om1], -1)
        S2 = self.basis(1, Z2)
        arg2 = torch.stack([x1.unsqueeze(1).expand(-1, q),
                            th * z2.unsqueeze(1) + alpha1.unsqueeze(1)], -1)  # (B, q, 2)
        k2 = (1 + (ctrl.gbar[1](arg2) * thw).sum(-1)) / eps0.select(1, 1) \
            + I2.clamp_min(0) * c_u.select(1, 1) / zs2 ** 2
        br2 = -(self.s1 * gb1 * z1) - k2 * z2 - U2 / zs2
        if self.nn_on:
            br2 = br2 - (W2 * S2).sum(-1) * nn
        u = (self.s2 * p2) * br2 / ctrl.gbar[1](x)
        dW2 = ((p2 * nn) * gamma.select(1, 1)).unsqueeze(1) * (
            S2 * z2.unsqueeze(1) - sigma.narrow(1, 1, 1) * (W2 - W0.narrow(1, 1, 1)))
        pair = lambda a, b: torch.stack([a, b], -1)  # noqa: E731
        return pair(z1, z2), pair(p1, p2), pair(k1, k2), pair(alpha1, u), dW1, dW2
