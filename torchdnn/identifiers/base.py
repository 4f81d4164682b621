"""What all identifiers share: the state ``x_hat``, the input ``u``, and weights that are
either the module's parameters or per-sample loop signals fed by a learning law."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from torchdnn.linalg.matrices import as_matrix
from torchdnn.sim.component import Component, StateDict
from torchdnn.validation import finite_tensor


def check_hurwitz(name: str, A: Tensor) -> None:
    """``ValueError`` naming ``name`` unless ``A`` is finite and Hurwitz (finiteness first:
    ``eigvals`` of a non-finite matrix hangs or crashes inside LAPACK)."""
    finite_tensor(name, A)
    eig = torch.linalg.eigvals(A)
    if not bool((eig.real < 0).all()):
        raise ValueError(f"{name}: must be Hurwitz (all eigenvalues with negative real part), "
                         f"eigenvalues are {eig.tolist()}")


def hurwitz_matrix(A, n: int) -> Tensor:
    """The identifier's ``A`` (n, n) from a scalar, vector or matrix; must be Hurwitz."""
    A_ = as_matrix("A", A, n)
    check_hurwitz("A", A_)
    return A_


def weight_shape_error(name: str, expected: tuple[int, ...], got) -> ValueError:
    return ValueError(f"{name}: expected shape {expected}, got {tuple(got)}")


def init_weight(name: str, value, shape: tuple[int, ...], eye: bool = False) -> Tensor:
    """Initial weight of ``shape`` (float64): ``value``, or zeros / identity when None."""
    if value is None:
        return torch.eye(*shape, dtype=torch.float64) if eye else \
            torch.zeros(shape, dtype=torch.float64)
    v = finite_tensor(name, torch.as_tensor(value, dtype=torch.float64))
    if v.shape != shape:
        raise weight_shape_error(name, shape, v.shape)
    return v.clone()


def input_matrix_of(value, n: int, m: int) -> Tensor:
    """The known input matrix ``B`` (n, m) of a ``+ B u`` identifier (default: identity)."""
    B = torch.eye(n, m, dtype=torch.float64) if value is None else \
        torch.as_tensor(value, dtype=torch.float64)
    if B.shape != (n, m):
        raise weight_shape_error("input_matrix", (n, m), B.shape)
    return finite_tensor("input_matrix", B)


def initial_vector(name: str, value, n: int) -> Tensor:
    """An initial state ``(n,)`` or ``(B, n)`` (default zeros) as float64."""
    v = torch.zeros(n) if value is None else torch.as_tensor(value)
    if v.shape[-1:] != (n,):
        raise weight_shape_error(name, (n,), v.shape)
    return finite_tensor(name, v.to(torch.float64))


class Identifier(Component):
    """Base of the identifiers. Subclasses set ``n``, ``m``, ``series_parallel``,
    ``weight_names`` (their ``nn.Parameter`` weights) and the buffer ``x_hat0``.

    State ``x_hat`` (n,); ``u`` (B, m) is zero when unwired; a weight input left unwired
    is the module's own parameter, so a trained identifier runs as is.
    """

    weight_names: tuple[str, ...] = ()

    def _z(self, x_hat: Tensor, x: Tensor | None) -> Tensor:
        """The network's input: the plant state (series-parallel) or ``x_hat``."""
        if self.series_parallel:
            if x is None:
                raise ValueError("x: a series-parallel identifier needs the plant state")
            return x
        return x_hat

    def initial_state(self, batch, dtype, device) -> StateDict:
        x0 = self.x_hat0.to(dtype=dtype, device=device)
        return {"x_hat": x0.expand(batch, self.n).clone() if x0.dim() == 1 else x0.clone()}

    def has_default_input(self, name: str) -> bool:
        return name == "u" or name in self.weight_names

    def default_input(self, name, batch, dtype, device) -> Tensor:
        if name == "u":
            return torch.zeros(batch, self.m, dtype=dtype, device=device)
        return getattr(self, name).to(dtype=dtype, device=device)

    @torch.no_grad()
    def load_weights(self, weights: dict[str, Tensor] | Tensor, sample: int = 0) -> None:
        """Copy learned weights (per-sample or batched ``(B, ...)``, e.g.
        ``trajectory.final_state()["law"]``) into the parameters; a bare tensor is
        accepted when the identifier has a single weight."""
        if not isinstance(weights, dict):
            if len(self.weight_names) != 1:
                raise ValueError(f"weights: expected a dict with keys {self.weight_names}")
            weights = {self.weight_names[0]: weights}
        for name, value in weights.items():
            param = getattr(self, name, None) if name in self.weight_names else None
            if not isinstance(param, nn.Parameter):
                raise ValueError(f"weights: {name!r} is not a weight of this identifier; "
                                 f"weights are {self.weight_names}")
            value = torch.as_tensor(value)
            v = value[sample] if value.dim() == param.dim() + 1 else value
            if v.shape != param.shape:
                raise weight_shape_error(name, tuple(param.shape), v.shape)
            param.copy_(v.to(param.dtype))
