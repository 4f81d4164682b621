"""Adaptive NN backstepping for strict-feedback systems with unknown delays (Ge, Hong & Lee
2003, eqs. 4-41; ``docs/theory/backstepping.md``).

Plant (Ge eq. 1, :class:`~torchdnn.plants.delay.StrictFeedbackDelayPlant`)
``x_i' = g_i(xbar_i) x_{i+1} + f_i(xbar_i) + h_i(xbar_i(t - tau_i))``, ``x_n' = g_n u + ...``;
``y = x1`` tracks ``y_d``. The controller knows only the bounds of A2.2-A2.5
(:class:`DelayBounds`): the sign of ``g_i``, ``0 < g_i0 <= |g_i| <= gbar_i(xbar_i)``,
``|h_i(xbar_i)| <= sum_j |x_j| rho_ij(xbar_i)`` and ``tau_i <= tau_max``.

Step i (1-based, ``alpha_0 = y_d``, ``omega_0 = y_d'``, ``s_i = sign g_i``):

* ``z_i = x_i - alpha_{i-1}``, practical switch ``p(z) = 1 if |z| >= c_z else 0`` (eq. 4);
* NN input (eqs. 21, 33, 39; ``Z_i`` in R^{3i}):
  ``Z_i = (xbar_i, xbar_{i-1}', alpha_{i-1}, d alpha_{i-1}/d x_1..x_{i-1}, omega_{i-1})``,
  ``Z_1 = (x1, y_d, y_d')``;
* ``U_i(x) = 1/2 sum_{j<=i} x_j^2 rho_ij^2(xbar_i)`` (eq. 9);
* ``alpha_i = s_i p(z_i) / gbar_i(xbar_i) [-s_{i-1} gbar_{i-1} z_{i-1} - k_i z_i
  - W_i^T S(Z_i) - U_i(x) / z_i]`` (eqs. 21, 33, 39; the coupling term is absent for
  i = 1; ``alpha_n = u``);
* weights (eqs. 29, 34, 40): ``W_i' = p(z_i) Gamma_i [S(Z_i) z_i - sigma_i (W_i - W_i0)]``;
* gains (eqs. 26, 35, 41, derived below):
  ``k_i = (1/eps_i0) [1 + int_0^1 gbar_i(xbar_{i-1}, th z_i + alpha_{i-1}) dth]
  + c_Ui I_i(t) / z_i^2``, ``I_i(t) = int_{t - tau_max}^t U_i(x(s)) ds``,
  ``c_Ui = 1/eps_i0`` (default, the paper's proof) or a given constant (1: the form
  printed in the notes, ``docs/theory/backstepping.md``; both agree at eps_i0 = 1).

**Derivation of the gain from eqs. 12-16 (the printed 26/35/41 are garbled).** With the
weighting ``alpha_i = gbar_i`` the integral Lyapunov function (eqs. 7-8)
``V_zi = int_0^{z_i} s gbar_i/|g_i|(xbar_{i-1}, s + alpha_{i-1}) ds`` satisfies
``z_i^2/2 <= V_zi <= z_i^2/g_i0 int_0^1 th gbar_i(.., th z_i + alpha_{i-1}) dth``. By A2.4
and Young's inequality its derivative carries the delayed term
``|z_i| gbar_i/g_i0 sum_j |x_j(t - tau_i)| rho_ij <= z_i^2 (..)/2 + U_i(x(t - tau_i))``
(eq. 14). The Lyapunov-Krasovskii functional ``V_Ui = int_{t-tau_i}^t U_i(x(s)) ds``
(eq. 9) has ``V_Ui' = U_i(x(t)) - U_i(x(t - tau_i))`` (eq. 15): its second term cancels
the unknown delayed term exactly, its first is the known ``U_i(x(t))``, cancelled by the
``- U_i / z_i`` term of ``alpha_i`` (eq. 16; this is why the 1/z singularity and the
practical switch appear). The closed loop then gives ``V_i' <= -k_i z_i^2 + ...`` and the
exponential bound ``V_n' <= -C1 V_n + C2`` (eq. 42, 47) needs ``-c V_Ui`` on the right:
since ``tau_i <= tau_max`` and ``U_i >= 0``,
``V_Ui <= I_i(t) = int_{t - tau_max}^t U_i ds``, so the gain term ``c_Ui I_i / z_i^2``
contributes ``-c_Ui I_i <= -c_Ui V_Ui`` (delay independent: only tau_max is used). The
proof's line after eq. 26 (``- 1/eps_10 int ... ``) and ``C1 = min{g_i0/eps_i0, 1/eps_i0,
...}`` fix ``c_Ui = 1/eps_i0``; the ``(1/eps_i0) int gbar_i`` term gives
``-(g_i0/eps_i0) V_zi`` and ``1/eps_i0`` absorbs the ``z_i^2/2`` of Young's inequality
(eq. 6; ``eps_i0 <= 2``, Remark 3.1).

**The delay-window integral** is carried as one extra controller state per step,
``I_i' = U_i(x(t)) - U_i(x(t - tau_max))`` with one history read of the plant state at the
declared delay ``tau_max`` (input ``x_lag``) and ``I_i(0) = int_{-tau_max}^0 U_i(phi(s)) ds``
from the plant's initial history (composite Simpson, 600 panels). A quadrature over point
reads would need reads at every ``s in (0, tau_max]``: a declared delay range starting near
0, which shrinks the simulator's chunks to ``tau_min / dt`` steps and costs many reads per
stage; the state costs one read, and its RK4 error does not accumulate faster than the
plant's. ``I_i`` is clamped at 0 in ``k_i`` (it is >= 0 exactly).

**Partial derivatives** (torch AD, not hand derivatives, is the reference; the analytic form
makes the step smaller). ``partials="analytic"`` (default): step 1's ``d alpha_1/d x_1`` and
``omega_1`` by the analytic chain rule through the RBF layer and the gain
(:mod:`torchdnn.control.backstepping_partials`; torch AD only through the small bound
functions ``gbar_1`` and ``U``), and the later steps' partials (order >= 3) by the
forward-mode AD below, one level less deep. ``partials="jvp"``: forward-mode AD for every
step, the reference (both equal reverse-mode autograd to 1e-12,
``tests/control/test_backstepping_partials.py``). ``alpha_i`` is a pure function
(:meth:`_chain`) of the leaves ``x`` (B, n), ``x_d = (y_d, ..., y_d^(n))`` (B, n+1),
``W_1..W_n`` and ``I`` (B, n);
:func:`torch.func.jvp` along ``e_{x_1}..e_{x_i}`` gives ``d alpha_i / d xbar_i`` and along
``(0, x_d', W', I')`` gives ``omega_i = sum_j d alpha_i/d x_dj x_dj' + sum_j d alpha_i/d W_j
W_j' + sum_j d alpha_i/d I_j I_j'``, all directions in one call on the leaves replicated in
the batch (samples are independent), nested for n >= 3 (step i+1 differentiates through
step i's partials). Unlike reverse-mode autograd this needs no graph, so the closed-loop
step is traced by the simulator (equal to the autograd partials to 1e-12,
``tests/control/test_backstepping_partials.py``). Choices beyond the paper: the last sum
(``k_i(t)`` varies through ``I_i``, a known derivative the paper's omega
leaves out); ``alpha_i`` also depends on the measured ``xbar_{i-1}'`` through ``Z_i``
(i >= 2) and the term ``d alpha_i/d x' x''`` is left out, as in the paper (``x''`` is not
available). ``xbar_{n-1}'`` is measured (A2.1): :class:`StateDerivativeSensor` stands for
that sensor. The quadrature over ``th`` is Gauss-Legendre with ``quadrature`` nodes (8:
exact for polynomial ``gbar`` of degree <= 15).

Variants per sample (for comparisons in one batch): ``compensate`` (the delay-window
term of ``k_i``; off = ``nocomp``) and ``use_nn`` (off: no ``W^T S`` and frozen weights).
Design parameters (``gamma``, ``sigma``, ``eps0``, ``c_z``) are scalars, one value per
step (n,), or per sample and step (B, n) for batched sweeps (Remark 3.2).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchdnn.control.backstepping_blocks import (
    DelayBounds,
    ParamLike,
    const_fn,
    per_step_parameter,
    sample_mask,
)
from torchdnn.control.backstepping_partials import first_step_partials
from torchdnn.identifiers.rbf import RBFNetwork, grid_centres
from torchdnn.plants.delay import StrictFeedbackDelayPlant
from torchdnn.sim.component import Component, Signals, StateDict
from torchdnn.sim.shapes import static_shape


class AdaptiveBackstepping(Component):
    """Ge, Hong & Lee adaptive NN backstepping controller of order n (module docstring).

    ``plant``: the :class:`StrictFeedbackDelayPlant` (its order, declared history and, for
    the construction checks only, its ``g``/``h``); ``bounds``: :class:`DelayBounds`
    (default ``DelayBounds.from_plant(plant)``). ``tau_max`` (s): the known delay bound
    (default ``plant.tau_max``; an error if below a plant delay, A2.5).
    ``gamma`` (Gamma_i = gamma_i I), ``sigma`` > 0, ``eps0`` in (0, 2], ``c_z`` > 0: scalar,
    (n,) or (B, n). ``W0``: scalar or (n,) (W_i0 = W0_i * ones). ``integral_gain``: c_Ui
    (None: 1/eps_i0). ``compensate``, ``use_nn``: bool or (B,). Networks: ``per_dim``
    centres per input (int or n ints) on ``[-box, box]`` (scalar or n), ``width`` (eta).
    ``check_box``, ``check_points``: the assumptions A2.2/A2.4 are checked at
    construction on that many random points of ``[-check_box, check_box]^n`` (a sampled
    check, not a proof). ``partials``: ``"analytic"`` or ``"jvp"`` (module docstring).

    Inputs: ``x`` (plant state, (B, n)), ``xd`` (``y_d..y_d^(n)``, (B or 1, >= n+1)),
    ``dx`` (measured ``xbar_{n-1}'``, (B, n-1), for n >= 2), ``x_lag`` (the plant state,
    read at ``t - tau_max``). States ``W1..Wn`` (l_i,) and ``I`` (n,). Outputs ``u`` (B, 1),
    ``z`` (B, n), ``alpha`` (B, n) (alpha_1..alpha_{n-1}, u), ``k`` (B, n), ``p`` (B, n).
    """

    rho2: Tensor | None
    nets: Sequence[RBFNetwork]  # an nn.ModuleList at run time
    gamma: Tensor
    sigma: Tensor
    eps0: Tensor
    c_z: Tensor
    W0: Tensor
    c_u: Tensor
    compensate: Tensor
    use_nn: Tensor
    theta: Tensor
    theta_w: Tensor
    plant_x0: Tensor

    output_names = ("u", "z", "alpha", "k", "p")

    def __init__(self, plant: StrictFeedbackDelayPlant, bounds: DelayBounds | None = None, *,
                 tau_max: float | None = None, gamma: ParamLike = 2.0,
                 sigma: ParamLike = 0.2, eps0: ParamLike = 1.0, c_z: ParamLike = 0.02,
                 W0: ParamLike = 0.0, integral_gain: ParamLike | None = None,
                 compensate: bool | Sequence[bool] | Tensor = True,
                 use_nn: bool | Sequence[bool] | Tensor = True,
                 per_dim: int | Sequence[int] = 3, box: float | Sequence[float] = 1.0,
                 width: float = 2.0, quadrature: int = 8, check_box: float = 2.0,
                 check_points: int = 4096, partials: str = "analytic"):
        super().__init__()
        if not isinstance(plant, StrictFeedbackDelayPlant):
            raise TypeError(f"plant: expected a StrictFeedbackDelayPlant, got {type(plant)}")
        n = plant.n
        self.n = n
        bounds = DelayBounds.from_plant(plant) if bounds is None else bounds
        self.sign, self.g0, self.gbar, self.rho = self._check_bounds(plant, bounds, check_box,
                                                                     check_points)
        const = ([[float(v) for v in row] for row in bounds.rho]  # type: ignore[arg-type]  # numbers
                 if all(not callable(v) for row in bounds.rho for v in row) else None)
        self.register_buffer("rho2", None if const is None else torch.tensor(
            [row + [0.0] * (n - len(row)) for row in const], dtype=torch.float64) ** 2)
        tau_max = plant.tau_max if tau_max is None else float(tau_max)
        if not (math.isfinite(tau_max) and tau_max > 0):
            raise ValueError(f"tau_max = {tau_max}: expected a finite delay bound > 0 s")
        if tau_max < max(plant.tau) * (1 - 1e-12):
            raise ValueError(f"tau_max = {tau_max} s is below the plant delay "
                             f"max(tau) = {max(plant.tau)} s (A2.5 needs tau_i <= tau_max)")
        self.tau_max = tau_max
        self.register_buffer("gamma", per_step_parameter("gamma", gamma, n))
        self.register_buffer("sigma", per_step_parameter("sigma", sigma, n))
        self.register_buffer("eps0", per_step_parameter("eps0", eps0, n, upper=2.0))
        self.register_buffer("c_z", per_step_parameter("c_z", c_z, n))
        self.register_buffer("W0", per_step_parameter("W0", W0, n, positive=False))
        cu = 1.0 / self.eps0 if integral_gain is None else \
            per_step_parameter("integral_gain", integral_gain, n)
        self.register_buffer("c_u", cu.clone())
        self.register_buffer("compensate", sample_mask("compensate", compensate))
        self.register_buffer("use_nn", sample_mask("use_nn", use_nn))
        per = [int(per_dim)] * n if isinstance(per_dim, int) else [int(v) for v in per_dim]
        boxes = [float(box)] * n if isinstance(box, (int, float)) else [float(v) for v in box]
        if len(per) != n or len(boxes) != n:
            raise ValueError(f"per_dim, box: expected an int/float or {n} values each")
        if not width > 0:
            raise ValueError(f"width: expected > 0, got {width}")
        self.nets = torch.nn.ModuleList([  # type: ignore[assignment]  # see nets
            RBFNetwork(grid_centres(-boxes[i], boxes[i], per[i], dim=3 * (i + 1)), width,
                       dtype=torch.float64)
            for i in range(n)])
        if not (isinstance(quadrature, int) and quadrature >= 1):
            raise ValueError(f"quadrature: expected an int >= 1, got {quadrature!r}")
        nodes, weights = np.polynomial.legendre.leggauss(quadrature)
        self.register_buffer("theta", torch.as_tensor((nodes + 1) / 2, dtype=torch.float64))
        self.register_buffer("theta_w", torch.as_tensor(weights / 2, dtype=torch.float64))
        self._nodes = quadrature
        self.state_shapes = {**{f"W{i + 1}": (self.nets[i].N,) for i in range(n)},
                             "I": (n,)}
        self.input_names = ("x", "xd", "dx", "x_lag") if n >= 2 else ("x", "xd", "x_lag")
        self.feedthrough = tuple(self.input_names)
        self.delays = {"x_lag": tau_max}
        self._history = plant.initial_history
        self.register_buffer("plant_x0", plant.x0.detach().clone())
        if partials not in ("analytic", "jvp"):
            raise ValueError(f"partials: expected 'analytic' or 'jvp', got {partials!r}")
        self.partials = partials
        self._cache: tuple | None = None
        self._nn_on = bool(self.use_nn.any())  # no W^T S term at all when every sample is off

    # ------------------------------------------------------------------ assumptions
    @staticmethod
    def _check_bounds(plant: StrictFeedbackDelayPlant, b: DelayBounds, box: float = 2.0,
                      points: int = 4096):
        n = plant.n
        sign = [1] * n if b.sign is None else [int(s) for s in b.sign]
        if len(sign) != n or any(s not in (1, -1) for s in sign):
            raise ValueError(f"bounds.sign: expected {n} values, each +1 or -1, got {b.sign}")
        g0 = [float(v) for v in b.g0]
        if len(g0) != n or not all(math.isfinite(v) and v > 0 for v in g0):
            raise ValueError(f"bounds.g0: expected {n} finite values > 0 (A2.2), got {b.g0}")
        if len(b.gbar) != n:
            raise ValueError(f"bounds.gbar: expected {n} functions, got {len(b.gbar)}")
        gbar = [fn if callable(fn) else const_fn(float(fn)) for fn in b.gbar]
        if len(b.rho) != n:
            raise ValueError(f"bounds.rho: expected {n} rows, got {len(b.rho)}")
        rho = []
        for i, row in enumerate(b.rho):
            row = list(row)
            if len(row) != i + 1:
                raise ValueError(f"bounds.rho[{i}]: expected {i + 1} entries rho_i1..rho_ii, "
                                 f"got {len(row)}")
            rho.append([fn if callable(fn) else const_fn(float(fn)) for fn in row])
        gen = torch.Generator().manual_seed(0)
        xs = (2 * torch.rand(points, n, generator=gen, dtype=torch.float64) - 1) * box
        for i in range(n):
            xb = xs[:, :i + 1]
            g = plant.g_fns[i](xb) * torch.ones(points, dtype=torch.float64)
            gb = gbar[i](xb)
            sg = sign[i] * g
            if bool((sg <= 0).any()):
                k = int(torch.nonzero(sg <= 0)[0])
                raise ValueError(
                    f"bounds.sign[{i}] = {sign[i]:+d} is wrong: g_{i + 1}(x) = {float(g[k]):.4g}"
                    f" at x = {xb[k].tolist()} (A2.2 needs a known, constant sign of g_i)")
            if bool((sg < g0[i] * (1 - 1e-9)).any()):
                raise ValueError(f"bounds.g0[{i}] = {g0[i]}: |g_{i + 1}| goes down to "
                                 f"{float(sg.min()):.4g} < g0 on [-{box}, {box}]^{n} (A2.2)")
            if bool((sg > gb * (1 + 1e-9)).any()):
                k = int(torch.argmax(sg - gb))
                raise ValueError(f"bounds.gbar[{i}]: |g_{i + 1}| = {float(sg[k]):.4g} > "
                                 f"gbar = {float(gb[k]):.4g} at x = {xb[k].tolist()} (A2.2)")
            h = plant.h_fns[i](xb).abs()
            hb: Tensor = sum(xb[:, j].abs() * rho[i][j](xb) for j in range(i + 1))  # type: ignore[assignment]  # i + 1 >= 1 terms
            if bool((h > hb * (1 + 1e-9) + 1e-12).any()):
                k = int(torch.argmax(h - hb))
                raise ValueError(f"bounds.rho[{i}]: |h_{i + 1}| = {float(h[k]):.4g} > "
                                 f"sum_j |x_j| rho_ij = {float(hb[k]):.4g} at x = "
                                 f"{xb[k].tolist()} (A2.4)")
        return sign, g0, gbar, rho

    # ------------------------------------------------------------------ helpers
    def U(self, x: Tensor) -> Tensor:
        """``U_i(x) = 1/2 sum_{j<=i} x_j^2 rho_ij^2(xbar_i)`` (eq. 9), (..., n)."""
        if self.rho2 is not None:  # constant rho: one product with the (n, n) matrix
            return (0.5 * x ** 2) @ self.rho2.to(dtype=x.dtype, device=x.device).T
        cols: list = []
        for i in range(self.n):
            xb = x[..., :i + 1]
            cols.append(0.5 * sum(xb[..., j] ** 2 * self.rho[i][j](xb) ** 2
                                  for j in range(i + 1)))
        return torch.stack(cols, -1)

    def initial_state(self, batch: int, dtype: torch.dtype, device: torch.device) -> StateDict:
        st = {f"W{i + 1}": (self.W0[:, i:i + 1] * torch.ones(self.nets[i].N, dtype=dtype))
              .to(dtype=dtype, device=device).expand(batch, -1).clone()
              for i in range(self.n)}
        st["I"] = self.initial_integral(batch, dtype, device)
        return st

    def initial_integral(self, batch: int, dtype: torch.dtype,
                         device: torch.device) -> Tensor:
        """``I_i(0) = int_{-tau_max}^0 U_i(phi(s)) ds`` (B, n), composite Simpson over the
        plant's declared initial history (constant ``x0`` when it has none)."""
        x0 = self.plant_x0.to(dtype=dtype, device=device)
        if self._history is None or self._history(torch.zeros((), dtype=dtype)) is None:
            phi = x0.reshape(-1, self.n).expand(batch, -1)
            return (self.tau_max * self.U(phi)).clone()
        panels = 600
        s = torch.linspace(-self.tau_max, 0.0, 2 * panels + 1, dtype=dtype)
        vals = torch.stack([torch.as_tensor(self._history(si), dtype=dtype, device=device)
                            .reshape(-1, self.n).expand(batch, -1) for si in s])
        w = torch.ones(2 * panels + 1, dtype=dtype, device=device)
        w[1:-1:2], w[2:-1:2] = 4.0, 2.0
        w = w * (self.tau_max / (6 * panels))
        return (w[:, None, None] * self.U(vals)).sum(0)

    # ------------------------------------------------------------------ the design
    def design(self, x: Tensor, xd: Tensor, dx: Tensor | None, Ws: Sequence[Tensor],
               I: Tensor, dI: Tensor) -> dict[str, Tensor | list[Tensor]]:
        """All steps 1..n from the signals ``x`` (B, n), ``xd`` (B or 1, >= n+1), ``dx``
        (B, n-1) or None (n = 1), the weights ``Ws`` [(B, l_i)], ``I`` and ``dI = I'``
        (B, n). Returns ``z``, ``p``, ``k``, ``alpha`` (B, n), the weight derivatives
        ``dW`` [(B, l_i)], the partials ``dalpha_dx[i] = d alpha_{i+1} / d xbar_{i+1}``
        [(B, i+1)] and ``omega`` (B, n-1) (module docstring). The partials are
        forward-mode derivatives (:func:`_partials`): no autograd graph, so a step of the
        loop is one traceable computation."""
        n, B = self.n, x.shape[0]
        self._check_signals(xd, static_shape(x)[0])
        dtype = x.dtype
        if dx is None:
            dx = torch.zeros(B, 0, dtype=dtype, device=x.device)
        per = lambda v: (v if v.dtype == dtype else v.to(dtype)).expand(  # noqa: E731
            B, *v.shape[1:])
        # per-sample constants (leading dimension B, replicated with the leaves)
        const = {"gamma": per(self.gamma), "sigma": per(self.sigma), "eps0": per(self.eps0),
                 "c_z": per(self.c_z), "W0": per(self.W0),
                 "c_u": per(self.c_u) * per(self.compensate)[:, None],
                 "use_nn": per(self.use_nn)[:, None], "dx": dx, "dI": dI}
        leaves = (x, xd[:, :n + 1].expand(B, -1), *Ws, I)
        # the simulator may run under torch.inference_mode: forward AD through the chain
        # (order >= 3, or partials="jvp") needs ordinary tensors; the analytic first step
        # differentiates only the bound functions, on tensors made here
        with torch.inference_mode(False):
            if self.n >= 3 or self.partials == "jvp":
                const = {k: v.clone() for k, v in const.items()}
                leaves = tuple(v.clone() for v in leaves)
            c = self._chain(n - 1, leaves, const)
        grad = torch.is_grad_enabled()
        det = lambda v: v.detach() if grad else v  # noqa: E731
        return {"z": det(torch.stack(c["z"], -1)), "p": det(torch.stack(c["p"], -1)),
                "k": det(torch.stack(c["k"], -1)), "alpha": det(torch.stack(c["alpha"], -1)),
                "dW": [det(d) for d in c["dW"]],
                "dalpha_dx": [det(d) for d in c["dalpha_dx"]],
                "omega": det(torch.stack(c["omega"], -1)) if c["omega"] else x.new_zeros(B, 0)}

    def _check_signals(self, xd: Tensor, B: int) -> None:
        n = self.n
        if static_shape(xd)[-1] < n + 1:
            raise ValueError(f"xd: expected y_d and its derivatives up to order n = {n} "
                             f"({n + 1} columns, A2.3), got {static_shape(xd)[-1]}")
        for name in ("gamma", "sigma", "eps0", "c_z", "compensate", "use_nn"):
            bp = static_shape(getattr(self, name))[0]
            if bp not in (1, B):
                raise ValueError(f"{name}: given for {bp} samples, the batch has {B}")

    def _chain(self, i: int, leaves: tuple[Tensor, ...], const: dict) -> dict:
        """Steps 1..i+1 (0-based i) at ``leaves = (x, x_d, W_1..W_n, I)``: lists ``z``,
        ``p``, ``k``, ``alpha``, ``dW`` (one entry per step), ``dalpha_dx``, ``omega``
        (per step before i+1), and ``coupling = s_{i+1} gbar_{i+1} z_{i+1}`` of the last
        step. Pure in the leaves: :func:`_partials` differentiates it forward. No tensor
        size is read here or there (a traced forward-mode tensor has none to give)."""
        x, xd, Ws, I = leaves[0], leaves[1], leaves[2:-1], leaves[-1]
        if i == 0:
            c: dict[str, Any]
            c = {"z": [], "p": [], "k": [], "alpha": [], "dW": [], "dalpha_dx": [],
                 "omega": []}
            alpha_prev, omega_prev, partials = xd.select(1, 0), xd.select(1, 1), x.narrow(1, 0, 0)
            coupling = torch.zeros_like(alpha_prev)
        else:
            c = self._chain(i - 1, leaves, const)
            partials, omega_prev = (
                first_step_partials(self, leaves, const, c["dW"][0], c["first"])
                if i == 1 and self.partials == "analytic"
                else self._partials(i - 1, leaves, const, c["dW"]))
            c["dalpha_dx"].append(partials)
            c["omega"].append(omega_prev)
            alpha_prev, coupling = c["alpha"][-1], c.pop("coupling")
        dtype = x.dtype
        th, thw = self.theta.to(dtype), self.theta_w.to(dtype)  # no-ops at float64
        # (select/narrow/unsqueeze: one traced operation per view, where indexing
        # records two)
        gamma, sigma, eps0, c_z = (const[k].select(1, i)
                                   for k in ("gamma", "sigma", "eps0", "c_z"))
        W0, use_nn = const["W0"].narrow(1, i, 1), const["use_nn"].select(1, 0)
        xbar = x.narrow(1, 0, i + 1)
        z = x.select(1, i) - alpha_prev
        p = (z.abs() >= c_z).to(dtype)
        z_safe = z * p + (1 - p)  # z where the switch is on, else 1 (a where() would
        # give forward AD a zero tangent to materialise)
        Z = torch.cat([xbar, const["dx"].narrow(1, 0, i), alpha_prev.unsqueeze(1), partials,
                       omega_prev.unsqueeze(1)], -1)
        S = self.nets[i].basis(Z)
        arg = torch.cat([x.narrow(1, 0, i).unsqueeze(1).expand(-1, self._nodes, -1),
                         (th * z.unsqueeze(1) + alpha_prev.unsqueeze(1)).unsqueeze(-1)], -1)
        gint = self.gbar[i](arg) @ thw
        k = (1 + gint) / eps0 + I.select(1, i).clamp_min(0) * const["c_u"].select(1, i) \
            / z_safe ** 2
        U_i = self.U(x).select(1, i)
        bracket = -coupling - k * z - U_i / z_safe
        if self._nn_on:
            bracket = bracket - (Ws[i] * S).sum(-1) * use_nn
        gbar_i = self.gbar[i](xbar)
        if i == 0:  # what the analytic partials of step 1 reuse
            c["first"] = {"z": z, "p": p, "z_safe": z_safe, "Z": Z, "S": S, "arg": arg,
                          "k": k, "U": U_i, "bracket": bracket, "gbar": gbar_i}
        alpha = (self.sign[i] * p) * bracket / gbar_i
        dW = ((p * use_nn).unsqueeze(1) * gamma.unsqueeze(1)) * (
            S * z.unsqueeze(1) - sigma.unsqueeze(1) * (Ws[i] - W0))
        for key, v in (("z", z), ("p", p), ("k", k), ("alpha", alpha), ("dW", dW)):
            c[key].append(v)
        c["coupling"] = self.sign[i] * gbar_i * z
        return c

    def _partials(self, i: int, leaves: tuple[Tensor, ...], const: dict,
                  dWs: list[Tensor]) -> tuple[Tensor, Tensor]:
        """``d alpha_{i+1} / d xbar_{i+1}`` (B, i+1) and ``omega_{i+1}`` (B,) (0-based i) by
        forward-mode AD (:func:`torch.func.jvp`) of :meth:`_chain`, all i + 2 directions
        in one call: the leaves are replicated i + 2 times in the batch (the samples are
        independent), block d with the tangent ``e_{x_d}`` (d <= i) or, last, the omega
        direction ``(0, x_d', W_1'..W_{i+1}', I')`` (``x_d'`` = the next derivatives of
        the reference; ``W_j'`` = ``dWs``, evaluated at the leaves: a later step's
        derivatives see their dependence on the state, as the paper's chain rule does).
        Nested for n >= 3: the chain of step i+1 contains these partials."""
        x, xd, Ws, I = leaves[0], leaves[1], leaves[2:-1], leaves[-1]
        m = i + 2
        rep = lambda v: v.repeat(m, 1)  # noqa: E731 - every leaf and constant is (rows, .)
        # every tangent and every constant is made from the leaves (``v * 0``: zero, with
        # the tangents of an enclosing jvp): forward AD then never materialises zero
        # tangents, whose arithmetic runs through slow Python decompositions
        zero_rows = lambda v: v.repeat(m - 1, 1) * 0  # noqa: E731
        eye = torch.eye(self.n, dtype=x.dtype, device=x.device)
        tx = torch.cat([x * 0 + eye[d] for d in range(i + 1)] + [x * 0])
        xd_rate = torch.cat([xd[:, 1:], xd[:, :1] * 0], -1)
        tW = [torch.cat([zero_rows(w), dWs[j] if j < len(dWs) else w * 0])
              for j, w in enumerate(Ws)]
        names = list(const)
        primals = (*(rep(v) for v in leaves), *(rep(const[k]) for k in names))
        tangents = (tx, torch.cat([zero_rows(xd), xd_rate]), *tW,
                    torch.cat([zero_rows(I), const["dI"]]), *(v * 0 for v in primals[len(leaves):]))

        def alpha_of(*args: Tensor) -> Tensor:
            cv = dict(zip(names, args[len(leaves):], strict=True))
            return self._chain(i, args[:len(leaves)], cv)["alpha"][-1]

        _, dot = torch.func.jvp(alpha_of, primals, tangents)  # type: ignore[misc]  # no has_aux: 2
        dot = dot.reshape(m, -1)
        return dot[:m - 1].T, dot[m - 1]

    def _evaluate(self, t: Tensor, state: StateDict, inputs: Signals):
        """One design per right-hand-side call: ``outputs`` and ``derivatives`` of the same
        call share it (the loop hands both the same ``t``, state dict and input tensors;
        a new call has new ones, so identity is the key)."""
        x = inputs["x"]
        key = (t, state, x, state["I"])
        c = self._cache
        if c is not None and all(a is b for a, b in zip(c[0], key, strict=True)):
            return c[1]
        dI = self.U(x) - self.U(inputs.delayed("x_lag", self.tau_max))
        out = self.design(x, inputs["xd"], inputs.get("dx"),
                          [state[f"W{i + 1}"] for i in range(self.n)], state["I"], dI)
        out["dI"] = dI
        self._cache = (key, out)
        return out

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        d = self._evaluate(t, state, inputs)
        return {"u": d["alpha"][:, -1:], "z": d["z"], "alpha": d["alpha"], "k": d["k"],
                "p": d["p"]}

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        d = self._evaluate(t, state, inputs)
        return {**{f"W{i + 1}": d["dW"][i] for i in range(self.n)}, "I": d["dI"]}

    def extra_repr(self) -> str:
        return (f"n={self.n}, tau_max={self.tau_max}, nodes={[net.N for net in self.nets]}, "
                f"sign={self.sign}")
