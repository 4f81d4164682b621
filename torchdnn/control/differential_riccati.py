"""The differential Riccati equation as a loop component (book 6.75, 8.5.2 method 3)."""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.linalg.matrices import as_matrix
from torchdnn.linalg.riccati import riccati_rhs, solve_riccati
from torchdnn.sim.component import Component, Signals, StateDict


class DifferentialRiccati(Component):
    """State ``P`` (n, n) with ``-P' = A^T P + P R P + P A + Q`` (book 6.75), integrated
    forward alongside the loop from ``P(0)`` = the algebraic solution (6.25) or ``P0``.

    ``A`` (n, n), ``R`` (the book's Lambda in ch. 6/7) and ``Q``: matrices, vectors
    (diagonal) or scalars (times I). Inputs ``A``, ``R``, ``Q`` are optional: wire them
    for time-varying ``A_t``, ``R_t``, ``Q_t`` (ch. 7, 10); unwired they are the constants.
    Output ``P``, symmetrised. Forward in time the algebraic solution is a repeller of this
    equation (see :func:`~torchdnn.linalg.riccati_rhs`): start at it unless A, R, Q vary.
    """

    A_const: Tensor
    R_const: Tensor
    Q_const: Tensor
    P0: Tensor

    input_names = ("A", "R", "Q")
    output_names = ("P",)
    feedthrough = ()

    def __init__(self, A, R, Q, *, P0=None, n: int | None = None):
        super().__init__()
        A_t = torch.as_tensor(A, dtype=torch.float64)
        n = n if n is not None else (A_t.shape[-1] if A_t.dim() else 1)
        for name, value in (("A", A), ("R", R), ("Q", Q)):
            self.register_buffer(f"{name}_const", as_matrix(name, value, n))
        P0_ = solve_riccati(self.A_const, self.R_const, self.Q_const) if P0 is None \
            else as_matrix("P0", P0, n)
        self.register_buffer("P0", P0_)
        self.state_shapes = {"P": (n, n)}

    def initial_state(self, batch, dtype, device) -> StateDict:
        return {"P": self.P0.to(dtype=dtype, device=device).expand(batch, *self.P0.shape).clone()}

    def has_default_input(self, name: str) -> bool:
        return True

    def default_input(self, name, batch, dtype, device) -> Tensor:
        return getattr(self, f"{name}_const").to(dtype=dtype, device=device)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        P = state["P"]
        return {"P": 0.5 * (P + P.transpose(-1, -2))}

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        P = state["P"]
        return {"P": riccati_rhs(0.5 * (P + P.transpose(-1, -2)), inputs["A"], inputs["R"],
                                 inputs["Q"])}
