"""Plants: parameterised equations ``x' = f(t, x, u)`` with a measurement ``y = h(x)``."""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import torch
from torch import Tensor

from torchdnn.sim.component import Component, Signals, StateDict
from torchdnn.sim.shapes import static_shape

PLANTS: dict[str, type[Plant]] = {}


def register_plant(name: str) -> Callable[[type[Plant]], type[Plant]]:
    """Class decorator: make a plant discoverable as ``torchdnn.plants.make(name)``."""

    def deco(cls: type[Plant]) -> type[Plant]:
        if name in PLANTS:
            raise ValueError(f"plant {name!r} registered twice")
        PLANTS[name] = cls
        cls.registry_name = name
        return cls

    return deco


def make_plant(name: str, **params) -> Plant:
    """Build a registered plant by name, e.g. ``make_plant("lorenz", r=28.0)``."""
    if name not in PLANTS:
        raise ValueError(f"plant {name!r} is unknown; known plants: {sorted(PLANTS)}")
    return PLANTS[name](**params)


class Plant(Component):
    """A controlled ODE. Subclasses set ``n`` (states), ``m`` (inputs), ``x0_default`` and
    implement :meth:`equations` (and :meth:`measure` if ``y`` is not the full state).

    State ``x`` (B, n); input ``u`` (B, m), zero when unwired; output ``y`` = ``measure(x)``.
    """

    x0: Tensor
    registry_name: ClassVar[str]  # set by register_plant

    n: int = 0
    m: int = 0
    x0_default: tuple[float, ...] = ()
    input_names: tuple[str, ...] = ("u",)
    output_names = ("y",)
    feedthrough = ()

    def __init__(self, x0: Tensor | tuple[float, ...] | None = None):
        super().__init__()
        x0 = self.x0_default if x0 is None else x0
        x0 = torch.as_tensor(x0, dtype=torch.float64)
        if x0.shape[-1:] != (self.n,):
            raise ValueError(f"x0: expected shape ({self.n},) or (B, {self.n}), "
                             f"got {tuple(x0.shape)}")
        self.register_buffer("x0", x0)
        self.state_shapes = {"x": (self.n,)}

    @property
    def input_shapes(self) -> dict[str, tuple[int, ...]]:  # type: ignore[override]  # by m
        """``u`` is (m,) per sample: the loop refuses another wire shape at build time."""
        return {"u": (self.m,)}

    def equations(self, t: Tensor, x: Tensor, u: Tensor) -> Tensor:
        """``x' = f(t, x, u)``: ``x`` (B, n), ``u`` (B, m) -> (B, n)."""
        raise NotImplementedError

    def measure(self, x: Tensor) -> Tensor:
        return x

    def initial_state(self, batch: int, dtype: torch.dtype, device: torch.device) -> StateDict:
        x0 = self.x0.to(dtype=dtype, device=device)
        return {"x": x0.expand(batch, self.n).clone() if x0.dim() == 1 else x0.clone()}

    def has_default_input(self, name: str) -> bool:
        return name == "u"

    def default_input(self, name, batch, dtype, device) -> Tensor:
        return torch.zeros(batch, self.m, dtype=dtype, device=device)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        return {"y": self.measure(state["x"])}

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        u = inputs["u"]
        if static_shape(u)[-1] != self.m:
            raise ValueError(f"{type(self).__name__}: input u has {static_shape(u)[-1]} columns, "
                             f"expected m={self.m}")
        return {"x": self.equations(t, state["x"], u)}

    def f(self, t: float | Tensor, x: Tensor, u: Tensor | None = None) -> Tensor:
        """Convenience: evaluate the vector field on ``x`` (B, n) (or (n,))."""
        single = x.dim() == 1
        x = x.reshape(-1, self.n)
        u = torch.zeros(x.shape[0], self.m, dtype=x.dtype, device=x.device) if u is None \
            else u.reshape(x.shape[0], self.m)
        out = self.equations(torch.as_tensor(t, dtype=x.dtype), x, u)
        return out[0] if single else out

    def extra_repr(self) -> str:
        return f"n={self.n}, m={self.m}"
