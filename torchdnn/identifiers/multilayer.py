"""Multilayer differential neural network (book 6.36 without observer terms; Yu & Poznyak).

    x_hat' = A x_hat + W1 sigma(V1 z) + W2 phi(V2 z) u,

``z = x_hat`` (parallel) or the measured ``x`` (series-parallel).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from torchdnn.identifiers.activations import Sigmoid, make_activation
from torchdnn.identifiers.base import (
    Identifier,
    hurwitz_matrix,
    init_weight,
    initial_vector,
    input_matrix_of,
    place,
)
from torchdnn.linalg.matrices import matvec
from torchdnn.sim.component import Signals, StateDict

WEIGHTS = ("W1", "V1", "W2", "V2")


class MultilayerDNN(Identifier):
    """Two-layer DNN identifier, conventions as :class:`~torchdnn.identifiers.dnn.DNNIdentifier`.

    Shapes: ``A`` (n, n) Hurwitz; hidden layer ``V1`` (k, n), output layer ``W1`` (n, k),
    ``sigma`` elementwise on ``V1 z`` (k,). Input term by ``input_mode``:

    * ``"phi"``: ``W2 (phi(V2 z) * u)``, i.e. ``phi(.) = diag(phi_j)`` as in book 6.2,
      ``V2`` (m, n), ``W2`` (n, m);
    * ``"direct"``: ``B u`` with known ``input_matrix`` (n, m), default identity;
    * ``"none"``.

    Defaults: ``k = n``; ``V1`` by ``V_init``: ``"random"`` (default) draws
    ``V1 = V_scale * N(0, 1) / sqrt(n)`` (k, n) from a generator seeded by ``seed``
    (default 0), so that ``V1 z`` is O(V_scale) for z = O(1) and every hidden unit gets
    its own feature and gradient; ``"identity"`` is ``V1 = I`` (k = n: the single-layer
    DNN), padded with zero rows for k > n (those units then share a zero feature and
    gradient, and never differentiate). ``W1 = 0``, ``W2 = I``, ``V2 = I``; ``A = -I``.
    ``dtype`` (default: torch's default dtype) and ``device`` (default cpu) of the
    parameters and buffers. State ``x_hat`` (n,); inputs ``x``
    (series-parallel), ``u``, and the weights ``W1, V1 (, W2, V2)`` as per-sample loop
    signals (B, ...) from a learning law; unwired weights fall back to the parameters.
    """

    x_hat0: Tensor

    A: Tensor
    B: Tensor
    W1: nn.Parameter
    V1: nn.Parameter
    W2: nn.Parameter | None
    V2: nn.Parameter | None

    def __init__(self, n: int, m: int = 0, *, k: int | None = None, A=-1.0,
                 sigma: nn.Module | str | dict | None = None,
                 phi: nn.Module | str | dict | None = None, input_mode: str = "direct",
                 input_matrix=None, series_parallel: bool = False, W1=None, V1=None,
                 W2=None, V2=None, x_hat0=None, V_init: str = "random",
                 V_scale: float = 1.0, seed: int = 0,
                 dtype: torch.dtype | None = None, device: torch.device | str | None = None):
        super().__init__()
        if n < 1:
            raise ValueError(f"n: expected >= 1, got {n}")
        k = n if k is None else int(k)
        if k < 1:
            raise ValueError(f"k: expected >= 1 hidden units, got {k}")
        if input_mode not in ("phi", "direct", "none"):
            raise ValueError(f"input_mode: expected 'phi', 'direct' or 'none', got {input_mode!r}")
        if input_mode == "none":
            m = 0
        if input_mode != "none" and m < 1:
            raise ValueError(f"m: input_mode={input_mode!r} needs m >= 1 inputs")
        self.n, self.m, self.k = n, m, k
        self.input_mode, self.series_parallel = input_mode, series_parallel
        self.register_buffer("A", hurwitz_matrix(A, n))
        self.sigma = make_activation(sigma if sigma is not None else Sigmoid())
        self.phi = make_activation(phi if phi is not None else Sigmoid(0.2, 0.2, 0.05))
        self.W1 = nn.Parameter(init_weight("W1", W1, (n, k)))
        if V1 is None and V_init == "random":
            g = torch.Generator().manual_seed(int(seed))
            V1 = (float(V_scale) / math.sqrt(n)) * torch.randn(k, n, generator=g,
                                                                 dtype=torch.float64)
        elif V_init not in ("random", "identity"):
            raise ValueError(f"V_init: expected 'random' or 'identity', got {V_init!r}")
        self.V1 = nn.Parameter(init_weight("V1", V1, (k, n), eye=True))
        self.W2 = self.V2 = None
        if input_mode == "phi":
            self.W2 = nn.Parameter(init_weight("W2", W2, (n, m), eye=True))
            self.V2 = nn.Parameter(init_weight("V2", V2, (m, n), eye=True))
        if input_mode == "direct":
            self.register_buffer("B", input_matrix_of(input_matrix, n, m))
        self.register_buffer("x_hat0", initial_vector("x_hat0", x_hat0, n))
        self.state_shapes = {"x_hat": (n,)}
        names = (["x"] if series_parallel else []) + (["u"] if m else [])
        self.input_names = tuple(names + list(self.weight_names))
        self.feedthrough = ()
        place(self, dtype, device)

    @property  # derived from input_mode: read-only here, a plain attribute in the base
    def weight_names(self) -> tuple[str, ...]:  # type: ignore[override]
        return WEIGHTS if self.input_mode == "phi" else WEIGHTS[:2]

    def weight_shapes(self) -> dict[str, tuple[int, ...]]:
        return {k: tuple(getattr(self, k).shape) for k in self.weight_names}

    # -- pieces the learning laws reuse ------------------------------------------------
    def hidden(self, x_hat: Tensor, x: Tensor | None = None, V1: Tensor | None = None) -> Tensor:
        """``V1 z`` (B, k)."""
        return matvec(self.V1 if V1 is None else V1, self._z(x_hat, x))

    def features(self, x_hat: Tensor, x: Tensor | None = None,
                 V1: Tensor | None = None) -> Tensor:
        """``sigma(V1 z)`` (B, k)."""
        return self.sigma(self.hidden(x_hat, x, V1))

    def input_hidden(self, x_hat: Tensor, x: Tensor | None = None,
                     V2: Tensor | None = None) -> Tensor:
        """``V2 z`` (B, m)."""
        V = self.V2 if V2 is None else V2
        assert V is not None  # only phi mode (which has V2) reads the input layer
        return matvec(V, self._z(x_hat, x))

    def input_features(self, x_hat: Tensor, u: Tensor, x: Tensor | None = None,
                       V2: Tensor | None = None) -> Tensor:
        """``phi(V2 z) * u`` (B, m) for ``input_mode='phi'``."""
        return self.phi(self.input_hidden(x_hat, x, V2)) * u

    def vector_field(self, x_hat: Tensor, u: Tensor | None = None, x: Tensor | None = None,
                     W1: Tensor | None = None, V1: Tensor | None = None,
                     W2: Tensor | None = None, V2: Tensor | None = None) -> Tensor:
        """``x_hat'`` (B, n); weights shared (2-d) or per sample (B, ., .)."""
        W1 = self.W1 if W1 is None else W1
        out = x_hat @ self.A.to(x_hat.dtype).T + matvec(W1, self.features(x_hat, x, V1))
        if self.input_mode == "phi":
            W2 = self.W2 if W2 is None else W2
            assert W2 is not None and u is not None  # phi mode: W2 exists, u defaults to 0
            out = out + matvec(W2, self.input_features(x_hat, u, x, V2))
        elif self.input_mode == "direct":
            assert u is not None  # direct mode has m >= 1 inputs
            out = out + u @ self.B.to(u.dtype).T
        return out

    # -- Component ---------------------------------------------------------------------
    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        return {"x_hat": self.vector_field(
            state["x_hat"], inputs.get("u"), inputs.get("x"), inputs["W1"], inputs["V1"],
            inputs.get("W2"), inputs.get("V2"))}
