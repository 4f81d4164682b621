"""The first step's partials of the backstepping design by the analytic chain rule:
``d alpha_1 / d x_1`` and ``omega_1`` without forward-mode AD through the step, only
through the user's small bound functions ``gbar_1`` and ``U`` (:func:`torch.func.jvp`).

Step 1 (:meth:`AdaptiveBackstepping._chain` with i = 0; Ge eqs. 4, 21, 26, 29):
``z = x_1 - y_d``, ``z_s = p z + 1 - p``, ``Z = (x_1, y_d, y_d')``,
``k = (1 + sum_q w_q gbar_1(th_q z + y_d)) / eps_0 + c_U I_1 / z_s^2``,
``alpha_1 = s_1 p [-k z - U_1(x) / z_s - nn W_1^T S(Z)] / gbar_1(x_1)``. Two directions,
carried as the last axis (m = 2) of every tangent: ``e_{x_1}`` and the omega direction
``(x: 0, y_d: y_d', y_d': y_d'', W_1: W_1', I_1: I_1')`` (the same directions as the
forward-mode reference :meth:`AdaptiveBackstepping._partials`). The RBF layer
(``s_k = exp(-|Z - mu_k|^2 / eta_k^2)``) has ``d s_k / dZ = -2 (Z - mu_k) / eta_k^2 s_k``,
so ``d(W^T S)/dZ = -2 [(sum_k W_k s_k / eta_k^2) Z - (W s / eta^2)^T mu]``: one product
with the centres, no per-node tangent. ``p`` is piecewise constant (zero derivative, as
in the reference); ``I_1`` enters through ``clamp_min(0)`` (derivative ``1[I_1 >= 0]``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from torchdnn.identifiers.rbf import RBFNetwork


def rbf_gradient(net: RBFNetwork, Z: Tensor, S: Tensor, W: Tensor) -> Tensor:
    """The gradient in ``Z`` (B, d) of ``W^T S(Z)`` for per-sample weights ``W`` (B, N),
    given the basis ``S = S(Z)`` (B, N) (module docstring)."""
    wse = W * S / net.widths.to(Z.dtype) ** 2
    return -2 * (wse.sum(-1, keepdim=True) * Z - wse @ net.centres.to(Z.dtype))


def _jvp(fn, primal: Tensor, tangent: Tensor) -> Tensor:
    return torch.func.jvp(fn, (primal,), (tangent,))[1]


def first_step_partials(ctrl, leaves: Sequence[Tensor], const: dict, dW1: Tensor,
                        step: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
    """``d alpha_1 / d x_1`` (B, 1) and ``omega_1`` (B,) of ``ctrl``
    (:class:`~torchdnn.control.backstepping.AdaptiveBackstepping`) at ``leaves = (x, x_d,
    W_1..W_n, I)`` with its per-sample ``const``, ``dW1 = W_1'`` (B, l_1) and the values
    of step 1 ``step`` (``z``, ``p``, ``z_safe``, ``Z``, ``S``, ``arg``, ``k``, ``U``,
    ``bracket``, ``gbar``, from :meth:`~AdaptiveBackstepping._chain`): equal to
    ``ctrl._partials(0, ...)`` up to round-off (module docstring)."""
    x, xd, W, I = leaves[0], leaves[1], leaves[2], leaves[-1]
    dtype = x.dtype
    # columns by select, (B,) -> (B, 1) by unsqueeze: one traced operation each
    first = lambda v: v.select(1, 0)  # noqa: E731
    col = lambda v: v.unsqueeze(1)  # noqa: E731
    yd1, yd2 = xd.select(1, 1), xd.select(1, 2)
    zero, one = yd1 * 0, yd1 * 0 + 1
    eps0, c_u, use_nn = first(const["eps0"]), first(const["c_u"]), first(const["use_nn"])
    dI1, I1 = first(const["dI"]), first(I)
    th, thw = ctrl.theta.to(dtype), ctrl.theta_w.to(dtype)
    z, p, zs, k, bracket, gb = (step[key] for key in ("z", "p", "z_safe", "k", "bracket",
                                                      "gbar"))
    dz = torch.stack([one, -yd1], -1)  # (B, 2): e_x1, omega
    dzs = col(p) * dz
    # gain: the Gauss-Legendre integral of gbar_1 along th z + y_d (eq. 26)
    arg = step["arg"]  # (B, q, 1)
    darg = torch.stack([th * col(one), (1 - th) * col(yd1)]).unsqueeze(-1)  # (2, B, q, 1)
    dgint = (_jvp(ctrl.gbar[0], torch.stack([arg, arg]), darg) @ thw).T  # (B, 2)
    Ic = I1.clamp_min(0)
    dIc = torch.stack([zero, dI1 * (I1 >= 0).to(dtype)], -1)
    dk = dgint / col(eps0) + col(c_u) * (dIc / col(zs) ** 2 - 2 * col(Ic / zs ** 3) * dzs)
    # U_1(x) and gbar_1(x_1): functions of x only (zero along omega)
    # (fresh tensors, not views of x: dynamo refuses a jvp whose primal is a view)
    x1 = x.narrow(1, 0, 1)
    e1 = x1 * 0 + 1
    ex = torch.cat([e1, x.narrow(1, 1, ctrl.n - 1) * 0], -1)
    dU1 = torch.stack([first(_jvp(ctrl.U, x, ex)), zero], -1)
    dgb = torch.stack([_jvp(ctrl.gbar[0], x1.clone(), e1), zero], -1)
    dbracket = -(dk * col(z) + col(k) * dz) - (dU1 / col(zs) - col(step["U"] / zs ** 2) * dzs)
    if ctrl._nn_on:
        S = step["S"]
        grad = rbf_gradient(ctrl.nets[0], step["Z"], S, W)
        dws = torch.stack([first(grad), grad.select(1, 1) * yd1 + grad.select(1, 2) * yd2
                           + (dW1 * S).sum(-1)], -1)
        dbracket = dbracket - dws * col(use_nn)
    scale = ctrl.sign[0] * p
    dalpha = col(scale) * (dbracket / col(gb) - col(bracket / gb ** 2) * dgb)
    return dalpha.narrow(1, 0, 1), dalpha.select(1, 1)
