"""A closed loop: components composed by explicit signal wiring.

>>> loop = ClosedLoop(
...     {"plant": Lorenz(), "dnn": dnn, "law": law},
...     wiring={"dnn.W1": "law.W1", "law.x_hat": "dnn.x_hat", "law.x": "plant.x"},
... )

Every state of every component is a signal ``"component.state"``, every output a signal
``"component.output"``. ``wiring`` maps each input ``"component.input"`` to the signal
that feeds it. An unwired input falls back to the component's ``default_input`` (plants:
``u = 0``), else the loop refuses to build and lists what is available.

All states are packed into one flat tensor ``x`` of shape ``(B, N)`` (so integrators do
one tensor operation per stage, whatever the number of components); ``unpack`` gives
per-component views. Outputs are evaluated in a topological order of their
feedthrough dependencies, once per right-hand-side call; an algebraic loop is reported.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from torchdnn.sim.component import Component, Signals, StateDict, expand_state
from torchdnn.sim.shapes import static_shape


@dataclass(frozen=True)
class StateSlot:
    """Where one state lives in the flat loop state ``x[:, start:stop]``."""

    component: str
    name: str
    shape: tuple[int, ...]
    start: int
    stop: int

    @property
    def signal(self) -> str:
        return f"{self.component}.{self.name}"


def delay_range(name: str, spec) -> tuple[float, float]:
    """``delays`` entries: ``tau`` (the one delay read) or ``(tau_min, tau_max)``."""
    lo, hi = (spec, spec) if isinstance(spec, (int, float)) else spec
    lo, hi = float(lo), float(hi)
    if not (math.isfinite(hi) and 0 < lo <= hi):
        raise ValueError(f"{name} = {spec}: expected delays 0 < tau_min <= tau_max (s)")
    return lo, hi


class ClosedLoop(nn.Module):
    """Composition of named :class:`Component` s with explicit signal wiring."""

    # an nn.ModuleDict at run time, typed as the mapping of Components it holds
    blocks: Mapping[str, Component]

    def __init__(self, components: Mapping[str, Component],
                 wiring: Mapping[str, str] | None = None):
        super().__init__()
        if not components:
            raise ValueError("components: expected at least one component")
        for name, comp in components.items():
            if not isinstance(comp, Component):
                raise TypeError(f"components[{name!r}]: expected a Component, got {type(comp)}")
            if "." in name:
                raise ValueError(f"components: name {name!r} must not contain '.'")
        self.blocks = nn.ModuleDict(dict(components))  # type: ignore[assignment]  # see blocks
        self.wiring = dict(wiring or {})
        self.slots = self._layout()
        self.state_dim = self.slots[-1].stop if self.slots else 0
        self._state_signals = {s.signal: s for s in self.slots}
        self._output_signals = {
            f"{c}.{o}": c for c, comp in self.blocks.items() for o in comp.output_names
        }
        self._sources = self._resolve_wiring()
        self.order = self._output_order()
        consumed = {self._output_signals[src] for srcs in self._sources.values()
                    for src in srcs.values() if src in self._output_signals}
        self._rhs_order = [c for c in self.order if c in consumed]
        self.history_slots, self.max_delay, self.min_delay = self._history_needs()
        self._check_shapes()
        self._has_defaults = any(src is None for srcs in self._sources.values()
                                 for src in srcs.values())
        self._build_plan()

    # ------------------------------------------------------------------ building
    def _layout(self) -> list[StateSlot]:
        slots, start = [], 0
        for c, comp in self.blocks.items():
            for k, shape in comp.state_shapes.items():
                size = math.prod(shape)
                slots.append(StateSlot(c, k, tuple(shape), start, start + size))
                start += size
        return slots

    def signal_names(self) -> list[str]:
        return [*self._state_signals, *self._output_signals]

    def _resolve_wiring(self) -> dict[str, dict[str, str | None]]:
        known = set(self.signal_names())
        for dst in self.wiring:
            c, _, i = dst.partition(".")
            if c not in self.blocks or i not in self.blocks[c].input_names:
                valid = [f"{n}.{i}" for n, b in self.blocks.items() for i in b.input_names]
                raise ValueError(f"wiring: {dst!r} is not an input; inputs are {valid}")
        sources: dict[str, dict[str, str | None]] = {}
        for c, comp in self.blocks.items():
            sources[c] = {}
            for i in comp.input_names:
                src = self.wiring.get(f"{c}.{i}")
                if src is None:
                    if not comp.has_default_input(i):
                        raise ValueError(
                            f"wiring: input '{c}.{i}' is not wired; available signals: "
                            f"{sorted(known)}"
                        )
                elif src not in known:
                    raise ValueError(
                        f"wiring['{c}.{i}'] = {src!r} is not a signal; available: {sorted(known)}"
                    )
                sources[c][i] = src
        return sources

    def _output_order(self) -> list[str]:
        """Topological order of components for output evaluation (Kahn's algorithm)."""
        deps: dict[str, set[str]] = {}
        for c, comp in self.blocks.items():
            deps[c] = set()
            for i in comp.output_dependencies():
                src = self._sources[c].get(i)
                if src in self._output_signals:
                    deps[c].add(self._output_signals[src])
        order: list[str] = []
        ready = [c for c in self.blocks if not deps[c]]
        while ready:
            c = ready.pop(0)
            order.append(c)
            for d in self.blocks:
                if c in deps[d]:
                    deps[d].discard(c)
                    if not deps[d] and d not in order and d not in ready:
                        ready.append(d)
        if len(order) != len(self.blocks):
            cycle = sorted(set(self.blocks) - set(order))
            raise ValueError(
                f"wiring: algebraic loop between the outputs of {cycle}; break it with a "
                "state (e.g. a filter) or remove the input from `feedthrough`"
            )
        return order

    def _history_needs(self) -> tuple[list[StateSlot], float, float]:
        need: dict[str, float] = {}
        smallest = math.inf
        for c, comp in self.blocks.items():
            for i, spec in comp.delays.items():
                if i not in comp.input_names:
                    raise ValueError(f"{c}.delays: {i!r} is not an input of {c}")
                src = self._sources[c].get(i)
                if src not in self._state_signals:
                    raise ValueError(
                        f"{c}.delays[{i!r}]: delayed inputs must be wired to a state signal, "
                        f"got {src!r}"
                    )
                lo, hi = delay_range(f"{c}.delays[{i!r}]", spec)
                need[src] = max(need.get(src, 0.0), hi)
                smallest = min(smallest, lo)
        slots = [self._state_signals[s] for s in need]
        return slots, max(need.values(), default=0.0), smallest

    def signal_shape(self, signal: str) -> tuple[int, ...] | None:
        """Per-sample shape of a signal: a state's ``state_shapes`` entry, an output's
        ``output_shapes`` entry where the component declares it, else ``None`` (unknown)."""
        if signal in self._state_signals:
            return self._state_signals[signal].shape
        c, _, o = signal.partition(".")
        shape = getattr(self.blocks[c], "output_shapes", {}).get(o) if c in self.blocks else None
        return None if shape is None else tuple(shape)

    def _check_shapes(self) -> None:
        """Refuse a wire whose source shape differs from the input shape the component
        declares in ``input_shapes`` (undeclared or unknown shapes are not checked)."""
        for c, comp in self.blocks.items():
            declared = getattr(comp, "input_shapes", {}) or {}
            for i, src in self._sources[c].items():
                want = declared.get(i)
                if src is None or want is None:
                    continue
                have = self.signal_shape(src)
                if have is not None and tuple(have) != tuple(want):
                    raise ValueError(
                        f"wiring['{c}.{i}'] = {src!r}: {src!r} has per-sample shape "
                        f"{tuple(have)} but input '{c}.{i}' expects {tuple(want)}")

    # ------------------------------------------------------------------ state
    def initial_state(self, batch: int = 1, *, dtype: torch.dtype = torch.float64,
                      device: torch.device | str = "cpu",
                      overrides: Mapping[str, Tensor | float] | None = None) -> Tensor:
        """Flat initial state ``(batch, N)``; ``overrides`` maps ``"comp.state"`` to values
        of the per-sample shape or ``(batch, *shape)``."""
        device = torch.device(device)
        overrides = dict(overrides or {})
        unknown = set(overrides) - set(self._state_signals)
        if unknown:
            raise ValueError(f"overrides: {sorted(unknown)} are not states; "
                             f"states are {list(self._state_signals)}")
        parts = []
        for c, comp in self.blocks.items():
            init = comp.initial_state(batch, dtype, device)
            for k, shape in comp.state_shapes.items():
                name = f"{c}.{k}"
                value = overrides.get(name, init[k])
                value = expand_state(value, batch, shape, name=name, dtype=dtype, device=device)
                parts.append(value.reshape(batch, -1))
        if not parts:
            return torch.zeros(batch, 0, dtype=dtype, device=device)
        return torch.cat(parts, dim=-1)

    def unpack(self, x: Tensor) -> dict[str, StateDict]:
        """Per-component views of the flat state ``(..., N)``."""
        lead = x.shape[:-1]
        out: dict[str, StateDict] = {c: {} for c in self.blocks}
        for s in self.slots:
            out[s.component][s.name] = x[..., s.start:s.stop].reshape(*lead, *s.shape)
        return out

    # ------------------------------------------------------------------ evaluation
    def _build_plan(self) -> None:
        """The wiring plan, built once: per component the (local input, source) pairs of
        its output and derivative evaluations, and the default inputs it needs. Evaluation
        then walks these lists instead of resolving names on every call."""
        self._slot_views = [(s.component, s.name, s.signal,
                             s.shape if len(s.shape) != 1 else None) for s in self.slots]
        self._slot_sizes = [s.stop - s.start for s in self.slots]

        def pairs(c: str, names) -> tuple[tuple[str, str | None], ...]:
            return tuple((i, self._sources[c][i]) for i in names)

        self._plan_outputs = {
            c: (self.blocks[c], pairs(c, self.blocks[c].output_dependencies()))
            for c in self.order}
        self._plan_derivs = [
            (c, comp, pairs(c, comp.input_names), tuple(comp.state_shapes))
            for c, comp in self.blocks.items() if comp.state_shapes]
        self._delay_ranges = {
            c: {i: delay_range(f"{c}.delays[{i!r}]", spec) for i, spec in comp.delays.items()}
            for c, comp in self.blocks.items() if comp.delays}
        self._defaults_cache: dict[tuple, dict[tuple[str, str], Tensor]] = {}
        self._unwired = {c: frozenset(i for i, src in srcs.items() if src is None)
                         for c, srcs in self._sources.items()}

    def _default_inputs(self, batch: int, x: Tensor) -> dict[tuple[str, str], Tensor]:
        """Default (unwired) inputs, made once per batch/dtype/device and reused."""
        key = (batch, x.dtype, x.device)
        got = self._defaults_cache.get(key)
        if got is None:
            with torch.inference_mode(False):  # ordinary tensors: autograd may reuse them
                got = {(c, i): self.blocks[c].default_input(i, batch, x.dtype, x.device)
                       for c, srcs in self._sources.items() for i, src in srcs.items()
                       if src is None}
            self._defaults_cache[key] = got
        return got

    def evaluate(self, t: Tensor, x: Tensor, history: Callable | None = None,
                 *, need_derivative: bool = True) -> tuple[Tensor | None, StateDict]:
        """One right-hand-side call: ``(dx (B, N), outputs {"comp.out": tensor})``.

        With ``need_derivative`` (integrator stages) only the outputs that feed some
        input are evaluated; without it (recording) all outputs and no derivatives.
        ``history(signal, tau)`` gives delayed state signals (see :class:`Signals`)."""
        batch = x.shape[0]
        values: dict[str, Tensor] = {}
        states: dict[str, StateDict] = {c: {} for c in self.blocks}
        if self._slot_views:
            parts = x.split_with_sizes(self._slot_sizes, 1) if len(self._slot_views) > 1 else (x,)
            for (c, name, signal, shape), v in zip(self._slot_views, parts, strict=True):
                if shape is not None:
                    v = v.reshape(batch, *shape)
                states[c][name] = v
                values[signal] = v
        defaults = self._default_inputs(static_shape(x)[0], x) if self._has_defaults else None
        outputs: StateDict = {}
        plan = self._plan_outputs
        for c in (self._rhs_order if need_derivative else self.order):
            comp, srcs = plan[c]
            sig = self._signals(c, srcs, values, defaults, history)
            for k, v in comp.outputs(t, states[c], sig).items():
                name = f"{c}.{k}"
                values[name] = v
                outputs[name] = v
        if not need_derivative:
            return None, outputs
        derivs = []
        for c, comp, srcs, names in self._plan_derivs:
            d = comp.derivatives(t, states[c], self._signals(c, srcs, values, defaults, history))
            for k in names:
                if k not in d:
                    raise KeyError(f"{c}.derivatives() returned no derivative for state {k!r}")
                v = d[k]
                derivs.append(v if v.dim() == 2 else v.reshape(batch, -1))
        dx = torch.cat(derivs, dim=-1) if derivs else torch.zeros_like(x)
        return dx, outputs

    def _signals(self, c: str, srcs, values: Mapping[str, Tensor], defaults,
                 history: Callable | None) -> Signals:
        got = {i: (defaults[(c, i)] if src is None else values[src]) for i, src in srcs}
        unwired = self._unwired[c]
        ranges = self._delay_ranges.get(c)
        if history is None or ranges is None:
            return Signals(got, defaults=unwired)
        sources = self._sources[c]

        def hist(name: str, tau):
            span = ranges.get(name)
            if span is None:
                raise ValueError(f"{c}: input {name!r} is not declared in `delays`")
            if isinstance(tau, (int, float)) and not span[0] - 1e-12 <= tau <= span[1] + 1e-12:
                raise ValueError(
                    f"{c}: read {name!r} at delay {tau} s outside the declared "
                    f"range [{span[0]}, {span[1]}] s of `delays`; declare (tau_min, tau_max)")
            return history(sources[name], tau)

        return Signals(got, hist, unwired)

    def rhs(self, t: Tensor, x: Tensor) -> Tensor:
        """``dx/dt`` of the flat state, for integrators (``torchdiffeq.odeint(loop.rhs, ...)``)."""
        dx, _ = self.evaluate(t, x)
        assert dx is not None  # need_derivative (the default) computes it
        return dx

    def forward(self, t: Tensor, x: Tensor) -> Tensor:
        return self.rhs(t, x)

    def locate(self, column: int) -> tuple[str, str, tuple[int, ...]]:
        """Which ``(component, state, index)`` column ``column`` of the flat state is."""
        for s in self.slots:
            if s.start <= column < s.stop:
                idx = tuple(int(i) for i in torch.unravel_index(
                    torch.tensor(column - s.start), s.shape)) if s.shape else ()
                return s.component, s.name, idx
        raise IndexError(column)
