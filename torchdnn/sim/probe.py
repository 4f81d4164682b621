"""The shape probe: one eager evaluation at the start of a run, before any stepping or
tracing, that checks every signal against what the components declare.

Checked: every output a component lists in ``output_names`` is returned, with a batch of
1 or B and the per-sample shape of ``output_shapes`` where declared; every wired input
gets the per-sample shape of ``input_shapes`` where declared (from outputs too: the
build-time check of :class:`ClosedLoop` only knows declared shapes); each derivative
has exactly its state's shape ``(B, *state_shape)`` (a ``(B, 3, 2)`` derivative of a
``(2, 3)`` state is refused, not reshaped) and the loop's dtype (an integer, a float32
in a float64 loop or a complex derivative is refused, not cast). A mismatch raises a
``ValueError`` naming the component and the signal. The derivatives are captured from the
probe's own right-hand-side call, so the check costs no extra evaluation and nothing per
step. The loop is then consistent for the whole run: the steppers
(:mod:`torchdnn.sim.steppers`) see the same shapes at every step, so a trace or a
compiled graph specialised to them is valid, and components need no check of their own
inside the step.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from typing import Any

from torch import Tensor

from torchdnn.sim.loop import ClosedLoop


def probe_signals(loop: ClosedLoop, t: Tensor, x: Tensor,
                  history: Callable | None = None) -> dict[str, Tensor]:
    """Evaluate every output and the derivatives at ``(t, x)`` (history reads through
    ``history(signal, tau)``), check their shapes (module docstring) and return the
    outputs (the run's first record)."""
    batch = x.shape[0]
    _, outs = loop.evaluate(t, x, history, need_derivative=False)
    for c, comp in loop.blocks.items():
        missing = [o for o in comp.output_names if f"{c}.{o}" not in outs]
        if missing:
            raise ValueError(f"{c}: outputs() returned no {missing} (declared in "
                             f"output_names {list(comp.output_names)})")
        for o, want in (getattr(comp, "output_shapes", {}) or {}).items():
            _check(f"output '{c}.{o}'", outs.get(f"{c}.{o}"), batch, want)
    for c, comp in loop.blocks.items():
        declared = getattr(comp, "input_shapes", {}) or {}
        for i, src in loop._sources[c].items():
            if i in declared and src is not None:  # a default input is the component's own
                _check(f"input '{c}.{i}' (wired to {src!r})", outs.get(src), batch,
                       declared[i])
    with _captured_derivatives(loop) as got:
        dx, _ = loop.evaluate(t, x, history)
    assert dx is not None  # need_derivative (the default) computes it
    _check_derivatives(loop, got, x)
    if dx.shape != x.shape:
        _locate_bad_derivative(loop, t, x, history)
    return outs


@contextlib.contextmanager
def _captured_derivatives(loop: ClosedLoop):
    """While active, every component's ``derivatives`` return value is kept (by component
    name) in the yielded dict; the components are restored afterwards."""
    got: dict[str, Any] = {}
    patched = []
    for c, comp, _, _ in loop._plan_derivs:
        if "derivatives" in comp.__dict__:  # an instance attribute already: leave it
            continue
        real = comp.derivatives

        def capture(*args, _c=c, _real=real, **kw):
            d = _real(*args, **kw)
            got[_c] = d
            return d

        object.__setattr__(comp, "derivatives", capture)
        patched.append(comp)
    try:
        yield got
    finally:
        for comp in patched:
            comp.__dict__.pop("derivatives", None)


def _check_derivatives(loop: ClosedLoop, got: dict[str, Any], x: Tensor) -> None:
    """Each captured derivative: a tensor of exactly ``(B, *state_shape)`` in ``x``'s
    dtype (no reshape, no cast)."""
    batch = x.shape[0]
    for c, comp, _, names in loop._plan_derivs:
        d = got.get(c)
        if d is None:
            continue
        for k in names:
            v = d.get(k) if isinstance(d, dict) else None
            if not isinstance(v, Tensor):
                continue  # a missing derivative: loop.evaluate's own KeyError
            want = (batch, *comp.state_shapes[k])
            if tuple(v.shape) != want or v.dtype != x.dtype:
                raise ValueError(
                    f"{c}.derivatives()[{k!r}]: expected shape {want} and dtype "
                    f"{str(x.dtype).removeprefix('torch.')} like the state '{c}.{k}', got "
                    f"shape {tuple(v.shape)} and dtype {str(v.dtype).removeprefix('torch.')}"
                    " (no reshape or cast is made)")


def _check(what: str, value: Tensor | None, batch: int, want) -> None:
    """``value`` (1 or B, *want) or nothing to check (a state: checked at build time)."""
    if value is None or not isinstance(value, Tensor):
        return
    want = tuple(want)
    if value.dim() == 0 or value.shape[0] not in (1, batch) or tuple(value.shape[1:]) != want:
        raise ValueError(f"{what}: expected shape (B, {', '.join(map(str, want))}) with "
                         f"B = {batch} (or 1), got {tuple(value.shape)}".replace("(B, )",
                                                                                 "(B,)"))


def _locate_bad_derivative(loop: ClosedLoop, t: Tensor, x: Tensor, history) -> None:
    """Find the component whose derivative has the wrong size and say so."""
    batch = x.shape[0]
    states = loop.unpack(x)
    _, outs = loop.evaluate(t, x, history, need_derivative=False)
    values = {**outs, **{f"{c}.{k}": v for c, s in states.items() for k, v in s.items()}}
    defaults = loop._default_inputs(batch, x) if loop._has_defaults else None
    for c, comp, srcs, names in loop._plan_derivs:
        d = comp.derivatives(t, states[c], loop._signals(c, srcs, values, defaults, history))
        for k in names:
            shape = comp.state_shapes[k]
            if d[k].numel() != batch * math.prod(shape):
                raise ValueError(f"{c}.derivatives()[{k!r}]: expected shape "
                                 f"{(batch, *shape)} like the state '{c}.{k}', got "
                                 f"{tuple(d[k].shape)}")
    raise ValueError(f"derivatives: expected (B, N) = {tuple(x.shape)}, got another size")


__all__ = ["probe_signals"]
