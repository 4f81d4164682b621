"""Sliding-mode learning of the DNN weights (book ch. 3 and 7; Poznyak, Yu, Sira-Ramirez &
Sanchez 1998), reconstructed as in ``docs/theory/identification.md`` (reconstructions).

With ``D = x_hat - x`` and the backward-difference derivative estimate
``xdot_est = (x_t - x_{t-tau}) / tau`` the weights are chosen *algebraically*:

    W1_t = [xdot_est - A x_hat - B u - P sgn(D)] sigma^T / (sigma^T sigma),

so that ``W1_t sigma = xdot_est - A x_hat - B u - P sgn(D)`` and the error obeys

    D' = (xdot_est - x') - P sgn(D),

a sliding mode on ``D = 0`` once the gain ``P`` (a gain, not a Riccati solution; book
ch. 7: P = diag(20, 20, 20), tau = 0.01 s) exceeds the derivative-estimate error
``|xdot_est - x'| ~ tau |x''| / 2``. With ``V = D^T D / 2``:
``V' = D^T (xdot_est - x') - D^T P sgn(D) <= -sum_i |D_i| (P_ii - |e_i|)`` (diagonal P).
``boundary_layer = phi > 0`` replaces ``sgn(D)`` by ``sat(D / phi)`` (less chattering,
error then in a band of width ~ phi).
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.laws.base import LearningLaw
from torchdnn.linalg.matrices import as_matrix, cast, matvec
from torchdnn.sim.component import Signals, StateDict


class SlidingModeLaw(LearningLaw):
    """Output-only component producing ``W1`` (B, n, n) for a :class:`DNNIdentifier`.

    Inputs: ``x_hat`` (identifier state), ``x`` (plant state, a *state* signal: its past
    is read from the loop history with delay ``tau``), ``u`` (the plant input, zero when
    unwired). Outputs: ``W1`` (wire ``dnn.W1`` to ``law.W1``) and ``V = |D|^2 / 2``.

    The outputs depend on ``x_hat``, ``x`` and ``u`` (``feedthrough``). Identification
    wires ``u`` to the plant's input source; if ``u`` came from a controller that reads
    ``W1`` the loop reports an algebraic loop (break it with a filter on ``u``).
    For ``input_mode='phi'`` the input term uses the identifier's fixed ``W2`` parameter.
    Needs a fixed-step method (euler/rk4) with ``dt <= tau``. ``eps`` regularises
    ``sigma^T sigma`` (sigma is never 0 for the default sigmoid away from one point).
    """

    identifier: DNNIdentifier

    P: Tensor

    output_names = ("W1", "V")

    def __init__(self, identifier: DNNIdentifier, *, P=20.0, tau: float = 0.01,
                 boundary_layer: float = 0.0, eps: float = 1e-9):
        super().__init__()
        if not isinstance(identifier, DNNIdentifier):
            raise TypeError(f"identifier: expected a DNNIdentifier, got {type(identifier)}")
        n = identifier.n
        self.declare_weights(identifier, ("W1",), states=False)
        P_ = as_matrix("P", P, n)
        if bool((torch.linalg.eigvals(P_).real <= 0).any()):
            raise ValueError(f"P: expected a positive (definite) gain, got {P_.tolist()}")
        self.register_buffer("P", P_)
        tau = float(tau)
        if not tau > 0:
            raise ValueError(f"tau: expected a positive delay (s), got {tau}")
        if boundary_layer < 0:
            raise ValueError(f"boundary_layer: expected >= 0, got {boundary_layer}")
        if not eps > 0:
            raise ValueError(f"eps: expected > 0, got {eps}")
        self.tau, self.boundary_layer, self.eps = tau, float(boundary_layer), float(eps)
        self.input_shapes = {"x_hat": (n,), "x": (n,), "u": (identifier.m,)}
        self.output_shapes = {"W1": (n, n), "V": ()}
        self.feedthrough = None
        self.delays = {"x": tau}

    def switching(self, D: Tensor) -> Tensor:
        """``sgn(D)`` or ``sat(D / phi)`` (B, n)."""
        if self.boundary_layer > 0:
            return (D / self.boundary_layer).clamp(-1.0, 1.0)
        return torch.sign(D)

    def derivative_estimate(self, inputs: Signals) -> Tensor:
        """``(x_t - x_{t-tau}) / tau`` (B, n)."""
        return (inputs["x"] - inputs.delayed("x", self.tau)) / self.tau

    def weights(self, t: Tensor, inputs: Signals) -> Tensor:
        ident = self.identifier
        x_hat, x = inputs["x_hat"], inputs["x"]
        D = x_hat - x
        target = self.derivative_estimate(inputs) - matvec(cast(ident.A, D), x_hat) \
            - matvec(cast(self.P, D), self.switching(D))
        u: Tensor = inputs.get("u")  # type: ignore[assignment]  # used only with an input mode
        if not inputs.is_default("u"):  # the default input is 0: no input term
            if ident.input_mode == "direct":
                target = target - matvec(cast(ident.B, D), u)
            elif ident.input_mode == "phi":
                target = target - matvec(cast(ident.W2, D),  # type: ignore[arg-type]  # phi: W2
                                         ident.input_features(x_hat, u, x))
        s = ident.features(x_hat, x)
        return target.unsqueeze(-1) * (s / ((s * s).sum(-1, keepdim=True) + self.eps)
                                       ).unsqueeze(-2)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        D = inputs["x_hat"] - inputs["x"]
        return {"W1": self.weights(t, inputs), "V": 0.5 * (D * D).sum(-1)}
