"""Recurrent high-order neural network (RHONN) identifier (Ricalde & Sanchez eqs. 1-4, 34;
Kosmatopoulos et al. 1995).

``x_hat' = A x_hat + W z(x) + u`` (series-parallel, Ricalde eq. 34): the high-order
terms ``z`` are evaluated at the measured plant state ``x``; the input enters directly
(same number of inputs as states). With ``series_parallel=False`` ``z`` is evaluated at
``x_hat`` instead (parallel RHONN, eq. 4).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from torchdnn.identifiers.activations import make_activation
from torchdnn.identifiers.base import (
    Identifier,
    hurwitz_matrix,
    init_weight,
    initial_vector,
    place,
)
from torchdnn.linalg.matrices import matvec
from torchdnn.sim.component import Signals, StateDict
from torchdnn.sim.shapes import static_shape

Term = Mapping[int, int] | Sequence[tuple[int, int]]


def ricalde_terms() -> list[dict[int, int]]:
    """The 12 high-order terms of Ricalde §V for n = 2, as ``{state index: power}``:
    ``[t1, t2, t1 t2, t1^2, t2^2, t1^2 t2^2, t1^3, t2^3, t1^3 t2^3, t1^4, t2^4, t1^4 t2^4]``
    with ``t_j = tanh(x_j)`` (use with ``activation="tanh"``)."""
    terms: list[dict[int, int]] = []
    for p in (1, 2, 3, 4):
        terms += [{0: p}, {1: p}, {0: p, 1: p}]
    return terms


def first_order_terms(n: int) -> list[dict[int, int]]:
    """``z = (S(x_1), ..., S(x_n))``: the first-order RHONN (a single-layer DNN)."""
    return [{j: 1} for j in range(n)]


class HighOrderTerms(nn.Module):
    """``z_k(x) = prod_{j in I_k} y_j^{d_j(k)}``, ``y_j = S(x_j)`` (Ricalde eqs. 1-2).

    ``index_sets``: one entry per term k = 1..L, a mapping (or pairs) ``j -> d_j(k)``
    (0-based state index j < n, integer power >= 1). ``activation``: ``"tanh"`` (Ricalde
    §V), ``"logistic"`` (``S(x) = 1/(1+exp(-beta x)) + eps``, eq. 3; dict form for
    parameters), any activation spec of :func:`make_activation`, or a module.
    Input ``x`` (B, n) -> ``z`` (B, L).
    """

    powers: Tensor
    factors: Tensor

    def __init__(self, index_sets: Sequence[Term], activation: str | dict | nn.Module = "tanh",
                 n: int | None = None):
        super().__init__()
        sets = [dict(s) for s in index_sets]
        if not sets:
            raise ValueError("index_sets: expected at least one high-order term")
        for k, s in enumerate(sets):
            if not s:
                raise ValueError(f"index_sets[{k}]: empty term")
            for j, d in s.items():
                if int(j) != j or j < 0 or int(d) != d or d < 1:
                    raise ValueError(f"index_sets[{k}]: expected state index >= 0 -> "
                                     f"integer power >= 1, got {j!r}: {d!r}")
        n_min = 1 + max(j for s in sets for j in s)
        n = n_min if n is None else int(n)
        if n < n_min:
            raise ValueError(f"n: the index sets use state {n_min - 1}, so n >= {n_min}, got {n}")
        D = torch.zeros(len(sets), n, dtype=torch.float64)
        for k, s in enumerate(sets):
            for j, d in s.items():
                D[k, int(j)] = float(d)
        # factor table: z_k = prod_f y_ext[F[k, f]] with y_ext = (1, y_1, ..., y_n)
        degree = int(D.sum(-1).max())
        F = torch.zeros(len(sets), degree, dtype=torch.int64)
        for k, s in enumerate(sets):
            idx = [int(j) + 1 for j, d in sorted(s.items()) for _ in range(int(d))]
            F[k, :len(idx)] = torch.tensor(idx, dtype=torch.int64)
        self.n, self.L = n, len(sets)
        self.index_sets = sets
        self.register_buffer("powers", D)  # (L, n) exponents d_j(k)
        self.register_buffer("factors", F)  # (L, max degree) indices into (1, y)
        self.activation = nn.Identity() if activation in ("identity", None) else \
            (_Tanh() if activation == "tanh" else make_activation(activation))

    def forward(self, x: Tensor) -> Tensor:
        if static_shape(x)[-1] != self.n:
            raise ValueError(f"HighOrderTerms: expected x with {self.n} columns, "
                             f"got {tuple(x.shape)}")
        y = self.activation(x)
        y_ext = torch.cat([torch.ones_like(y[..., :1]), y], dim=-1)  # (B, 1 + n)
        # integer powers as repeated products (exact, differentiable at y = 0)
        return y_ext[..., self.factors].prod(-1)  # (B, L)

    def extra_repr(self) -> str:
        return f"n={self.n}, L={self.L}"


class _Tanh(nn.Module):
    def forward(self, x: Tensor) -> Tensor:
        return torch.tanh(x)


class RHONN(Identifier):
    """RHONN identifier ``x_hat' = A x_hat + W z(x) + u`` (Ricalde eq. 34).

    ``n`` states = inputs; ``terms``: a :class:`HighOrderTerms` or its index sets
    (default :func:`ricalde_terms` for n = 2, else first-order terms); ``activation`` for
    index sets (default tanh); ``A``: scalar ``-lambda`` (Ricalde §V: A = -5 I), vector or
    (n, n) Hurwitz matrix. ``W`` (n, L) initial/own weights (default 0).

    States ``x_hat`` (n,). Inputs ``x`` (plant state; series-parallel only), ``u`` (n,;
    zero when unwired), ``W`` (per-sample weights (B, n, L) from a learning law, e.g.
    :class:`torchdnn.laws.projection.SigmaModificationLaw`; when unwired the module's
    parameter is used).
    """

    x_hat0: Tensor

    A: Tensor
    W: nn.Parameter

    def __init__(self, n: int = 2, terms: HighOrderTerms | Sequence[Term] | None = None, *,
                 activation: str | dict | nn.Module = "tanh", A=-5.0,
                 series_parallel: bool = True, W=None, x_hat0=None,
                 dtype: torch.dtype | None = None, device: torch.device | str | None = None):
        super().__init__()
        if n < 1:
            raise ValueError(f"n: expected >= 1, got {n}")
        if terms is None:
            terms = ricalde_terms() if n == 2 else first_order_terms(n)
        self.terms = terms if isinstance(terms, HighOrderTerms) else \
            HighOrderTerms(terms, activation, n)
        if self.terms.n != n:
            raise ValueError(f"terms: built for n={self.terms.n}, identifier has n={n}")
        self.n, self.m, self.L = n, n, self.terms.L
        self.series_parallel = bool(series_parallel)
        self.register_buffer("A", hurwitz_matrix(A, n))
        self.W = nn.Parameter(init_weight("W", W, (n, self.L)))
        self.weight_names = ("W",)
        self.register_buffer("x_hat0", initial_vector("x_hat0", x_hat0, n))
        self.state_shapes = {"x_hat": (n,)}
        self.input_names = ("x", "u", "W") if self.series_parallel else ("u", "W")
        self.feedthrough = ()
        place(self, dtype, device)

    # -- pieces reused by the learning laws and controllers ----------------------------
    def features(self, x_hat: Tensor, x: Tensor | None = None) -> Tensor:
        """``z`` (B, L) at the plant state ``x`` (series-parallel) or at ``x_hat``."""
        return self.terms(self._z(x_hat, x))

    def vector_field(self, x_hat: Tensor, u: Tensor | None = None, x: Tensor | None = None,
                     W: Tensor | None = None) -> Tensor:
        """``x_hat'`` (B, n) for ``x_hat`` (B, n), ``u`` (B, n), ``W`` (n, L) or (B, n, L)."""
        W = self.W if W is None else W
        out = x_hat @ self.A.to(x_hat.dtype).T + matvec(W, self.features(x_hat, x))
        return out if u is None else out + u

    # -- Component ---------------------------------------------------------------------
    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        return {"x_hat": self.vector_field(state["x_hat"], inputs["u"], inputs.get("x"),
                                           inputs["W"])}

    def extra_repr(self) -> str:
        return f"n={self.n}, L={self.L}, series_parallel={self.series_parallel}"
