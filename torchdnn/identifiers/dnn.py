"""Single-layer differential neural network identifier (book 6.2, 7.2, 10.14)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from torchdnn.identifiers.activations import Sigmoid, make_activation
from torchdnn.identifiers.base import (  # noqa: F401  (re-exported for the laws)
    Identifier,
    check_hurwitz,
    hurwitz_matrix,
    init_weight,
    initial_vector,
    input_matrix_of,
    place,
    weight_shape_error,
)
from torchdnn.linalg.matrices import cast, matvec
from torchdnn.sim.component import Signals, StateDict


class DNNIdentifier(Identifier):
    """``x_hat' = A x_hat + W1 sigma(z) + W2 phi(z) u`` (book 6.2) or ``... + B u``.

    ``z = x_hat`` (parallel, default) or the measured plant state ``x``
    (``series_parallel=True``). Shapes: ``A`` (n, n) Hurwitz; ``W1`` (n, n): ``sigma`` acts
    elementwise; input term, by ``input_mode``:

    * ``"phi"``: ``W2 phi(z) u`` with ``phi(z) = diag(phi_j(z_j))`` (m = n, book 6.2 and
      8.5.1), ``W2`` (n, n);
    * ``"direct"``: ``B u`` with a known ``input_matrix`` B (n, m), default identity
      (book ch. 7 identifier ``x_hat' = A x_hat + W1 sigma(x_hat) + u``; Ricalde eq. 34);
    * ``"none"``: no input.

    States: ``x_hat`` (n,). Inputs: ``x`` (series-parallel only), ``u`` (zero when
    unwired), ``W1`` and ``W2`` (per-sample weights from a learning law; when unwired the
    module's own parameters are used, so a trained identifier runs as is).

    This is the ``k = n``, ``V1 = V2 = I`` case of the general form
    ``W1 sigma(V1 x_hat) + W2 phi(V2 x_hat) u`` (book 6.36); a hidden width ``k`` other
    than ``n`` is :class:`~torchdnn.identifiers.multilayer.MultilayerDNN` (``W1`` (n, k),
    ``V1`` (k, n)), which the Riccati and multilayer laws and gradient training accept.
    """

    x_hat0: Tensor

    A: Tensor
    B: Tensor
    W1: nn.Parameter
    W2: nn.Parameter | None

    def __init__(self, n: int, m: int = 0, *, A=-1.0, sigma: nn.Module | str | dict | None = None,
                 phi: nn.Module | str | dict | None = None, input_mode: str = "direct",
                 input_matrix=None, series_parallel: bool = False, W1=None, W2=None,
                 x_hat0=None,
                 dtype: torch.dtype | None = None, device: torch.device | str | None = None):
        super().__init__()
        if n < 1:
            raise ValueError(f"n: expected >= 1, got {n}")
        if input_mode not in ("phi", "direct", "none"):
            raise ValueError(f"input_mode: expected 'phi', 'direct' or 'none', got {input_mode!r}")
        if input_mode == "none":
            m = 0
        if input_mode == "phi" and m != n:
            raise ValueError(f"m: input_mode='phi' uses diag(phi(z)) u and needs m = n = {n}, "
                             f"got m={m}")
        if input_mode == "direct" and m < 1:
            raise ValueError("m: input_mode='direct' needs m >= 1 inputs")
        self.n, self.m, self.input_mode, self.series_parallel = n, m, input_mode, series_parallel
        self.register_buffer("A", hurwitz_matrix(A, n))
        self.sigma = make_activation(sigma if sigma is not None else Sigmoid())
        self.phi = make_activation(phi if phi is not None else Sigmoid(0.2, 0.2, 0.05))
        self.W1 = nn.Parameter(init_weight("W1", W1, (n, n)))
        if input_mode == "phi":
            self.W2 = nn.Parameter(init_weight("W2", W2, (n, n), eye=True))
        else:
            self.W2 = None
        if input_mode == "direct":
            self.register_buffer("B", input_matrix_of(input_matrix, n, m))
        self.register_buffer("x_hat0", initial_vector("x_hat0", x_hat0, n))
        self.state_shapes = {"x_hat": (n,)}
        names = ["u"] if m else []
        if series_parallel:
            names.insert(0, "x")
        names.append("W1")
        if self.W2 is not None:
            names.append("W2")
        self.input_names = tuple(names)
        self.input_shapes = {"x": (n,), "u": (m,), "W1": (n, n), "W2": (n, n)}
        self.weight_names = ("W1", "W2") if self.W2 is not None else ("W1",)
        self.feedthrough = ()
        place(self, dtype, device)

    # -- pieces the learning laws and controllers reuse ---------------------------------
    def features(self, x_hat: Tensor, x: Tensor | None = None) -> Tensor:
        """``sigma(z)`` (B, n) with ``z`` = x (series-parallel) or x_hat."""
        return self.sigma(self._z(x_hat, x))

    def input_features(self, x_hat: Tensor, u: Tensor, x: Tensor | None = None) -> Tensor:
        """``phi(z) u`` (B, n) for ``input_mode='phi'``."""
        return self.phi(self._z(x_hat, x)) * u

    def vector_field(self, x_hat: Tensor, u: Tensor | None = None, x: Tensor | None = None,
                     W1: Tensor | None = None, W2: Tensor | None = None) -> Tensor:
        """``x_hat'`` for ``x_hat`` (B, n), ``u`` (B, m), weights (n, k) or (B, n, k)."""
        W1 = self.W1 if W1 is None else W1
        s = self.features(x_hat, x)
        out = matvec(cast(self.A, x_hat), x_hat) + matvec(W1, s)
        if u is None:  # no input (or the zero default)
            return out
        if self.input_mode == "phi":
            W2 = self.W2 if W2 is None else W2
            assert W2 is not None  # phi mode has W2
            out = out + matvec(W2, self.input_features(x_hat, u, x))
        elif self.input_mode == "direct":
            out = out + matvec(cast(self.B, u), u)
        return out

    # -- Component ---------------------------------------------------------------------
    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        u = None if inputs.is_default("u") else inputs.get("u")  # the default u is 0
        return {"x_hat": self.vector_field(state["x_hat"], u, inputs.get("x"),
                                           inputs["W1"], inputs.get("W2"))}
