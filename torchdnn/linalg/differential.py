"""The differential Riccati equation as a loop component (book 6.75, 8.5.2 method 3)."""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.linalg.riccati import riccati_rhs, solve_riccati
from torchdnn.sim.component import Component, Signals, StateDict


class DifferentialRiccati(Component):
    """State ``P`` (n, n) with ``P' = -(A^T P + P A + P R P + Q)`` (book 6.75), integrated
    forward alongside the loop from ``P(0)`` = the algebraic solution (default) or ``P0``.

    ``A``, ``R``, ``Q``: constant (n, n) matrices, or inputs of the same names when
    ``inputs=("A", "R", "Q")`` lists them (time-varying ``R_t``, ``Q_t`` as in ch. 7/10).
    The state is symmetrised at every evaluation. Note: forward in time the algebraic
    solution is a repeller of this equation (see :func:`riccati_rhs`), so a P(0) off the
    algebraic solution drifts; start it at the solution unless R, Q vary.
    """

    output_names = ("P",)
    feedthrough = ()

    def __init__(self, A: Tensor, R: Tensor, Q: Tensor, *, P0: Tensor | None = None,
                 inputs: tuple[str, ...] = ()):
        super().__init__()
        A, R, Q = (torch.as_tensor(v, dtype=torch.float64) for v in (A, R, Q))
        n = A.shape[-1]
        for name, v in (("A", A), ("R", R), ("Q", Q)):
            if v.shape != (n, n):
                raise ValueError(f"{name}: expected shape ({n}, {n}), got {tuple(v.shape)}")
        bad = set(inputs) - {"A", "R", "Q"}
        if bad:
            raise ValueError(f"inputs: expected a subset of ('A', 'R', 'Q'), got {sorted(bad)}")
        self.register_buffer("A", A)
        self.register_buffer("R", R)
        self.register_buffer("Q", Q)
        P0 = solve_riccati(A, R, Q) if P0 is None else torch.as_tensor(P0, dtype=torch.float64)
        if P0.shape != (n, n):
            raise ValueError(f"P0: expected shape ({n}, {n}), got {tuple(P0.shape)}")
        self.register_buffer("P0", P0)
        self.state_shapes = {"P": (n, n)}
        self.input_names = tuple(inputs)

    def initial_state(self, batch, dtype, device) -> StateDict:
        return {"P": self.P0.to(dtype=dtype, device=device).expand(batch, *self.P0.shape).clone()}

    def _matrices(self, inputs: Signals, dtype) -> tuple[Tensor, Tensor, Tensor]:
        return tuple(inputs[k] if k in inputs else getattr(self, k).to(dtype)
                     for k in ("A", "R", "Q"))

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        P = state["P"]
        return {"P": 0.5 * (P + P.transpose(-1, -2))}

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        P = state["P"]
        A, R, Q = self._matrices(inputs, P.dtype)
        return {"P": riccati_rhs(0.5 * (P + P.transpose(-1, -2)), A, R, Q)}
