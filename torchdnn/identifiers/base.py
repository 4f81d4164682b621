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


def place(module: nn.Module, dtype: torch.dtype | None, device: torch.device | str | None
          ) -> None:
    """Move a freshly built module's floating parameters and buffers to ``dtype``
    (default: torch's default dtype, :func:`torch.get_default_dtype`) and ``device``
    (default: cpu). The values are built in float64 first, so ``dtype=torch.float64``
    keeps them exactly."""
    dt = torch.get_default_dtype() if dtype is None else dtype
    if not isinstance(dt, torch.dtype) or not dt.is_floating_point:
        raise ValueError(f"dtype: expected a floating torch dtype, got {dtype!r}")
    module.to(dtype=dt, device=device)


def module_dtype(module: nn.Module) -> torch.dtype | None:
    """The dtype of ``module``'s first floating parameter or buffer (None: it has none)."""
    for t in (*module.parameters(), *module.buffers()):
        if t.is_floating_point():
            return t.dtype
    return None


def check_input_dtype(module: nn.Module, name: str, value: Tensor) -> None:
    """``TypeError`` naming ``name`` unless ``value`` is a tensor of ``module``'s dtype
    (torch modules do not promote silently; mixing float32 and float64 would)."""
    if not isinstance(value, Tensor):
        raise TypeError(f"{name}: expected a tensor, got {type(value).__name__}")
    dtype = module_dtype(module)
    if dtype is not None and value.dtype != dtype:
        raise TypeError(f"{name}: dtype {value.dtype} but {type(module).__name__} holds "
                        f"{dtype}; convert the input ({name}.to({dtype})) or the module "
                        f"(module.to({value.dtype}))")


class Identifier(Component):
    """Base of the identifiers. Subclasses set ``n``, ``m``, ``series_parallel``,
    ``weight_names`` (their ``nn.Parameter`` weights) and the buffer ``x_hat0``.

    State ``x_hat`` (n,); ``u`` (B, m) is zero when unwired; a weight input left unwired
    is the module's own parameter, so a trained identifier runs as is.
    """

    weight_names: tuple[str, ...] = ()
    n: int
    m: int
    series_parallel: bool
    x_hat0: Tensor

    # the torch way for an identifier is model(x_hat, u), not a component's generic
    # (t, state, inputs) call: a deliberate narrowing of Component.forward
    def forward(self, x_hat: Tensor, u: Tensor | None = None,  # type: ignore[override]
                x: Tensor | None = None) -> Tensor:
        """``dx_hat/dt`` (B, n) in state units per second at ``x_hat`` (B, n), input ``u``
        (B, m; None: zero) and, series-parallel only, the measured plant state ``x``
        (B, n), with the module's own weights: :meth:`vector_field`, so
        ``model(x_hat, u)`` is the right-hand side a ``torchdiffeq.odeint`` needs (see
        :func:`torchdnn.odefunc`). Inputs must have the module's dtype and device
        (``model.to(...)`` converts the module, as for any ``nn.Module``)."""
        check_input_dtype(self, "x_hat", x_hat)
        if u is None and self.m:
            u = x_hat.new_zeros(*x_hat.shape[:-1], self.m)
        elif u is not None:
            check_input_dtype(self, "u", u)
        return self.vector_field(x_hat, u, x)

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

    def vector_field(self, x_hat: Tensor, u: Tensor | None = None,
                     x: Tensor | None = None) -> Tensor:
        """``dx_hat/dt`` (B, n); every identifier defines it."""
        raise NotImplementedError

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
