"""How a fixed-step run advances: the explicit Runge–Kutta step and the
:class:`Stepper` that runs it, chosen once per run (:func:`torchdnn.sim.fixed.choose_stepper`).

* :class:`Stepper` itself, eager (``compile=False``): a Python loop over steps; the history reads
  are O(1) index arithmetic.
* :class:`TracedStepper` (``compile="trace"``, the default): one step and the outputs at
  a record time, recorded once per run by :func:`torch.jit.trace`
  (:mod:`torchdnn.sim.tracing`) and replayed by TorchScript's interpreter, so the
  components' Python code runs once per run instead of once per stage.
* :class:`CompiledStepper` (``compile=True``): the chunk of steps between records goes
  to :func:`torch.compile` (minutes for a cold compilation on a small CPU).
* :class:`AutoStepper` (``compile="auto"``): traced, then compiled when the measured
  speed says the rest of the horizon would take longer than a compilation.

A stepper that cannot run the loop falls back to eager stepping with a warning, once
per run, naming the component and the reason. Every stepper takes the grid index of the
chunk's first step (an int); the times come from it by the run's
:class:`~torchdnn.sim.clock.GridClock`, and the traced and compiled graphs take the
time and the grid index (for the history reads) as 0-d tensors.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable

import torch
from torch import Tensor

from torchdnn.sim.clock import GridClock
from torchdnn.sim.integrators import TABLEAUX
from torchdnn.sim.loop import ClosedLoop

#: ``compile="auto"`` compiles when the projected eager time of the rest of the run
#: exceeds this (s): a cold compilation of a loop of the book's size takes 20-130 s on
#: a 2-core machine, a warm one (inductor's on-disk cache) a few seconds.
AUTO_COMPILE_BREAK_EVEN_S = 60.0
#: ``compile="auto"`` measures the eager speed over at least this long (s) first.
AUTO_COMPILE_PROBE_S = 0.5

Read = Callable[[str, "Tensor | float", "int | Tensor", float], Tensor]


def rk_step(loop: ClosedLoop, method: str, clock: GridClock, t: float | Tensor,
            step: int | Tensor | None, x: Tensor, read: Read | None) -> Tensor:
    """One explicit Runge–Kutta step of ``method`` from grid point ``step`` at time ``t``
    (Python numbers, or 0-d tensors in a traced or compiled graph). Stage ``i`` is
    evaluated at ``clock.at(t, c_i)``; its history reads are ``read(signal, tau, step,
    c_i)``. Stage sums use ``torch.add(..., alpha=)``: one operation per term."""
    a, b, c = TABLEAUX[method]
    dt = clock.dt
    times: dict[float, Tensor] = {}  # stages at one time share the time tensor
    ks: list[Tensor] = []
    for i in range(len(b)):
        xi = x
        for j, aij in enumerate(a[i]):
            if aij != 0.0:
                xi = torch.add(xi, ks[j], alpha=dt * aij)
        ti = times.get(c[i])
        if ti is None:
            ti = times[c[i]] = _time_tensor(clock.at(t, c[i]), x)
        hist = None if read is None else \
            (lambda name, tau, _f=c[i]: read(name, tau, step, _f))  # type: ignore[arg-type]  # step: None only without reads
        ks.append(loop.evaluate(ti, xi, hist)[0])  # type: ignore[arg-type]  # dx: need_derivative
    out = x
    for bi, k in zip(b, ks, strict=True):
        out = torch.add(out, k, alpha=dt * bi)
    return out


def grid_outputs(loop: ClosedLoop, t: float | Tensor, step: int | Tensor | None, x: Tensor,
                 read: Read | None) -> dict[str, Tensor]:
    """Every output at grid point ``step``, time ``t`` (a record time)."""
    hist = None if read is None else (lambda name, tau: read(name, tau, step, 0.0))  # type: ignore[arg-type]  # as in rk_step
    return loop.evaluate(_time_tensor(t, x), x, hist, need_derivative=False)[1]


def _time_tensor(t: float | Tensor, like: Tensor) -> Tensor:
    """A graph's time input is already a tensor of the run's dtype and device."""
    if isinstance(t, Tensor):
        return t
    return torch.tensor(t, dtype=like.dtype, device=like.device)


class Stepper:
    """Advances ``(x, history snapshot)`` by ``n`` steps from grid point ``step``:
    :meth:`chunk` returns ``(x_end, xs (n, B, N) or None, outputs at the end)``
    (``xs`` when the run keeps a history). This base class steps eagerly."""

    kind = "eager"

    def __init__(self, loop: ClosedLoop, method: str, clock: GridClock,
                 reader: Callable[..., Read] | None, keep_all: bool):
        self.loop, self.method, self.clock = loop, method, clock
        self.reader, self.keep_all = reader, keep_all

    def chunk(self, step: int, n: int, x: Tensor, hdata: Tensor | None, timings: dict):
        return self.steps(self.clock.step_time(step), step, n, x, hdata)

    def steps(self, t: float | Tensor, step: int | Tensor, n: int, x: Tensor,
              hdata: Tensor | None):
        return run_steps(self.loop, self.method, self.clock, self.reader, self.keep_all,
                         t, step, n, x, hdata)


def run_steps(loop: ClosedLoop, method: str, clock: GridClock, reader, keep_all: bool,
              t: float | Tensor, step: int | Tensor, n: int, x: Tensor,
              hdata: Tensor | None):
    """``n`` eager steps from grid point ``step`` at time ``t`` (numbers, or 0-d tensors
    inside a compiled chunk): ``(x_end, xs or None, outputs at the end)``."""
    read = None if reader is None else reader(hdata)
    xs = []
    for k in range(n):
        x = rk_step(loop, method, clock, clock.at(t, k), step + k, x, read)
        if keep_all:
            xs.append(x)
    outs = grid_outputs(loop, clock.at(t, n), step + n, x, read)
    return x, (torch.stack(xs) if keep_all else None), outs


class TracedStepper(Stepper):
    """Steps by the TorchScript graphs of one step and of the outputs made by
    :func:`torchdnn.sim.tracing.trace_stepper`; outputs that could not be traced
    are evaluated eagerly (``outputs_graph is None``), and so are the few grid steps
    ``eager_steps`` whose history reads fall in the two cells after t0 (where the cubic
    read is linear, :meth:`~torchdnn.sim.history.HistoryBuffer.reader`)."""

    kind = "traced"

    def __init__(self, base: Stepper, step_graph: Callable, outputs_graph: Callable | None,
                 names: list[str], eager_steps: set[int]):
        super().__init__(base.loop, base.method, base.clock, base.reader, base.keep_all)
        self.step_graph, self.outputs_graph, self.names = step_graph, outputs_graph, names
        self.eager_steps = eager_steps  # grid steps whose history reads need the eager read

    @staticmethod
    def args(t: float, step: int, x: Tensor, hdata: Tensor | None) -> tuple[Tensor, ...]:
        """The graphs' inputs: ``(time, x)``, with a history ``(time, x, grid index,
        history)`` (the index only where history reads need it: one tensor less per
        step)."""
        tt = torch.tensor(t, dtype=x.dtype, device=x.device)
        return (tt, x) if hdata is None else (tt, x, torch.tensor(step), hdata)

    def chunk(self, step: int, n: int, x: Tensor, hdata: Tensor | None, timings: dict):
        graph, clock, xs, eager = self.step_graph, self.clock, [], self.eager_steps
        read = None if self.reader is None or not eager else self.reader(hdata)
        for k in range(n):
            t = clock.step_time(step + k)
            if step + k in eager:
                x = rk_step(self.loop, self.method, clock, t, step + k, x, read)
            else:
                x = graph(*self.args(t, step + k, x, hdata))
            if self.keep_all:
                xs.append(x)
        t_end = clock.step_time(step + n, end=True)
        if self.outputs_graph is not None and step + n not in eager:
            outs = dict(zip(self.names, self.outputs_graph(*self.args(t_end, step + n, x, hdata)),
                            strict=True))
        else:
            read = None if self.reader is None else self.reader(hdata)
            outs = grid_outputs(self.loop, t_end, step + n, x, read)
        return x, (torch.stack(xs) if self.keep_all else None), outs


class CompiledStepper(Stepper):
    """Runs chunks of ``size`` steps through :func:`torch.compile` (other lengths, the
    run's last chunk, eagerly). The compiled chunk is cached on the loop for later runs
    of the same settings. On CPU inductor's C++ wrapper calls the kernels
    (``cpp_wrapper``: a chunk of small kernels runs ~1.4x faster than from the Python
    wrapper, for a longer first compilation); if that fails, the Python
    wrapper is tried. If that fails too, ``strict`` (``compile=True``) re-raises, else
    the run steps eagerly with a warning."""

    kind = "compiled"

    def __init__(self, base: Stepper, size: int, x: Tensor, strict: bool):
        super().__init__(base.loop, base.method, base.clock, base.reader, base.keep_all)
        self.size, self.strict = size, strict
        self.key = compiled_key(base, size, x)
        self.cpp = x.device.type == "cpu"
        self.warm = False
        self.fallback: Stepper | None = None

    def _compiled(self):
        cache = self.loop.__dict__.setdefault("_compiled_chunks", {})
        key = (self.key, self.cpp)
        if key not in cache:
            # the run's history reader is an argument: the cached code serves later runs
            loop, method, clock, n, keep_all = (self.loop, self.method, self.clock,
                                                self.size, self.keep_all)

            def chunk(t: Tensor, step: Tensor, x: Tensor, hdata: Tensor | None, reader):
                return run_steps(loop, method, clock, reader, keep_all, t, step, n, x, hdata)

            cache[key] = torch.compile(
                chunk, dynamic=False, options={"cpp_wrapper": True} if self.cpp else None)
        return cache[key]

    def chunk(self, step: int, n: int, x: Tensor, hdata: Tensor | None, timings: dict):
        while self.fallback is None and n == self.size:
            start = time.perf_counter()
            try:
                got = self._compiled()(torch.tensor(self.clock.step_time(step), dtype=x.dtype,
                                                    device=x.device), torch.tensor(step), x, hdata,
                                       self.reader)
            except Exception as exc:  # noqa: BLE001 - retried, re-raised or reported
                timings["compile_s"] += time.perf_counter() - start
                if self.cpp:  # once more, with inductor's Python wrapper
                    self.cpp = False
                    continue
                if self.strict:
                    raise
                warnings.warn(f"simulate(compile='auto'): compilation failed ({exc!r}); "
                              "continuing eagerly", RuntimeWarning, stacklevel=2)
                self.fallback = Stepper(self.loop, self.method, self.clock, self.reader,
                                        self.keep_all)
                break
            if not self.warm:
                timings["compile_s"] += time.perf_counter() - start
                timings["compiled"] = 1.0
                self.warm = True
            return got
        return Stepper.chunk(self, step, n, x, hdata, timings)


def compiled_key(base: Stepper, size: int, x: Tensor) -> tuple:
    """What a compiled chunk is specialised to (``dt`` is a constant of it)."""
    return (base.method, base.clock.dt, size, base.keep_all, x.shape, x.dtype, x.device)


class AutoStepper(Stepper):
    """``compile="auto"``: steps with ``first`` (traced, or eager), measures its speed
    for at least :data:`AUTO_COMPILE_PROBE_S`, and switches to ``compiled`` for the rest
    when the projected time of the rest exceeds :data:`AUTO_COMPILE_BREAK_EVEN_S`."""

    steps: int  # type: ignore[assignment]  # a step count here (Stepper.steps is not called)

    def __init__(self, first: Stepper, compiled: CompiledStepper, n_steps: int):
        super().__init__(first.loop, first.method, first.clock, first.reader, first.keep_all)
        self.current, self.compiled, self.n_steps = first, compiled, n_steps
        self.kind = first.kind
        self.spent, self.steps = 0.0, 0

    def chunk(self, step: int, n: int, x: Tensor, hdata: Tensor | None, timings: dict):
        if self.current is self.compiled:
            return self.compiled.chunk(step, n, x, hdata, timings)
        start = time.perf_counter()
        got = self.current.chunk(step, n, x, hdata, timings)
        self.spent += time.perf_counter() - start
        self.steps += n
        if self.spent >= AUTO_COMPILE_PROBE_S:
            left = (self.n_steps - step - n) * self.spent / self.steps
            if left > AUTO_COMPILE_BREAK_EVEN_S:
                self.current = self.compiled
        return got
