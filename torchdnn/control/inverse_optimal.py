"""Bounded inverse-optimal tracking control (Ricalde & Sanchez, CDC 2003, eqs. 14-30).

Tracking error ``e = x_p - x_r``; model for control (identifier, eq. 18)
``e' = A e + W z(x_p) + alpha_r(x_r) + w_per + u`` with ``alpha_r = A x_r - f_r(x_r)``;
``V = |e|^2 / 2``, ``LfV = e^T (W z(x_p) + alpha_r(x_r))``, ``LgV = LwV = e^T``.

Control law (22) (Lin–Sontag bounded formula with the El-Farra–Christofides robust term,
reconstructed so that it reproduces every term of eq. 23): ``u = -k e`` with ``k = 0`` at
``e = 0`` and otherwise

    k = [Lf1 + sqrt(Lf2^2 + (umax |e|)^4)] / (|e|^2 [1 + sqrt(1 + (umax |e|)^2)]),
    Lf1 = LfV + chi w_b |e|^2 / (|e| + phi),   Lf2 = LfV + chi w_b |e|.

Bound: inside the region ``Lf2 <= umax |e|`` (El-Farra & Christofides' region of
guaranteed stability) the formula itself gives ``|u| <= umax``; outside it the raw
formula can exceed the bound, so the law is followed by the radial projection
``u <- u min(1, umax / |u|)`` (what a norm-bounded actuator does). Hence
``|u| <= umax`` (Euclidean norm, so also componentwise) holds *everywhere by
construction*; the projection factor ``s`` in (0, 1] is an output.

Smoothing (``eps > 0``): ``|e|`` in the gain is replaced by ``rho = sqrt(|e|^2 + eps^2)``
(everywhere in k, not in ``LfV`` nor in ``u = -k e``); u is then Lipschitz in e (a
boundary layer of width ~eps) instead of switching like a unit-vector control near
``e = 0``, and the bound still holds (same argument with ``rho``, plus the projection).

Cost functional (28)-(30), with ``R(e, W)^{-1} = 2 k I`` (so that ``u = -R^{-1} LgV^T / 2``)
and ``l`` from the HJB equation (29), ``l = -LfV + k |e|^2 / 2 - w_b |e|``. The integrand
``l + u^T R u`` is integrated along the run from the switch-on time ``t_on`` as the state
``J`` of the controller; with the applied ``u = -s k e``, ``u^T R u = s^2 k |e|^2 / 2``
(no division by k). We use ``J(t) = V(t) + int_{t_on}^t (l + u^T R u)`` (the paper's
derivation after (31) uses V, not the 2V printed in (28); with 2V the claim J* = V(0)
fails). Along the true closed loop, exactly,

    J(t) = V(t_on) + int e^T A e + int (e^T w_per - w_b |e|) + int k |e|^2 (1 - s)^2 / 2,

so ``J <= V(t_on)`` while the assumption ``e^T w_per <= w_b |e|`` holds and the projection
is inactive, with equality (the paper's ``J* = V(0)``) when ``A e`` is counted in f and the
disturbance is the worst case.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from torchdnn.sim.component import Component, Signals, StateDict
from torchdnn.sim.shapes import static_shape

if TYPE_CHECKING:
    from torchdnn.identifiers.dnn import DNNIdentifier
    from torchdnn.identifiers.multilayer import MultilayerDNN
    from torchdnn.identifiers.rhonn import RHONN
    from torchdnn.plants.base import Plant

ParamLike = float | Tensor


# ------------------------------------------------------------------------ helpers
def check_parameter(name: str, value: ParamLike, *, lower: float, strict: bool = True,
                    why: str = "") -> Tensor:
    """Validate a scalar or per-sample (B,) parameter; raises ``ValueError`` naming it."""
    v = torch.as_tensor(value, dtype=torch.float64).detach()
    if v.dim() > 1:
        raise ValueError(f"{name}: expected a scalar or a per-sample vector (B,), "
                         f"got shape {tuple(v.shape)}")
    ok = (v > lower) if strict else (v >= lower)
    if not bool(torch.isfinite(v).all()) or not bool(ok.all()):
        rel = ">" if strict else ">="
        raise ValueError(f"{name}: expected {name} {rel} {lower}{why}, got {v.tolist()}")
    return v.clone()


def lf_v(e: Tensor, f_e: Tensor) -> Tensor:
    """``LfV = e^T f_e`` (B,) for ``V = |e|^2/2`` and drift ``f_e`` (B, n) (eq. 21)."""
    return (e * f_e).sum(-1)


def _sontag_bracket(Lf2: Tensor, a: Tensor) -> Tensor:
    """``Lf2 + sqrt(Lf2^2 + a^4)`` computed without cancellation for ``Lf2 < 0``."""
    root = torch.sqrt(Lf2**2 + a**4)
    neg = Lf2 < 0
    den = torch.where(neg, root - Lf2, torch.ones_like(root))
    return torch.where(neg, a**4 / den, Lf2 + root)


def inverse_optimal_gain(LfV: Tensor, e_norm: Tensor, *, chi: ParamLike, phi: ParamLike,
                         w_b: ParamLike, umax: ParamLike) -> Tensor:
    """Gain ``k`` (B,) of the bounded inverse-optimal law (22) (module doc).

    ``LfV`` (B,), ``e_norm`` = ``|e|`` (or the smoothed ``rho``) (B,); ``k = 0`` where
    ``e_norm = 0`` (finite values and gradients there: double ``torch.where``).
    With ``w_b = 0`` it is Lin–Sontag's bounded formula :func:`lin_sontag_gain`.
    """
    pos = e_norm > 0
    r = torch.where(pos, e_norm, torch.ones_like(e_norm))
    a = umax * r
    # Lf1 = Lf2 - chi w_b r phi / (r + phi); Lf1 + sqrt(Lf2^2 + a^4) evaluated stably
    num = _sontag_bracket(LfV + chi * w_b * r, a) - chi * w_b * r * phi / (r + phi)
    den = r**2 * (1 + torch.sqrt(1 + a**2))
    return torch.where(pos, num / den, torch.zeros_like(num))


def lin_sontag_gain(a: Tensor, b_norm: Tensor, umax: ParamLike) -> Tensor:
    """Lin & Sontag (1991) bounded universal formula: ``u = -k b`` with
    ``k = (a + sqrt(a^2 + (umax |b|)^4)) / (|b|^2 (1 + sqrt(1 + (umax |b|)^2)))``,
    ``a = LfV``, ``b = LgV^T``; ``k = 0`` where ``b = 0``."""
    pos = b_norm > 0
    r = torch.where(pos, b_norm, torch.ones_like(b_norm))
    c = umax * r
    k = _sontag_bracket(a, c) / (r**2 * (1 + torch.sqrt(1 + c**2)))
    return torch.where(pos, k, torch.zeros_like(k))


def bounded_control(k: Tensor, e: Tensor, umax: ParamLike,
                    e_norm: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """``u = -s k e`` (B, n) with ``s = min(1, umax / |k e|)`` (B,): radial projection onto
    the ball ``|u| <= umax`` (inactive where the formula already respects it). ``e_norm``:
    ``|e|`` if already computed (pass it NaN-gradient-safe at e = 0)."""
    if e_norm is None:
        e_norm = e.norm(dim=-1)
    raw = k.abs() * e_norm
    if isinstance(umax, Tensor):
        umax = umax.to(raw.dtype)
        s = umax / torch.maximum(raw, umax.expand_as(raw))
    else:
        s = float(umax) / raw.clamp_min(float(umax))
    return -(s * k).unsqueeze(-1) * e, s


def cost_rate(LfV: Tensor, e_norm: Tensor, k: Tensor, s: Tensor, w_b: ParamLike) -> Tensor:
    """``l(e, W) + u^T R(e, W) u`` (B,) for ``R^{-1} = 2 k I``, ``l`` from the HJB (29):
    ``-LfV + k |e|^2 / 2 - w_b |e| + s^2 k |e|^2 / 2`` for the applied ``u = -s k e``."""
    return -LfV + 0.5 * k * e_norm**2 * (1 + s**2) - w_b * e_norm


def ultimate_bound_beta(phi: ParamLike, chi: ParamLike, w_b: ParamLike) -> Tensor:
    """``beta(phi) = w_b phi^2 / (chi - 1)^2`` (eq. 24); the error enters the ball
    ``alpha^{-1}(2 beta)``, so the ultimate bound shrinks with phi."""
    phi, chi, w_b = (torch.as_tensor(v, dtype=torch.float64) for v in (phi, chi, w_b))
    return w_b * phi**2 / (chi - 1) ** 2


# ------------------------------------------------------------------------ component
class BoundedInverseOptimalControl(Component):
    """Bounded inverse-optimal tracking controller (Ricalde eq. 22), any n = m.

    ``identifier``: gives ``A`` (n, n), the regressor ``features(x_hat, x)`` evaluated at
    the plant state (series-parallel RHONN, Ricalde eq. 34) and its weight parameter
    (``W`` by default). ``reference``: a :class:`torchdnn.plants.base.Plant` without input
    (its ``equations`` give ``f_r``) or a callable ``f_r(t, x_r) -> (B, n)``.

    Parameters (floats, or per-sample tensors (B,) for batched sweeps): ``chi`` > 1
    (> 2 for inverse optimality; Ricalde §V: 2.1), ``phi`` > 0 (0.1), ``w_b`` >= 0 (bound
    of ``e^T w_per / |e|``; not in the paper, default 0.5), ``umax`` > 0 (5), ``eps`` >= 0
    (smoothing, module doc), ``t_on`` (s): ``u = 0`` before (identification alone).

    Inputs ``x`` (plant state (B, n)), ``x_ref`` (B, n), ``W`` (identifier weights,
    (B, n, L); the identifier's parameter when unwired). State ``J`` (): integral of
    ``l + u^T R u`` from ``t_on``. Outputs ``u`` (B, n), ``V`` = |e|^2/2, ``LfV``, ``k``,
    ``s`` (projection factor, 1 = formula within the bound), ``cost_rate``.
    """

    chi: Tensor
    phi: Tensor
    w_b: Tensor
    umax: Tensor
    eps: Tensor
    identifier: DNNIdentifier | MultilayerDNN | RHONN  # one with A and features(x_hat, x)
    reference: Plant | None

    input_names = ("x", "x_ref", "W")
    output_names = ("u", "V", "LfV", "k", "s", "cost_rate")

    def __init__(self, identifier: nn.Module, reference: nn.Module | Callable, *,
                 chi: ParamLike = 2.1, phi: ParamLike = 0.1, w_b: ParamLike = 0.5,
                 umax: ParamLike = 5.0, eps: ParamLike = 0.0, t_on: float = 0.0,
                 weight: str = "W"):
        super().__init__()
        self.identifier = identifier  # type: ignore[assignment]  # one with A and features
        if isinstance(reference, nn.Module) and hasattr(reference, "equations"):
            self.reference = reference  # type: ignore[assignment]  # a module with equations
            self._f_r = None
        elif callable(reference):
            self.reference = None
            self._f_r = reference
        else:
            raise TypeError("reference: expected a Plant or a callable f_r(t, x_r)")
        self.weight = weight
        if not isinstance(getattr(identifier, weight, None), nn.Parameter):
            raise ValueError(f"weight: the identifier has no weight parameter {weight!r}")
        self.register_buffer("chi", check_parameter(
            "chi", chi, lower=1.0, why=" (ultimate boundedness needs chi > 1, eq. 26)"))
        self.register_buffer("phi", check_parameter("phi", phi, lower=0.0))
        self.register_buffer("w_b", check_parameter("w_b", w_b, lower=0.0, strict=False))
        self.register_buffer("umax", check_parameter("umax", umax, lower=0.0))
        self.register_buffer("eps", check_parameter("eps", eps, lower=0.0, strict=False))
        self.t_on = float(t_on)
        self.n = int(self.identifier.A.shape[0])
        self.state_shapes = {"J": ()}
        self._scalars = {k: float(getattr(self, k)) for k in ("chi", "phi", "w_b", "umax", "eps")
                         if getattr(self, k).dim() == 0}
        self._cache: tuple | None = None  # (input tensors, law values) of the last call

    # -- the law ------------------------------------------------------------------------
    def reference_field(self, t: Tensor, x_ref: Tensor) -> Tensor:
        """``f_r(t, x_r)`` (B, n)."""
        if self._f_r is not None:
            return self._f_r(t, x_ref)
        u0 = torch.zeros(x_ref.shape[0], 0, dtype=x_ref.dtype, device=x_ref.device)
        assert self.reference is not None  # no f_r: a reference plant
        return self.reference.equations(t, x_ref, u0)

    def model_drift(self, t: Tensor, x: Tensor, x_ref: Tensor, W: Tensor) -> Tensor:
        """``W z(x_p) + alpha_r(x_r)`` with ``alpha_r = A x_r - f_r(x_r)`` (eq. 18), (B, n)."""
        z = self.identifier.features(x, x)
        Wz = z @ W.T if W.dim() == 2 else (W * z.unsqueeze(-2)).sum(-1)
        A = self.identifier.A.to(x.dtype)
        return Wz + x_ref @ A.T - self.reference_field(t, x_ref)

    def _param(self, name: str, batch: int, like: Tensor) -> float | Tensor:
        """A parameter as a Python float (scalar: fewer tensor ops) or a (B,) tensor."""
        p = getattr(self, name)
        if p.dim() == 0:
            return self._scalars[name]
        if static_shape(p)[0] != batch:
            raise ValueError(f"{name}: per-sample parameter of length {p.shape[0]} does not "
                             f"match the batch size {batch}")
        return p.to(dtype=like.dtype, device=like.device)

    def law(self, t: Tensor, x: Tensor, x_ref: Tensor, W: Tensor) -> dict[str, Tensor]:
        """Every quantity of the law at one time (before the ``t_on`` gate)."""
        B = static_shape(x)[0]
        chi, phi, w_b, umax, eps = (self._param(k, B, x)
                                    for k in ("chi", "phi", "w_b", "umax", "eps"))
        e = x - x_ref
        e2 = (e * e).sum(-1)
        pos = e2 > 0
        e_norm = torch.where(pos, torch.sqrt(torch.where(pos, e2, torch.ones_like(e2))),
                             torch.zeros_like(e2))
        if isinstance(eps, float):
            rho = torch.sqrt(e2 + eps**2) if eps > 0 else e_norm
        else:
            rho = torch.where(eps > 0, torch.sqrt(e2 + eps**2), e_norm)
        LfV = lf_v(e, self.model_drift(t, x, x_ref, W))
        k = inverse_optimal_gain(LfV, rho, chi=chi, phi=phi, w_b=w_b, umax=umax)
        u, s = bounded_control(k, e, umax, e_norm)
        return {"e": e, "e_norm": e_norm, "u": u, "V": 0.5 * e2, "LfV": LfV, "k": k, "s": s,
                "cost_rate": cost_rate(LfV, e_norm, k, s, w_b)}

    # -- Component ----------------------------------------------------------------------
    def has_default_input(self, name: str) -> bool:
        return name == "W"

    def default_input(self, name, batch, dtype, device) -> Tensor:
        return getattr(self.identifier, self.weight).detach().to(dtype=dtype, device=device)

    def _gated(self, t: Tensor, inputs: Signals) -> dict[str, Tensor]:
        key = (t, inputs["x"], inputs["x_ref"], inputs["W"])
        cache = self._cache
        if cache is not None and all(a is b for a, b in zip(cache[0], key, strict=True)):
            return cache[1]  # same right-hand-side call: outputs() already evaluated the law
        q = self.law(t, inputs["x"], inputs["x_ref"], inputs["W"])
        on = t >= self.t_on
        q["u"] = torch.where(on, q["u"], torch.zeros_like(q["u"]))
        q["cost_rate"] = torch.where(on, q["cost_rate"], torch.zeros_like(q["cost_rate"]))
        self._cache = (key, q)
        return q

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        q = self._gated(t, inputs)
        return {k: q[k] for k in self.output_names}

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        return {"J": self._gated(t, inputs)["cost_rate"]}
