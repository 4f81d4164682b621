"""The one abstraction for dynamics: a :class:`Component` of a closed loop.

Plants, identifiers, learning laws, observers, controllers and signal generators are all
components. A component

* owns named, batched **states** (tensors of shape ``(B, *state_shapes[name])``),
* reads named **inputs** (signals of other components, wired by the loop),
* exposes algebraic **outputs** (e.g. a control ``u`` or a measurement ``y``), and
* returns the time **derivatives** of its states.

Every state is also a signal of the loop, so a component that needs another one's state
simply lists it as an input. ``feedthrough`` names the inputs that the *outputs* depend on
(``None``: all of them); a plant whose output is ``y = h(x)`` has ``feedthrough = ()``,
which lets the loop evaluate it before the controller that feeds it.

Inputs arrive as a :class:`Signals` mapping, which also gives delayed values of state
signals, ``inputs.delayed("x", tau)`` = ``x(t - tau)``, for inputs declared in ``delays``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import NamedTuple

import torch
from torch import Tensor, nn

StateDict = dict[str, Tensor]


class ComponentStep(NamedTuple):
    """What calling a component returns: its state ``derivatives`` and its ``outputs``."""

    derivatives: StateDict
    outputs: StateDict


class Signals(dict):
    """Input signals of one component at one time, plus access to their past values.

    Behaves as a ``dict`` from the component's local input names to tensors ``(B, ...)``.
    ``delayed(name, tau)`` returns the value of input ``name`` at ``t - tau`` (linear
    interpolation in the loop's history buffer; the initial history before ``t0``).
    """

    def __init__(self, values: Mapping[str, Tensor], history: Callable | None = None,
                 defaults: frozenset[str] = frozenset()):
        super().__init__(values)
        self._history = history
        self._defaults = defaults

    def is_default(self, name: str) -> bool:
        """Whether input ``name`` is unwired, i.e. holds the component's own
        ``default_input`` (a component may then skip terms it knows to be zero)."""
        return name in self._defaults

    def delayed(self, name: str, tau: float | Tensor) -> Tensor:
        if self._history is None:
            raise RuntimeError(
                f"input {name!r} has no history: declare it in the component's `delays` "
                "and simulate with a fixed-step method (euler or rk4)"
            )
        return self._history(name, tau)


class Component(nn.Module):
    """Base class of every block of a closed loop.

    Subclasses set (as class or instance attributes):

    ``state_shapes``  dict ``name -> per-sample shape`` of the states it owns.
    ``input_names``   local names of the signals it reads.
    ``output_names``  names of the algebraic signals it produces.
    ``feedthrough``   inputs that the outputs depend on (``None``: all inputs).
    ``delays``        ``input name -> tau`` (the delay read through ``inputs.delayed``, s) or
                      ``-> (tau_min, tau_max)`` when several delays of one input are read.
    ``input_shapes``  optional ``input name -> per-sample shape``; the loop refuses, at
                      build time, a wire from a signal of another shape (undeclared: not
                      checked).
    ``output_shapes`` optional ``output name -> per-sample shape`` (lets the loop check
                      wires from outputs; states are always known by ``state_shapes``).

    and implement :meth:`initial_state`, :meth:`derivatives` and (if it has outputs)
    :meth:`outputs`. Time ``t`` is a 0-d tensor. All tensors carry a leading batch
    dimension B.
    """

    # class defaults that subclasses override per class or per instance (not ClassVar:
    # most components set them in __init__ from their sizes)
    state_shapes: dict[str, tuple[int, ...]] = {}
    input_names: tuple[str, ...] = ()
    output_names: tuple[str, ...] = ()
    feedthrough: tuple[str, ...] | None = None
    delays: dict[str, float | tuple[float, float]] = {}
    input_shapes: dict[str, tuple[int, ...]] = {}
    output_shapes: dict[str, tuple[int, ...]] = {}

    def initial_state(self, batch: int, dtype: torch.dtype, device: torch.device) -> StateDict:
        """States at ``t0``, each ``(batch, *state_shapes[name])``."""
        return {
            k: torch.zeros(batch, *s, dtype=dtype, device=device)
            for k, s in self.state_shapes.items()
        }

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        """Algebraic output signals ``name -> (B, ...)``."""
        return {}

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        """Time derivatives of the states, same shapes as ``state``."""
        return {}

    def has_default_input(self, name: str) -> bool:
        """Whether input ``name`` may stay unwired (then :meth:`default_input` feeds it)."""
        return False

    def default_input(self, name: str, batch: int, dtype: torch.dtype,
                      device: torch.device) -> Tensor:
        raise KeyError(name)

    def step_check(self, dt: float, method: str) -> str | None:
        """Why a step ``dt`` (s) of ``method`` is unstable for this component (a message
        naming the limit), or None (default: no check). ``simulate`` asks every
        component before any work and refuses the step on a message."""
        return None

    def forward(self, t: Tensor | float, state: Mapping[str, Tensor] | None = None,
                inputs: Mapping[str, Tensor] | None = None) -> ComponentStep:
        """One evaluation of the component outside a loop, the torch way:
        ``(derivatives, outputs)`` of :meth:`derivatives` and :meth:`outputs` at time
        ``t`` (s), states ``state`` (name -> (B, *state_shapes[name]); None: the
        :meth:`initial_state` of a batch of 1) and ``inputs`` (local input name ->
        (B, ...)); an input left out is the component's :meth:`default_input` where it
        has one. Delayed inputs need a loop (:func:`torchdnn.simulate`)."""
        given = dict(inputs or {})
        ref = next(iter((*given.values(), *(state or {}).values())), None)
        dtype = ref.dtype if ref is not None else torch.get_default_dtype()
        device = ref.device if ref is not None else torch.device("cpu")
        st = dict(state) if state is not None else self.initial_state(1, dtype, device)
        batch = next(iter(st.values())).shape[0] if st else \
            (next(iter(given.values())).shape[0] if given else 1)
        defaults = set()
        for name in self.input_names:
            if name not in given:
                if not self.has_default_input(name):
                    raise ValueError(f"inputs: {type(self).__name__} needs input {name!r} "
                                     f"(inputs are {tuple(self.input_names)})")
                given[name] = self.default_input(name, batch, dtype, device)
                defaults.add(name)
        t_ = torch.as_tensor(t, dtype=dtype, device=device)
        sig = Signals(given, defaults=frozenset(defaults))
        return ComponentStep(self.derivatives(t_, st, sig), self.outputs(t_, st, sig))

    def output_dependencies(self) -> tuple[str, ...]:
        return tuple(self.input_names) if self.feedthrough is None else tuple(self.feedthrough)


def expand_state(value: Tensor | float, batch: int, shape: tuple[int, ...], *, name: str,
                 dtype: torch.dtype, device: torch.device) -> Tensor:
    """Broadcast a per-sample (``shape``) or batched (``(batch, *shape)``) value to a state.

    Raises a ``ValueError`` naming ``name`` when the shape fits neither.
    """
    v = torch.as_tensor(value, dtype=dtype, device=device)
    if v.shape == shape or v.numel() == 1 and len(shape) == 0:
        return v.reshape(shape).expand(batch, *shape).clone()
    if v.shape == (batch, *shape):
        return v.clone()
    raise ValueError(
        f"{name}: expected shape {tuple(shape)} or {(batch, *shape)}, got {tuple(v.shape)}"
    )
