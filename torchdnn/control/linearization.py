"""Direct linearisation ``u1`` of the neuro-controller (book 6.8-6.9).

The identifier ``x_hat' = A x_hat + W1 sigma(z) + G(z) u`` (``G = W2 phi(z)`` or a known
input matrix ``B``) gives the plant model ``x' = A x + W1 sigma(z) + G u + d`` (6.4). With
``u = G^+ (v1 + u2)`` and ``v1 = phi(x*, t) - A x* - W1 sigma(z)`` (6.9) the tracking
error ``D* = x - x*`` obeys ``D*' = A D* + u2 + d`` (6.10) wherever ``G G^+ = I``; the
compensators of :mod:`torchdnn.control.compensators` choose the state-space term ``u2``.
"""

from __future__ import annotations

import warnings

import torch
from torch import Tensor

from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.linalg.matrices import matvec
from torchdnn.sim.component import Component, Signals, StateDict


class IllConditionedError(RuntimeError):
    """Raised (``on_ill="raise"``) when ``W2 phi(z)`` is numerically singular."""


def regularized_pinv(G: Tensor, reg: float) -> tuple[Tensor, Tensor]:
    """Tikhonov-regularised pseudo-inverse ``V diag(s / (s^2 + lam^2)) U^T`` and ``cond``.

    ``G``: (B, n, m). ``lam = reg * s_max`` (relative; ``reg = 0`` gives the Moore-Penrose
    inverse with singular values below ``eps s_max`` dropped). Returns ``G^+`` (B, m, n) and
    the condition number ``s_max / s_min`` (B,) (``inf`` for an exactly singular ``G``).
    """
    U, s, Vh = torch.linalg.svd(G, full_matrices=False)
    smax = s[..., :1]
    lam = reg * smax
    tiny = torch.finfo(G.dtype).eps * smax.clamp_min(torch.finfo(G.dtype).tiny)
    inv = torch.where(s > tiny, s / (s**2 + lam**2), torch.zeros_like(s))
    pinv = Vh.transpose(-1, -2) @ (inv.unsqueeze(-1) * U.transpose(-1, -2))
    smin = s[..., -1]
    cond = torch.where(smin > 0, smax[..., 0] / smin.clamp_min(torch.finfo(G.dtype).tiny),
                       torch.full_like(smin, float("inf")))
    return pinv, cond


class DirectLinearization(Component):
    """Direct-linearisation controller part (book 6.9) wrapping a :class:`DNNIdentifier`.

    Inputs: ``x_hat`` (n,), ``x`` (series-parallel identifiers only), the weights ``W1``
    (and ``W2`` for ``input_mode='phi'``) as the identifier reads them, the reference
    ``x_ref`` (n,) and its derivative ``dx_ref`` = ``phi(x*, t)`` (n,).

    Outputs: ``v1 = phi(x*, t) - A x* - W1 sigma(z)`` (n,) (state-space part),
    ``u1 = G^+ v1`` (m,), ``G_pinv`` (m, n) (regularised, for mapping the compensation),
    ``cond`` (condition number of G, per sample) and ``ill`` (1.0 where ``cond > cond_max``).

    ``reg``: relative Tikhonov regularisation of the pseudo-inverse (``lam = reg s_max``),
    which bounds ``|G^+| <= 1 / (2 lam)`` near singularity instead of returning huge inputs.
    ``on_ill``: ``"flag"`` (only the ``ill`` output), ``"warn"`` (also a ``RuntimeWarning``)
    or ``"raise"`` (:class:`IllConditionedError`).
    """

    feedthrough = None

    def __init__(self, identifier: DNNIdentifier, *, reg: float = 1e-4, cond_max: float = 1e6,
                 on_ill: str = "flag"):
        super().__init__()
        if identifier.input_mode == "none":
            raise ValueError("identifier: needs an input term (input_mode 'phi' or 'direct')")
        if on_ill not in ("flag", "warn", "raise"):
            raise ValueError(f"on_ill: expected 'flag', 'warn' or 'raise', got {on_ill!r}")
        if reg < 0:
            raise ValueError(f"reg: expected >= 0, got {reg}")
        self.identifier = identifier
        self.reg, self.cond_max, self.on_ill = float(reg), float(cond_max), on_ill
        names = ["x_hat"] + (["x"] if identifier.series_parallel else []) + ["W1"]
        if identifier.input_mode == "phi":
            names.append("W2")
        self.input_names = (*names, "x_ref", "dx_ref")
        self.output_names = ("v1", "u1", "G_pinv", "cond", "ill")

    def has_default_input(self, name: str) -> bool:
        return name in ("W1", "W2")

    def default_input(self, name, batch, dtype, device) -> Tensor:
        return getattr(self.identifier, name).detach().to(dtype=dtype, device=device)

    def input_gain(self, x_hat: Tensor, x: Tensor | None, W2: Tensor | None) -> Tensor:
        """``G`` (B, n, m): ``W2 diag(phi(z))`` or the identifier's ``B``."""
        ident = self.identifier
        batch = x_hat.shape[0]
        if ident.input_mode == "direct":
            return ident.B.to(x_hat.dtype).expand(batch, -1, -1)
        W2 = W2 if W2 is not None else ident.W2.to(x_hat.dtype)  # type: ignore[union-attr]  # phi
        phi = ident.phi(ident._z(x_hat, x))
        return W2 * phi.unsqueeze(-2)  # (B, n, n) W2[i, j] phi_j

    def _constant_pinv(self, x_hat: Tensor) -> tuple[Tensor, Tensor]:
        key = (x_hat.dtype, x_hat.device)
        if getattr(self, "_pinv_key", None) != key:
            B = self.identifier.B.to(dtype=x_hat.dtype, device=x_hat.device).unsqueeze(0)
            self._pinv, self._cond = regularized_pinv(B, self.reg)
            self._pinv_key = key
        batch = x_hat.shape[0]
        return self._pinv.expand(batch, -1, -1), self._cond.expand(batch)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        ident = self.identifier
        x_hat, x = inputs["x_hat"], inputs.get("x")
        x_ref, dx_ref = inputs["x_ref"], inputs["dx_ref"]
        A = ident.A.to(x_hat.dtype)
        v1 = dx_ref - x_ref @ A.T - matvec(inputs["W1"], ident.features(x_hat, x))
        if self.identifier.input_mode == "direct":  # constant B: pseudo-inverse once
            pinv, cond = self._constant_pinv(x_hat)
        else:
            pinv, cond = regularized_pinv(self.input_gain(x_hat, x, inputs.get("W2")), self.reg)
        ill = cond > self.cond_max
        if self.on_ill != "flag" and bool(ill.any()):
            msg = (f"DirectLinearization: W2 phi(x_hat) is ill-conditioned at t={float(t):.4g} "
                   f"(cond = {float(cond.max()):.3g} > cond_max = {self.cond_max:.3g})")
            if self.on_ill == "raise":
                raise IllConditionedError(msg)
            warnings.warn(msg, RuntimeWarning, stacklevel=2)
        v1 = v1.expand(x_hat.shape[0], -1)
        u1 = (pinv @ v1.unsqueeze(-1)).squeeze(-1)
        return {"v1": v1, "u1": u1, "G_pinv": pinv, "cond": cond, "ill": ill.to(x_hat.dtype)}


class CompensatedInput(Component):
    """Plant input ``u = u1 + G^+ u2`` (book 6.8): linearisation plus mapped compensation.

    Inputs ``u1`` (m,), ``u2`` (n,) (state-space compensation; zero when unwired) and
    ``G_pinv`` (m, n) (when unwired ``u2`` is used as is, i.e. ``G = I``). Output ``u``.
    """

    input_names = ("u1", "u2", "G_pinv")
    output_names = ("u",)

    def has_default_input(self, name: str) -> bool:
        return name in ("u2", "G_pinv")

    def default_input(self, name, batch, dtype, device) -> Tensor:
        return torch.zeros((), dtype=dtype, device=device)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        u1, u2, Gp = inputs["u1"], inputs["u2"], inputs["G_pinv"]
        if Gp.dim() == 3 and u2.dim() == 2:
            u2 = (Gp @ u2.unsqueeze(-1)).squeeze(-1)
        return {"u": u1 + u2}


class InputAverage(Component):
    """Moving average ``u_avg = (U_t - U_{t-tau}) / tau`` of the input, ``U' = u``.

    Feeds the ``u`` input of an algebraic learning law that differentiates the plant
    state over ``tau`` (:class:`torchdnn.laws.sliding_mode.SlidingModeLaw`): its estimate
    ``(x_t - x_{t-tau}) / tau`` contains the *averaged* applied input, which this block
    matches, and its output depends only on states, which breaks the algebraic loop
    controller -> law -> weights -> controller. State ``U`` (m,); inputs ``u`` and ``U``
    (wire ``U`` to this block's own state, e.g. ``"avg.U": "avg.U"``); output ``u_avg``.
    """

    input_names = ("u", "U")
    output_names = ("u_avg",)
    feedthrough = ("U",)

    def __init__(self, m: int, tau: float):
        super().__init__()
        if not tau > 0:
            raise ValueError(f"tau: expected > 0 s, got {tau}")
        self.tau = float(tau)
        self.state_shapes = {"U": (m,)}
        self.delays = {"U": self.tau}

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        return {"u_avg": (inputs["U"] - inputs.delayed("U", self.tau)) / self.tau}

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        return {"U": inputs["u"].expand_as(state["U"])}
