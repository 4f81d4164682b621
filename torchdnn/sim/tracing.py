"""The traced step: one Runge–Kutta step and the outputs at a record time, recorded by
:func:`torch.jit.trace` into TorchScript graphs for one run (a few ms to record, no code
generation) and checked against the eager step.

A graph that would not reproduce the loop is refused, and the run steps eagerly with a
:class:`TraceFallbackWarning` (once per run) naming the component and the reason:

* any :class:`torch.jit.TracerWarning` (a component turning a tensor into a Python
  number or branch, which a trace would freeze), raised as an error while tracing so
  that the component's frame can be named;
* any exception while tracing;
* any difference from the eager step (beyond 1e-12 relative in float64, 1000 eps in
  lower precisions).

Deprecation: torch 2.13 deprecates TorchScript, and :func:`torch.jit.trace` (and the
``torch.jit.script`` it calls internally for forward-mode AD) emits a
``DeprecationWarning`` on every call. Tracing is used here on purpose, as the fastest
per-step path available without a compilation; the warning is ignored around the trace
call only, so that a user's ``-W error::DeprecationWarning`` does not turn the trace into
an exception and silently change the stepping. When TorchScript goes, the trace fails
and the run steps eagerly with the warning above; ``compile=True`` then carries on
(``tests/sim/test_capture.py`` checks that every experiment's loop captures with
``torch.compile(fullgraph=True)``).

Side effects: the loop's parameters enter the trace as constants, which must not
require grad, so ``requires_grad`` is switched off for the trace and every parameter's
flag restored afterwards, whatever happened; the history buffer is only read.
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Callable
from types import TracebackType

import torch
from torch import Tensor

from torchdnn.sim.loop import ClosedLoop
from torchdnn.sim.steppers import Stepper, TracedStepper, grid_outputs, rk_step
from torchdnn.sim.zero_tangents import materialise_zero_tangents

#: The messages of the deprecation warnings that TorchScript emits in torch >= 2.13.
#: torch 2.13's notice on every ``torch.jit.trace`` (module docstring), ignored around the
#: library's own trace calls (here and in the training forward) and nowhere else
TRACE_DEPRECATION = r"`torch\.jit\.\w+` is deprecated"


#: TorchScript's optimised executor merges a trace's tensor constants that agree to about
#: float32 precision, not float64 (``0.3`` and ``0.3 (1 + 1e-9)`` become one constant,
#: so ``x a + x b`` runs as ``2 x a``; measured in torch 2.13: merged up to ~1e-8
#: relative, kept apart from 1e-7). A graph with two such constants closer than
#: :data:`MERGE_RTOL` replays unoptimised (exact, without common-subexpression
#: elimination); closer than :data:`ROUNDOFF_RTOL` they are one value rounded two ways
#: (e.g. ``m a1 a2`` and ``m a2^2`` for equal lengths), and merging them is round-off
MERGE_RTOL = 1e-6
ROUNDOFF_RTOL = 1e-14


class TraceFallbackWarning(RuntimeWarning):
    """The traced step could not reproduce the loop: the run steps eagerly."""


class _Refused(Exception):
    """A trace that would not reproduce the loop, with the reason."""


def trace_stepper(eager: Stepper, hdata: Tensor | None, x: Tensor, timings: dict) -> Stepper:
    """A :class:`TracedStepper` for ``eager``'s loop, or ``eager`` itself after a
    :class:`TraceFallbackWarning` when the step cannot be traced. Sets ``timings``
    ``traced``, ``traced_outputs`` and ``trace_s``."""
    start = time.perf_counter()
    try:
        traced = _trace_stepper(eager, hdata, x)
    except _Refused as why:
        warnings.warn(f"simulate: the step is not traced ({why}); stepping eagerly",
                      TraceFallbackWarning, stacklevel=6)
        traced = None
    timings["trace_s"] = time.perf_counter() - start
    timings["traced"] = float(traced is not None)
    if traced is None:
        return eager
    timings["traced_outputs"] = float(traced.outputs_graph is not None)
    return traced


def _trace_stepper(eager: Stepper, hdata: Tensor | None, x: Tensor) -> TracedStepper:
    loop, method, clock, reader = eager.loop, eager.method, eager.clock, eager.reader
    t0 = clock.step_time(0)
    args = TracedStepper.args(t0, 0, x, hdata)
    eager_read = None if reader is None else reader(hdata)

    near_t0: set[int] = set()  # grid steps the graph leaves to eager stepping

    def step(t: Tensor, x: Tensor, *h: Tensor) -> Tensor:  # h: (grid index, history)
        return rk_step(loop, method, clock, t, h[0] if h else None, x,
                       reader(h[1], near_t0) if h else None)  # type: ignore[misc]  # h: a reader

    step_graph = _trace(loop, step, args,
                        lambda: rk_step(loop, method, clock, t0, 0, x, eager_read), "step")
    names: list[str] = []

    def outputs(t: Tensor, x: Tensor, *h: Tensor) -> tuple[Tensor, ...]:
        outs = grid_outputs(loop, t, h[0] if h else None, x,
                            reader(h[1], near_t0) if h else None)  # type: ignore[misc]  # h: a reader
        names[:] = list(outs)
        return tuple(outs.values())

    outputs_graph = None
    if loop.order:
        try:
            outputs_graph = _trace(loop, outputs, args, lambda: tuple(
                grid_outputs(loop, t0, 0, x, eager_read).values()), "outputs")
        except _Refused as why:  # a diagnostic output, say: evaluated eagerly at records
            warnings.warn(f"simulate: the outputs are not traced ({why}); they are "
                          "evaluated eagerly at the record times", TraceFallbackWarning,
                          stacklevel=7)
    return TracedStepper(eager, step_graph, outputs_graph, names, near_t0)


def _trace(loop: ClosedLoop, fn: Callable, args: tuple, eager: Callable[[], Tensor | tuple],
           what: str):
    """``fn`` recorded by :func:`torch.jit.trace` on ``args``, or :class:`_Refused`."""
    flags = [(p, p.requires_grad) for p in loop.parameters()]
    try:
        for p, _ in flags:
            p.requires_grad_(False)
        with warnings.catch_warnings():
            # deliberate use of a deprecated API (module docstring): this warning only
            warnings.filterwarnings("ignore", TRACE_DEPRECATION, DeprecationWarning)
            warnings.simplefilter("error", torch.jit.TracerWarning)
            graph = torch.jit.trace(fn, args, check_trace=False)
            materialise_zero_tangents(graph.graph)
            if mergeable_constants(graph.graph):
                graph = Unoptimised(graph)
            got, want = graph(*args), eager()
    except Exception as exc:  # noqa: BLE001 - any failure means: run eagerly
        raise _Refused(_reason(loop, exc)) from None
    finally:
        for p, flag in flags:
            p.requires_grad_(flag)
    got, want = ((got,), (want,)) if isinstance(want, Tensor) else (got, want)
    for g, w in zip(got, want, strict=True):
        if not _same(g, w):
            raise _Refused(f"the traced {what} does not reproduce the eager {what}"
                           f"{_where(loop, g, w) if what == 'step' else ''}")
    return graph


def mergeable_constants(graph: torch.Graph) -> list[tuple[float, float]]:
    """Pairs of the graph's scalar tensor constants that differ by more than round-off
    (:data:`ROUNDOFF_RTOL`) but less than :data:`MERGE_RTOL`, relative: the optimised
    executor would merge them."""
    values = sorted({float(n.t("value")) for n in graph.nodes()
                     if n.kind() == "prim::Constant" and n.hasAttribute("value")
                     and n.kindOf("value") == "t" and n.t("value").dim() == 0
                     and n.t("value").is_floating_point()})
    return [(a, b) for a, b in zip(values, values[1:], strict=False)
            if ROUNDOFF_RTOL * max(abs(a), abs(b)) < b - a < MERGE_RTOL * max(abs(a), abs(b))]


class Unoptimised:
    """A traced graph replayed by TorchScript's unoptimised executor: the exact
    operations of the trace, with no optimisation pass before the first call (the
    simulator's step where constants would merge, :data:`MERGE_RTOL`; the training
    forward, :class:`~torchdnn.training.module.TracedWindows`)."""

    def __init__(self, module: torch.jit.ScriptModule):
        self.module, self.graph = module, module.graph

    def __call__(self, *args: Tensor):
        with torch.jit.optimized_execution(False):
            return self.module(*args)


def _same(g: Tensor, w: Tensor) -> bool:
    if not w.is_floating_point():
        return g.shape == w.shape and torch.equal(g, w)
    tol = max(1e-12, 1e3 * torch.finfo(w.dtype).eps)
    return g.shape == w.shape and torch.allclose(
        g, w, rtol=tol, atol=tol * float(w.abs().nan_to_num().max() + 1), equal_nan=True)


def _where(loop: ClosedLoop, g: Tensor, w: Tensor) -> str:
    """`` at 'comp.state'``: the state of the largest difference of the step."""
    if g.shape != w.shape or g.dim() != 2 or g.numel() == 0:
        return ""
    col = int((g - w).abs().nan_to_num(float("inf")).amax(0).argmax())
    comp, var, _ = loop.locate(col)
    return f" at '{comp}.{var}'"


def _reason(loop: ClosedLoop, exc: BaseException) -> str:
    """What went wrong, where: the innermost component of ``loop`` on the traceback,
    and the innermost line outside torch."""
    names = {id(m): n for n, m in loop.blocks.items()}
    comp, where = None, ""
    tb: TracebackType | None = exc.__traceback__
    while tb is not None:
        code = tb.tb_frame.f_code
        comp = names.get(id(tb.tb_frame.f_locals.get("self")), comp)
        if f"{os.sep}torch{os.sep}" not in code.co_filename:
            where = f" ({code.co_filename}:{tb.tb_lineno})"
        tb = tb.tb_next
    cause = exc.__cause__ or exc.__context__
    if isinstance(cause, torch.jit.TracerWarning):  # raised from a C++ conversion
        exc = cause
    text = str(exc).splitlines()[0] if str(exc) else ""
    if isinstance(exc, torch.jit.TracerWarning):
        text = text.split(". ")[0]  # the first sentence
    named = f"component {comp!r}" if comp is not None else "the loop"
    return f"{named}{where}: {type(exc).__name__}: {text}"


__all__ = ["TraceFallbackWarning", "trace_stepper"]
