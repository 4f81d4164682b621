"""Riccati-type gradient learning law (Poznyak, Yu, Sanchez & Perez, IEEE TNN 1999; book ch. 2).

``W1' = -K1 P D sigma(z)^T``, ``W2' = -K2 P D (phi(z) u)^T`` with ``D = x_hat - x`` and
``P = P^T > 0`` solving ``A^T P + P A + P R P + Q = 0`` (book 6.25). The weights are the
states of this component; the identifier reads them through its ``W1``/``W2`` inputs.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.laws.base import LearningLaw
from torchdnn.linalg.matrices import as_matrix, cast, matvec
from torchdnn.sim.component import Signals, StateDict
from torchdnn.validation import positive


class RiccatiLaw(LearningLaw):
    """On-line gradient law for a :class:`DNNIdentifier` (book ch. 2, eq. 2.26 form).

    ``P``: given (n, n) SPD, or solved from ``R``, ``Q`` with
    :func:`torchdnn.linalg.solve_riccati`. ``K1``, ``K2``: positive scalar gains.

    States ``W1`` (n, n) (and ``W2`` for ``input_mode='phi'``), initialised from the
    identifier's parameters. Inputs ``x_hat``, ``x`` (plant state), ``u``. Outputs
    ``V_D = D^T P D`` (the state part of the Lyapunov function) and, when ``W_star`` is
    given, ``V = D^T P D + sum_i tr(W~_i^T W~_i) / K_i`` (book 2.17).
    """

    identifier: DNNIdentifier

    P: Tensor

    def __init__(self, identifier: DNNIdentifier, *, K1: float = 1.0, K2: float = 1.0,
                 P=None, R=None, Q=None, W_star: dict[str, Tensor] | None = None):
        super().__init__()
        self.has_W2 = identifier.W2 is not None
        # W1 (n, k): k = n for DNNIdentifier; a MultilayerDNN's hidden width k (V1 fixed)
        self.declare_weights(identifier, ("W1", "W2") if self.has_W2 else ("W1",))
        n = identifier.n
        self.K1, self.K2 = positive("K1", K1), positive("K2", K2)
        if P is None:
            from torchdnn.linalg import solve_riccati

            R_ = as_matrix("R", 1.0 if R is None else R, n)
            Q_ = as_matrix("Q", 1.0 if Q is None else Q, n)
            P_ = solve_riccati(identifier.A, R_, Q_)
        else:
            P_ = as_matrix("P", P, n)
            if not torch.allclose(P_, P_.T) or bool((torch.linalg.eigvalsh(P_) <= 0).any()):
                raise ValueError("P: expected a symmetric positive definite matrix")
        self.register_buffer("P", P_)
        self.input_shapes = {"x_hat": (n,), "x": (n,), "u": (identifier.m,)}
        self.output_names = ("V_D",) + (("V",) if W_star is not None else ())
        self.feedthrough = ("x_hat", "x")
        self.W_star = {k: torch.as_tensor(v, dtype=torch.float64) for k, v in
                       (W_star or {}).items()}

    def gain(self, D: Tensor) -> Tensor | None:
        """Scalar factor ``s_t`` (B, 1, 1) multiplying the law; ``None`` (= 1) here, dead
        zones override."""
        return None

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        x_hat, x = inputs["x_hat"], inputs["x"]
        D = x_hat - x
        PD = matvec(cast(self.P, D), D).unsqueeze(-1)
        s = self.gain(D)
        if s is not None:
            PD = s * PD
        ident = self.identifier
        out = {"W1": (-self.K1 * PD) * ident.features(x_hat, x).unsqueeze(-2)}
        if self.has_W2:
            pu = ident.input_features(x_hat, inputs["u"], x)
            out["W2"] = (-self.K2 * PD) * pu.unsqueeze(-2)
        return out

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        D = inputs["x_hat"] - inputs["x"]
        VD = (matvec(cast(self.P, D), D) * D).sum(-1)
        out = {"V_D": VD}
        if self.W_star:
            V = VD
            for k, gain in (("W1", self.K1), ("W2", self.K2)):
                if k in state and k in self.W_star:
                    Wt = state[k] - self.W_star[k].to(D)
                    V = V + (Wt**2).sum((-2, -1)) / gain
            out["V"] = V
        return out
