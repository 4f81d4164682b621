"""Batched simulation of a :class:`~torchdnn.sim.loop.ClosedLoop`.

Fixed-step explicit Runge–Kutta (``euler``, ``heun``, ``rk4``) advances in *chunks* of
``record_every`` steps (fewer when a delay is shorter). How a step runs (``compile``):

* ``"trace"`` (default): one step, as a pure function of ``(t, x, history, grid index)``,
  and the outputs at a record time are recorded once per run by
  :func:`torch.jit.trace` and replayed by TorchScript's interpreter, so the components'
  Python code runs once per run instead of once per stage (a few ms to record, no code
  generation). A loop that a trace would not reproduce (a component turning a tensor
  into a Python number or branch: any ``TracerWarning``), or whose traced step differs
  from the eager step, steps eagerly; the reason is logged on the ``torchdnn.sim``
  logger.
* ``False``: eager, a Python loop over steps with float times, so delayed reads are O(1)
  index arithmetic in the history buffer.
* ``True``: the tensor-time chunk goes to :func:`torch.compile` (the Python work runs
  once, at compile time; a cold compilation takes minutes on a small CPU).
* ``"auto"``: traced, then compiled when the measured speed says the rest of the horizon
  would take longer than a compilation.

Any other ``method`` (``"dopri5"``, ``"bosh3"``, ...) is one :mod:`torchdiffeq` solve over
the whole record grid: the solver is advanced from record time to record time (its step
size carries over), so it costs the same right-hand-side calls as one
``torchdiffeq.odeint`` call on that grid.

``method="bdf"``, ``"radau"`` or ``"lsoda"`` is scipy's stiff solver stepped by
:mod:`torchdnn.sim.stiff`, with the Jacobian of the batched right-hand side from torch.

The drivers share one :class:`_Run`: recording, the progress bar (steps for the fixed
step methods, simulated time for the others, :mod:`torchdnn.sim.progress`), Ctrl-C (the
partial trajectory comes back with ``status="interrupted"``) and divergence reports.
"""

from __future__ import annotations

import logging
import math
import numbers
import sys
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import torch
from torch import Tensor

from torchdnn.sim import guards  # guards26
from torchdnn.sim.history import GridTime, HistoryBuffer, InitialHistory
from torchdnn.sim.loop import ClosedLoop
from torchdnn.sim.progress import SimTimeProgress
from torchdnn.sim.stiff import STIFF_METHODS, simulate_stiff
from torchdnn.sim.zero_tangents import materialise_zero_tangents

_log = logging.getLogger("torchdnn.sim")

#: Butcher tableaux (a, b, c) of the fixed-step methods.
TABLEAUX: dict[str, tuple[list[list[float]], list[float], list[float]]] = {
    "euler": ([[]], [1.0], [0.0]),
    "heun": ([[], [1.0]], [0.5, 0.5], [0.0, 1.0]),
    "rk4": ([[], [0.5], [0.0, 0.5], [0.0, 0.0, 1.0]], [1 / 6, 1 / 3, 1 / 3, 1 / 6],
            [0.0, 0.5, 0.5, 1.0]),
}

#: ``compile="auto"`` compiles when the projected eager time of the rest of the run
#: exceeds this (s): a cold compilation of a loop of the book's size takes 20-130 s on
#: a 2-core machine, a warm one (inductor's on-disk cache) a few seconds.
AUTO_COMPILE_BREAK_EVEN_S = 60.0
#: ``compile="auto"`` measures the eager speed over at least this long (s) first.
AUTO_COMPILE_PROBE_S = 0.5


class SimulationDiverged(RuntimeError):
    """The state became non-finite or exceeded ``max_abs``.

    ``time``, ``component``, ``variable``, ``index`` and ``sample`` locate the first bad
    value; ``trajectory`` holds everything recorded up to the last good record.
    """

    def __init__(self, message: str, *, time: float, component: str, variable: str,
                 index: tuple[int, ...], sample: int, value: float, trajectory: Trajectory):
        super().__init__(message)
        self.time, self.component, self.variable = time, component, variable
        self.index, self.sample, self.value = index, sample, value
        self.trajectory = trajectory


@dataclass
class Trajectory:
    """Recorded signals of a run.

    ``t``: ``(T,)``; ``signals[name]``: ``(T, B, *shape)`` for every state and output
    signal ``"component.name"``; ``final``: flat loop state ``(B, N)`` at the last step
    reached; ``status``: ``"ok"``, ``"diverged"`` or ``"interrupted"``. With
    ``on_divergence="freeze"``, ``diverged_at`` (B,) holds each sample's divergence time
    (NaN for samples that did not diverge) and their signals are NaN from then on.
    ``timings``: ``compile_s`` (time spent compiling, s), ``run_s`` (the rest of the
    integration, s), ``compiled`` (1.0 when compiled chunks ran, else 0.0), ``traced``
    and ``trace_s`` (fixed-step runs that tried a trace: 1.0 when the traced step ran, and
    the time spent recording it, s) and, for the adaptive methods, ``rhs_calls``.
    """

    t: Tensor
    signals: dict[str, Tensor]
    final: Tensor
    loop: ClosedLoop
    status: str = "ok"
    message: str = ""
    timings: dict[str, float] = field(default_factory=dict)
    diverged_at: Tensor | None = None

    def __getitem__(self, name: str) -> Tensor:
        try:
            return self.signals[name]
        except KeyError:
            raise KeyError(f"no signal {name!r}; recorded: {sorted(self.signals)}") from None

    def final_state(self) -> dict[str, dict[str, Tensor]]:
        """States at the end of the run, per component (e.g. learned weights)."""
        return self.loop.unpack(self.final)


# ---------------------------------------------------------------------- stepping
def _rk_step(loop: ClosedLoop, tableau, dt: float, t: float | Tensor, x: Tensor,
             read, step: Tensor | None = None) -> Tensor:
    """One explicit Runge–Kutta step. ``t`` is a Python float (eager: the history reads
    are index arithmetic) or a 0-d tensor (compiled chunks); a traced step also gets its
    grid index ``step`` (0-d integer tensor), so that its history reads are
    :class:`GridTime` reads. Stage sums use ``torch.add(..., alpha=)``: one operation
    per term."""
    a, b, c = tableau
    eager = not isinstance(t, Tensor)
    times: dict[float, Tensor] = {}
    ks: list[Tensor] = []
    for i in range(len(b)):
        xi = x
        for j, aij in enumerate(a[i]):
            if aij != 0.0:
                xi = torch.add(xi, ks[j], alpha=dt * aij)
        ti = t + c[i] * dt
        if eager:  # components get 0-d tensor times; stages at one time share it
            tt = times.get(c[i])
            if tt is None:
                tt = times[c[i]] = torch.tensor(ti, dtype=x.dtype, device=x.device)
        else:
            tt = ti
        when = ti if step is None else GridTime(step, c[i], ti)
        hist = None if read is None else (lambda name, tau, _t=when: read(name, tau, _t))
        ks.append(loop.evaluate(tt, xi, hist)[0])
    out = x
    for bi, k in zip(b, ks, strict=True):
        out = torch.add(out, k, alpha=dt * bi)
    return out


def _time_tensor(t: float | Tensor, x: Tensor) -> Tensor:
    return t if isinstance(t, Tensor) else torch.tensor(t, dtype=x.dtype, device=x.device)


def _make_chunk(loop: ClosedLoop, method: str, dt: float, steps: int, with_history: bool,
                keep_all: bool, traced: _TracedStep | None = None, t_grid0: float = 0.0):
    """``chunk(t0, x, hdata, reader_factory) -> (x_end, xs (steps, B, N) | None, outputs)``
    advancing ``steps`` steps from ``t0`` (float: eager; 0-d tensor: compiled). With
    ``traced`` (see :func:`_trace_step`) the steps, and the outputs at the chunk's end
    where they could be traced, run through TorchScript graphs."""
    tableau = TABLEAUX[method]

    def chunk(t0, x: Tensor, hdata: Tensor | None, reader_factory):
        read = reader_factory(hdata) if with_history else None
        first = round((t0 - t_grid0) / dt) if traced is not None else 0  # t0's grid index
        xs = []
        for k in range(steps):
            if traced is None or first + k in traced.eager_steps:
                x = _rk_step(loop, tableau, dt, t0 + k * dt, x, read)
            else:
                x = traced.step(*traced.args(t0 + k * dt, x, hdata, first + k))
            if keep_all:
                xs.append(x)
        t_end = t0 + steps * dt
        if traced is not None and traced.outputs is not None and \
                first + steps not in traced.eager_steps:
            outs = dict(zip(traced.names, traced.outputs(
                *traced.args(t_end, x, hdata, first + steps)), strict=True))
        else:
            hist = None if read is None else (lambda name, tau: read(name, tau, t_end))
            _, outs = loop.evaluate(_time_tensor(t_end, x), x, hist, need_derivative=False)
        return x, (torch.stack(xs) if keep_all else None), outs

    return chunk


@dataclass
class _TracedStep:
    """TorchScript graphs of one step and of the outputs, made by :func:`_trace_step`;
    both take ``(t, x)`` or, with a history, ``(t, x, hdata, grid index)``."""

    step: Callable
    outputs: Callable | None
    names: list[str]
    with_history: bool
    eager_steps: set[int] = field(default_factory=set)  # grid indices stepped eagerly

    def args(self, t: float, x: Tensor, hdata: Tensor | None, index: int) -> tuple:
        tt = torch.tensor(t, dtype=x.dtype, device=x.device)
        return (tt, x, hdata, torch.tensor(index)) if self.with_history else (tt, x)


def _trace(loop: ClosedLoop, fn, args: tuple, eager: Callable[[], Tensor | tuple], what: str):
    """``(graph, "")`` for ``fn`` recorded by :func:`torch.jit.trace` on ``args``, or
    ``(None, reason)``: any :class:`torch.jit.TracerWarning` (a component turning a tensor
    into a Python number or branch, which a trace would freeze) or any difference from
    ``eager()`` (beyond 1e-12 relative in float64, 1000 eps in lower precisions) means
    the graph would not reproduce the loop."""
    # parameters enter the trace as constants, which must not require grad (the trace is
    # made afresh for every run, so later changes to them are seen)
    grads = [p for p in loop.parameters() if p.requires_grad]
    try:
        for p in grads:
            p.requires_grad_(False)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", torch.jit.TracerWarning)
            graph = torch.jit.trace(fn, args, check_trace=False)
            materialise_zero_tangents(graph.graph)
        frozen = [w for w in caught if issubclass(w.category, torch.jit.TracerWarning)]
        if frozen:
            w = frozen[0]
            return None, f"{w.filename}:{w.lineno}: {str(w.message).split('.')[0]}"
        got, want = graph(*args), eager()
    except Exception as exc:  # noqa: BLE001 - any failure means: run eagerly
        return None, f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    finally:
        for p in grads:
            p.requires_grad_(True)
    got, want = ((got,), (want,)) if isinstance(want, Tensor) else (got, want)
    for g, w in zip(got, want, strict=True):
        tol = max(1e-12, 1e3 * torch.finfo(w.dtype).eps) if w.is_floating_point() else 0.0
        if g.shape != w.shape or not (torch.allclose(
                g, w, rtol=tol, atol=tol * float(w.abs().nan_to_num().max() + 1),
                equal_nan=True) if w.is_floating_point() else torch.equal(g, w)):
            return None, f"the traced {what} does not reproduce the eager {what}"
    return graph, ""


def _trace_step(loop: ClosedLoop, method: str, dt: float, t0: float, x: Tensor,
                hdata: Tensor | None, reader_factory) -> tuple[_TracedStep | None, str]:
    """One Runge–Kutta step ``(t, x[, history, grid index]) -> x_next`` and the outputs
    ``(t, x[, ...]) -> (values...)``, each recorded by :func:`torch.jit.trace` into a
    TorchScript graph: the same aten operations, run from C++ without the components'
    Python code (a few ms to record, no code generation). Returns ``(traced, "")``, or
    ``(None, reason)`` when the step cannot be traced (see :func:`_trace`); outputs that
    cannot be traced are evaluated eagerly (``traced.outputs`` is ``None``)."""
    tableau = TABLEAUX[method]
    with_history = hdata is not None
    traced = _TracedStep(None, None, [], with_history)  # type: ignore[arg-type]
    args = traced.args(t0, x, hdata, 0)
    eager_read = reader_factory(hdata) if with_history else None

    def step(t: Tensor, x: Tensor, *h: Tensor) -> Tensor:
        if not with_history:
            return _rk_step(loop, tableau, dt, t, x, None)
        return _rk_step(loop, tableau, dt, t, x, reader_factory(h[0]), h[1])

    traced.step, why = _trace(loop, step, args,
                              lambda: _rk_step(loop, tableau, dt, t0, x, eager_read), "step")
    if traced.step is None:
        return None, why

    def outputs(t: Tensor, x: Tensor, *h: Tensor) -> tuple[Tensor, ...]:
        read = reader_factory(h[0]) if with_history else None

        def hist(name: str, tau):
            return read(name, tau, GridTime(h[1], 0.0, t))

        _, outs = loop.evaluate(t, x, hist if with_history else None, need_derivative=False)
        traced.names = list(outs)
        return tuple(outs.values())

    def eager_outputs() -> tuple[Tensor, ...]:
        hist = None if eager_read is None else (lambda name, tau: eager_read(name, tau, t0))
        _, outs = loop.evaluate(args[0], x, hist, need_derivative=False)
        return tuple(outs.values())

    if loop.order:
        traced.outputs, why = _trace(loop, outputs, args, eager_outputs, "outputs")
        if traced.outputs is None:
            _log.info("simulate: outputs not traced (%s); evaluated eagerly", why)
    return traced, ""


# ---------------------------------------------------------------------- the shared run
class _Recorder:
    def __init__(self, loop: ClosedLoop):
        self.loop = loop
        self.t: list[float] = []
        self.x: list[Tensor] = []
        self.outs: list[dict[str, Tensor]] = []

    def add(self, t: float, x: Tensor, outs: Mapping[str, Tensor],
            alive: Tensor | None = None) -> None:
        """Record; samples not ``alive`` (frozen after divergence) are recorded as NaN."""
        self.t.append(t)
        batch = x.shape[0]
        outs = {k: v.expand(batch, *v.shape[1:]) if v.dim() and v.shape[0] == 1 else v
                for k, v in outs.items()}  # shared signals (1, m) -> (B, m)
        if alive is not None and not bool(alive.all()):
            x = _mask(x, alive)
            outs = {k: _mask(v, alive) if v.dim() and v.shape[0] == alive.shape[0] else v
                    for k, v in outs.items()}
        self.x.append(x.detach().clone())
        self.outs.append({k: v.detach().clone() for k, v in outs.items()})

    def result(self, final: Tensor, status: str, message: str, timings) -> Trajectory:
        with torch.inference_mode(False):  # ordinary tensors, even when called inside
            return self._result(final, status, message, timings)

    def _result(self, final: Tensor, status: str, message: str, timings) -> Trajectory:
        loop = self.loop
        dtype = final.dtype
        if self.x:
            xs = torch.stack(self.x)
            signals = {s.signal: v for s in loop.slots
                       for v in [xs[..., s.start:s.stop].reshape(*xs.shape[:2], *s.shape)]}
            for name in self.outs[0]:
                signals[name] = torch.stack([o[name] for o in self.outs])
        else:
            signals = {}
        t = torch.tensor(self.t, dtype=dtype)
        return Trajectory(t, signals, final.detach().clone(), loop, status, message,
                          dict(timings))


class _Run:
    """What the fixed-step and the adaptive drivers share: the recorder, the progress
    bar, the timings, Ctrl-C handling and the divergence report."""

    def __init__(self, loop: ClosedLoop, t0: float, dt: float, n_steps: int,
                 progress: bool, max_abs: float):
        self.loop, self.t0, self.dt, self.n_steps = loop, t0, dt, n_steps
        self.max_abs = max_abs
        self.rec = _Recorder(loop)
        self.timings: dict[str, float] = {"compile_s": 0.0, "compiled": 0.0}
        self.progress = progress
        self.step = 0
        self.sim_time = False  # the adaptive/stiff drivers: progress in simulated time

    def time_of(self, step: int) -> float:
        return self.t0 + step * self.dt

    def drive(self, body: Callable[[_Run, object], Tensor], x: Tensor,
              on_divergence: str) -> tuple[Trajectory, bool]:
        """Run ``body(run, bar) -> final x``; ``body`` records as it goes and raises
        :class:`SimulationDiverged` (already carrying the partial trajectory), which is
        re-raised for ``on_divergence="raise"``. Returns ``(trajectory, stopped)``:
        ``stopped`` when the run ended on a divergence and the trajectory is the partial
        one (the driver returns it as it is)."""
        try:
            return self._drive(body, x), False
        except SimulationDiverged as err:
            if on_divergence == "raise":
                raise
            return err.trajectory, True

    def _drive(self, body: Callable[[_Run, object], Tensor], x: Tensor) -> Trajectory:
        bar = SimTimeProgress(self.t0, self.time_of(self.n_steps), self.progress) \
            if self.sim_time else _progress_bar(self.n_steps, self.progress)
        self.bar = bar
        start = time.perf_counter()
        status, message = "ok", ""
        self.x = x
        try:
            # no_grad, not inference_mode: a component may still differentiate inside
            # its own ``torch.enable_grad()`` block (e.g. autograd partials of a
            # backstepping controller, activation derivatives)
            with torch.no_grad():
                self.x = body(self, bar)
        except KeyboardInterrupt:
            status = "interrupted"
            message = f"interrupted at t = {self.time_of(self.step):.6g} s"
        finally:
            bar.close()
        self.timings["run_s"] = (time.perf_counter() - start - self.timings["compile_s"])
        # guards26: inside run_experiment an interrupted run raises SimulationInterrupted
        return guards.run_finished(self.rec.result(self.x, status, message, self.timings))

    def diverged(self, msg: str, *, time: float, col: int, sample: int, value: float,
                 x_last: Tensor) -> SimulationDiverged:
        comp, var, idx = self.loop.locate(col)
        msg = msg.replace("{where}", f"{comp}.{var}{list(idx) if idx else ''}")
        traj = self.rec.result(x_last, "diverged", msg, self.timings)
        return SimulationDiverged(msg, time=time, component=comp, variable=var, index=idx,
                                  sample=sample, value=value, trajectory=traj)


def _mask(v: Tensor, alive: Tensor) -> Tensor:
    keep = alive.reshape(-1, *([1] * (v.dim() - 1)))
    return torch.where(keep, v, torch.full_like(v, float("nan")))


def _bad_rows(x: Tensor, max_abs: float) -> Tensor:
    """(B,) whether a sample's state is non-finite or exceeds ``max_abs``."""
    return (~torch.isfinite(x) | (x.abs() > max_abs)).any(-1)


def _all_good(x: Tensor, max_abs: float) -> bool:
    """One reduction: ``max |x|`` is NaN (propagated) or above the bound for a bad state."""
    return x.numel() == 0 or bool(x.abs().max() <= max_abs)


def _first_bad(x: Tensor, max_abs: float) -> tuple[int, int] | None:
    if _all_good(x, max_abs):
        return None
    bad = ~torch.isfinite(x) | (x.abs() > max_abs)
    sample, col = (int(i) for i in torch.nonzero(bad)[0])
    return sample, col


# ---------------------------------------------------------------------- validation
def _real(name: str, value, *, positive: bool = False, allow_zero: bool = False) -> float:
    """A finite real number (not a bool or a string), named in the error otherwise."""
    if isinstance(value, Tensor) and value.numel() == 1 and not value.dtype.is_complex \
            and value.dtype != torch.bool:
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name}: expected a finite real number, got {value!r} "
                         f"({type(value).__name__})")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name}: expected a finite number, got {v}")
    if positive and not (v > 0 or allow_zero and v == 0):
        raise ValueError(f"{name}: expected {'>= 0' if allow_zero else '> 0'}, got {v}")
    return v


def _check_t_span(t_span) -> tuple[float, float]:
    try:
        items = list(t_span)
    except TypeError:
        raise ValueError(f"t_span: expected (t0, t1) in s, got {t_span!r}") from None
    if len(items) != 2:
        raise ValueError(f"t_span: expected two times (t0, t1) in s, got {len(items)}: "
                         f"{t_span!r}")
    t0, t1 = (_real(f"t_span[{i}]", v) for i, v in enumerate(items))
    if not t1 > t0:
        raise ValueError(f"t_span: expected finite (t0, t1) with t1 > t0, got {t_span}")
    return t0, t1


def _check_device(device) -> torch.device:
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError) as exc:
        raise ValueError(f"device: {device!r} is not a torch device ({exc})") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device: {device!r} requested but CUDA is not available in this "
                         "torch build/machine; use device='cpu'")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ValueError(f"device: {device!r} does not exist; {torch.cuda.device_count()} "
                         "CUDA device(s) visible")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"device: {device!r} requested but MPS is not available")
    if dev.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"device: expected 'cpu', 'cuda[:i]' or 'mps', got {device!r}")
    return dev


def _check_overrides(overrides) -> dict:
    if overrides is None:
        return {}
    if not isinstance(overrides, Mapping):
        raise ValueError(f"overrides: expected a mapping 'comp.state' -> value, got "
                         f"{type(overrides).__name__}")
    out = {}
    for k, v in overrides.items():
        try:
            t = torch.as_tensor(v)
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"overrides[{k!r}]: expected a number or an array of numbers, "
                             f"got {v!r}") from None
        if not (t.dtype.is_floating_point or t.dtype in (torch.int64, torch.int32,
                                                         torch.int16, torch.int8,
                                                         torch.uint8)):
            raise ValueError(f"overrides[{k!r}]: expected real numbers, got dtype {t.dtype}")
        if t.dtype.is_floating_point and not bool(torch.isfinite(t).all()):
            raise ValueError(f"overrides[{k!r}]: expected finite values")
        out[k] = v
    return out


# ---------------------------------------------------------------------- entry point
def simulate(
    loop: ClosedLoop,
    t_span: tuple[float, float],
    dt: float,
    *,
    method: str = "rk4",
    batch: int | None = None,
    x0: Tensor | None = None,
    overrides: Mapping[str, Tensor | float] | None = None,
    record_every: int = 1,
    compile: bool | str = "trace",
    progress: bool | None = None,
    max_abs: float = 1e8,
    on_divergence: str = "raise",
    initial_history: InitialHistory | None = None,
    interpolation: str = "cubic",
    dtype: torch.dtype = torch.float64,
    device: torch.device | str = "cpu",
    rtol: float = 1e-7,
    atol: float = 1e-9,
    options: Mapping[str, object] | None = None,
) -> Trajectory:
    """Integrate ``loop`` over ``t_span`` (s) and record every ``record_every`` steps.

    ``dt`` is the step (fixed-step methods) or the record spacing divided by
    ``record_every`` (adaptive methods), s. ``batch`` (default 1, or ``x0``'s batch) is
    the number of scenarios B. ``x0`` is a flat initial state ``(B, N)``, otherwise it is
    built from the components and ``overrides``. ``initial_history`` gives delayed state
    signals before ``t0`` (default: constant); ``interpolation`` (``"cubic"`` or
    ``"linear"``) is how the history buffer interpolates between steps.
    ``compile``: ``"trace"`` (default: a TorchScript trace of one step, made for this
    run; loops it cannot reproduce step eagerly, see the module docstring), ``False``
    (eager), ``True`` (:func:`torch.compile` the chunks; the compiled code is cached on
    the loop for later runs, and inductor keeps its kernels in its on-disk cache across
    processes) or ``"auto"`` (traced, compiled only when the measured speed projects
    more than ``AUTO_COMPILE_BREAK_EVEN_S`` for the rest of the run; a compilation
    failure then falls back with a warning). ``Trajectory.timings`` has ``traced``
    (1.0 / 0.0) and ``trace_s``.
    ``on_divergence``:
    ``"raise"`` a :class:`SimulationDiverged` carrying the partial trajectory, or
    ``"return"`` the partial trajectory with ``status="diverged"``, or ``"freeze"`` (fixed
    steps only) the diverging samples and go on with the others (a batched sweep keeps
    its good scenarios; see ``Trajectory.diverged_at``). ``max_abs``: a finite bound on
    ``|x|`` beyond which the run counts as diverged (non-finite values always do).
    ``rtol``, ``atol`` and ``options`` (adaptive methods only) go to the torchdiffeq
    solver as in ``odeint(..., options=options)``, or to the scipy solver of
    ``method="bdf" | "radau" | "lsoda"`` (e.g. ``{"max_step": 50.0}``; ``"jacobian"``:
    ``"fd"``, ``"ad"`` or ``"scipy"``, see :mod:`torchdnn.sim.stiff`).
    Ctrl-C returns the partial trajectory with ``status="interrupted"`` (inside
    :func:`~torchdnn.sim.guards.stop_on_interrupt`, as in ``run_experiment``, it raises
    :class:`~torchdnn.sim.guards.SimulationInterrupted` carrying it). Before any work
    every component's :meth:`~torchdnn.sim.component.Component.step_check` may refuse
    ``dt`` and a run whose state and records would not fit in memory is refused
    (:mod:`torchdnn.sim.guards`); ``options["max_rhs_calls"]`` (adaptive methods,
    default :data:`~torchdnn.sim.guards.MAX_RHS_CALLS`) bounds a solve's right-hand
    sides. The loop's parameters and buffers are moved to ``dtype``/``device`` in place,
    as :meth:`torch.nn.Module.to` does. Every argument is checked first; a bad one raises
    a ``ValueError`` naming it.
    """
    if not isinstance(loop, ClosedLoop):
        raise TypeError(f"loop: expected a ClosedLoop, got {type(loop).__name__}")
    t0, t1 = _check_t_span(t_span)
    dt = _real("dt", dt, positive=True)
    if isinstance(record_every, bool) or not isinstance(record_every, numbers.Integral) \
            or record_every < 1:
        raise ValueError(f"record_every: expected an int >= 1, got {record_every!r}")
    record_every = int(record_every)
    if batch is not None and (isinstance(batch, bool) or not isinstance(batch, numbers.Integral)
                              or batch < 1):
        raise ValueError(f"batch: expected an int >= 1 (number of scenarios), got {batch!r}")
    if on_divergence not in ("raise", "return", "freeze"):
        raise ValueError("on_divergence: expected 'raise', 'return' or 'freeze', got "
                         f"{on_divergence!r}")
    if compile not in (True, False, "auto", "trace"):
        raise ValueError(f"compile: expected True, False, 'trace' or 'auto', got {compile!r}")
    if interpolation not in ("cubic", "linear"):
        raise ValueError(f"interpolation: expected 'cubic' or 'linear', got {interpolation!r}")
    max_abs = _real("max_abs", max_abs, positive=True)
    rtol = _real("rtol", rtol, positive=True, allow_zero=True)
    atol = _real("atol", atol, positive=True, allow_zero=True)
    if rtol == 0 and atol == 0:
        raise ValueError("rtol, atol: expected at least one of them > 0")
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"dtype: expected a floating torch dtype (torch.float64 or "
                         f"torch.float32), got {dtype!r}")
    device = _check_device(device)
    if not isinstance(method, str):
        raise ValueError(f"method: expected a string, got {method!r}")
    fixed = method in TABLEAUX
    stiff = method in STIFF_METHODS
    if not fixed and not stiff and method not in _torchdiffeq_methods():
        raise ValueError(f"method: expected one of {sorted(TABLEAUX)}, a stiff scipy method "
                         f"{sorted(STIFF_METHODS)} or a torchdiffeq method "
                         f"{sorted(_torchdiffeq_methods())}, got {method!r}")
    if not fixed and on_divergence == "freeze":
        raise ValueError("on_divergence='freeze' needs a fixed-step method: an adaptive step "
                         "is shared by the whole batch")
    if not fixed and loop.history_slots:
        raise ValueError(f"method={method!r}: loops with delayed signals need a fixed-step "
                         f"method {sorted(TABLEAUX)}")
    if options is not None:
        if not isinstance(options, Mapping):
            raise ValueError(f"options: expected a mapping of solver options, got "
                             f"{type(options).__name__}")
        if fixed:
            raise ValueError(f"options: solver options apply to adaptive methods, not "
                             f"method={method!r}")
        options = dict(options)
    if x0 is not None and overrides:
        raise ValueError("x0, overrides: give a full flat x0 or per-state overrides, not both")
    overrides = _check_overrides(overrides)
    n_steps = int(round((t1 - t0) / dt))
    if n_steps < 1 or abs(n_steps * dt - (t1 - t0)) > 1e-9 * max(1.0, abs(t1 - t0)):
        raise ValueError(f"dt={dt}: the horizon {t1 - t0} s is not a whole number of steps")
    # guards26: the components' step checks and the memory estimate, before allocating
    guards.preflight(loop, dt, method, batch, x0, n_steps, record_every, dtype, device)
    loop.to(device=device, dtype=dtype)
    if x0 is None:
        x = loop.initial_state(1 if batch is None else int(batch), dtype=dtype, device=device,
                               overrides=overrides)
    else:
        try:
            x = torch.as_tensor(x0, dtype=dtype, device=device)
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"x0: expected an array of numbers of shape (B, "
                             f"{loop.state_dim}), got {type(x0).__name__}") from None
        if x.dim() != 2 or x.shape[1] != loop.state_dim:
            raise ValueError(f"x0: expected shape (B, {loop.state_dim}), got {tuple(x.shape)}")
        if batch is not None and x.shape[0] != batch:
            raise ValueError(f"x0, batch: x0 holds {x.shape[0]} scenarios but batch={batch}")
        if not bool(torch.isfinite(x).all()):
            raise ValueError("x0: expected finite values")
    if progress is None:
        progress = sys.stderr.isatty()
    run = _Run(loop, t0, dt, n_steps, bool(progress), max_abs)
    # default inputs (an unwired weight is the module's parameter, cast to the run's dtype)
    # are made afresh for each run, so weights loaded between runs are seen
    loop._defaults_cache.clear()
    if fixed:
        return _simulate_fixed(run, x, method, record_every, compile, on_divergence,
                               initial_history, interpolation)
    if stiff:
        return simulate_stiff(run, x, method, record_every, on_divergence, rtol, atol, options)
    return _simulate_adaptive(run, x, method, record_every, on_divergence, rtol, atol,
                              options)


def _torchdiffeq_methods() -> set[str]:
    from torchdiffeq._impl.odeint import SOLVERS

    return set(SOLVERS)


def _chunk_size(loop: ClosedLoop, dt: float, record_every: int) -> int:
    if not loop.history_slots:
        return record_every
    limit = int(math.floor(loop.min_delay / dt + 1e-9))
    if limit < 1:
        raise ValueError(
            f"dt={dt}: the smallest delay {loop.min_delay} s is shorter than one step; "
            "decrease dt"
        )
    return max(k for k in range(1, min(limit, record_every) + 1) if record_every % k == 0)


def _progress_bar(total: int, enabled: bool):
    """tqdm bar shown after 1 s; off a terminal it prints at most every 30 s."""
    from tqdm.auto import tqdm

    tty = sys.stderr.isatty()
    return tqdm(total=total, disable=not enabled, unit="step", delay=1.0, leave=False,
                mininterval=0.1 if tty else 30.0)


# ---------------------------------------------------------------------- fixed step
def _compiled_chunk(loop: ClosedLoop, key: tuple, chunk, cpp_wrapper: bool):
    """The loop's cache of compiled chunks: one per (method, dt, chunk, shape, ...).
    On CPU inductor's C++ wrapper calls the kernels (``cpp_wrapper``): a chunk of small
    kernels then runs ~1.4x faster than from the Python wrapper, for a longer first
    compilation (issue 16 benchmark)."""
    cache = loop.__dict__.setdefault("_compiled_chunks", {})
    if (key, cpp_wrapper) not in cache:
        cache[key, cpp_wrapper] = torch.compile(
            chunk, dynamic=False, options={"cpp_wrapper": True} if cpp_wrapper else None)
    return cache[key, cpp_wrapper]


def _simulate_fixed(run: _Run, x, method, record_every, compile, on_divergence,
                    initial_history, interpolation):
    loop, t0, dt, n_steps = run.loop, run.t0, run.dt, run.n_steps
    history = None
    reader_factory = None
    if loop.history_slots:
        history = HistoryBuffer(loop.history_slots, x, t0, dt, loop.max_delay, initial_history,
                                interpolation)
        reader_factory = history.reader
    k_chunk = _chunk_size(loop, dt, record_every)
    keep_all = history is not None
    with_history = history is not None
    eager_chunk = _make_chunk(loop, method, dt, k_chunk, with_history, keep_all)
    loop._default_inputs(x.shape[0], x)  # made eagerly, outside any compiled code
    key = (method, dt, k_chunk, keep_all, x.shape, x.dtype, x.device)
    cache = loop.__dict__.get("_compiled_chunks", {})
    cpp = x.device.type == "cpu"
    # "auto": compiled code already made for these settings costs nothing: use it
    state = {"compiled": compile is True or (compile == "auto" and (key, cpp) in cache),
             "cpp": cpp}
    stepping_chunk = eager_chunk  # the chunk of the non-compiled stretches
    if compile in ("trace", "auto") and not state["compiled"]:
        start = time.perf_counter()
        traced, why = _trace_step(loop, method, dt, t0, x,
                                  None if history is None else history.data, reader_factory)
        run.timings["trace_s"] = time.perf_counter() - start
        if traced is not None:
            if history is not None:
                traced.eager_steps = history.eager_steps
            stepping_chunk = _make_chunk(loop, method, dt, k_chunk, with_history, keep_all,
                                         traced, t0)
            run.timings["traced_outputs"] = float(traced.outputs is not None)
            run.timings["traced"] = 1.0
        else:
            run.timings["traced"] = 0.0
            _log.info("simulate: the loop is not traced (%s); stepping eagerly", why)
    max_abs = run.max_abs

    def body(run: _Run, bar) -> Tensor:
        x = run.x
        read0 = None if history is None else history.reader(history.data)
        _, outs = loop.evaluate(torch.tensor(t0, dtype=x.dtype, device=x.device), x,
                                None if read0 is None else lambda n, tau: read0(n, tau, t0),
                                need_derivative=False)
        run.rec.add(t0, x, outs)
        alive = torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
        run.alive = alive
        eager_s, eager_steps = 0.0, 0
        while run.step < n_steps and bool(alive.any()):
            step = run.step
            n = min(k_chunk, n_steps - step)
            hdata = None if history is None else history.data
            t_start = time.perf_counter()
            if n == k_chunk and state["compiled"]:
                fn = _compiled_chunk(loop, key, eager_chunk, state["cpp"])
                first = not state.get("warm")
                try:
                    x_new, xs, outs = fn(torch.tensor(run.time_of(step), dtype=x.dtype,
                                                      device=x.device), x, hdata,
                                         reader_factory)
                except Exception as exc:  # noqa: BLE001 - only "auto" falls back
                    run.timings["compile_s"] += time.perf_counter() - t_start
                    if state["cpp"]:  # once more, with inductor's Python wrapper
                        _log.info("simulate: compiling with cpp_wrapper failed (%r); "
                                  "retrying with the Python wrapper", exc)
                        state["cpp"] = False
                        continue
                    if compile is True:
                        raise
                    warnings.warn(f"simulate(compile='auto'): compilation failed ({exc!r}); "
                                  "continuing eagerly", stacklevel=3)
                    state["compiled"] = False
                    continue
                if first:
                    run.timings["compile_s"] += time.perf_counter() - t_start
                    state["warm"] = True
                    run.timings["compiled"] = 1.0
            else:
                fn = stepping_chunk if n == k_chunk else \
                    _make_chunk(loop, method, dt, n, with_history, keep_all)
                x_new, xs, outs = fn(run.time_of(step), x, hdata, reader_factory)
                eager_s += time.perf_counter() - t_start
                eager_steps += n
                if compile == "auto" and not state["compiled"] and eager_s >= \
                        AUTO_COMPILE_PROBE_S:
                    left = (n_steps - step - n) * eager_s / eager_steps
                    state["compiled"] = left > AUTO_COMPILE_BREAK_EVEN_S
            if alive.all() and _all_good(x_new, max_abs):
                newly = None
            else:
                newly = _bad_rows(x_new, max_abs) & alive
                if not bool(newly.any()):
                    newly = None
            if newly is not None:
                if on_divergence != "freeze":
                    raise _locate_divergence(run, method, x, step, n, history)
                times = _divergence_times(loop, method, dt, x, run.time_of(step), n, history,
                                          max_abs)
                run.diverged_at[newly.cpu()] = times[newly].cpu()
                alive = alive & ~newly
                run.alive = alive
            if not bool(alive.all()):  # frozen samples keep their last good state
                x_new = torch.where(alive[:, None], x_new, x)
                if xs is not None:
                    xs = torch.where(alive[None, :, None], xs, x.unsqueeze(0))
            if history is not None:
                history.write(xs)
            x = x_new
            run.x = x
            run.step = step + n
            if run.step % record_every == 0 or run.step == n_steps:
                run.rec.add(run.time_of(run.step), x, outs, alive)
            bar.update(n)
        return x

    run.diverged_at = torch.full((x.shape[0],), float("nan"), dtype=x.dtype)
    traj, stopped = run.drive(body, x, on_divergence)
    if stopped:
        return traj
    alive = getattr(run, "alive", None)
    if on_divergence == "freeze" and alive is not None and not bool(alive.all()) \
            and traj.status == "ok":
        dead = torch.nonzero(~alive.cpu()).flatten().tolist()
        traj.status = "diverged"
        traj.message = (f"{len(dead)} of {x.shape[0]} samples diverged (first at t = "
                        f"{float(run.diverged_at[dead].min()):.6g} s): samples {dead[:20]}; "
                        "the others ran to the end")
    traj.diverged_at = run.diverged_at if on_divergence == "freeze" else None
    return traj


def _replay(loop, method, dt, x, t_start: float, n, history):
    """Re-run a chunk eagerly, step by step: yields ``(t_after, x_before, x_after)``."""
    tableau = TABLEAUX[method]
    read = None if history is None else history.reader(history.data)
    with torch.no_grad():
        for k in range(n):
            x_next = _rk_step(loop, tableau, dt, t_start + k * dt, x, read)
            yield t_start + (k + 1) * dt, x, x_next
            x = x_next


def _divergence_times(loop, method, dt, x, t_start, n, history, max_abs) -> Tensor:
    """Per sample, the time of the first bad step of the chunk (re-run eagerly); NaN for
    samples that stay good."""
    times = torch.full((x.shape[0],), float("nan"), dtype=x.dtype, device=x.device)
    for t_after, _, x_after in _replay(loop, method, dt, x, t_start, n, history):
        times[_bad_rows(x_after, max_abs) & torch.isnan(times)] = t_after
    return times


def _locate_divergence(run: _Run, method, x, step, n, history) -> SimulationDiverged:
    """Re-run the failing chunk step by step to find the first bad value."""
    dt, max_abs = run.dt, run.max_abs
    xk, t_bad = x, run.time_of(step + n)
    sample, col, value = 0, 0, float("nan")  # defaults if not reproduced step-wise
    for t_after, x_before, x_after in _replay(run.loop, method, dt, x, run.time_of(step), n,
                                              history):
        bad = _first_bad(x_after, max_abs)
        if bad is not None:
            sample, col = bad
            t_bad, value, xk = t_after, float(x_after[sample, col]), x_before
            break
        xk = x_after
    msg = (f"simulation diverged at t = {t_bad:.6g} s: {{where}} = {value:.6g} in sample "
           f"{sample} (|value| > max_abs={max_abs:g} or non-finite); the last good state "
           f"is at t = {t_bad - dt:.6g} s")
    return run.diverged(msg, time=t_bad, col=col, sample=sample, value=value, x_last=xk)


# ---------------------------------------------------------------------- adaptive
class _CountingRHS:
    """``loop.rhs`` counting its calls and moving ``progress`` (a
    :class:`SimTimeProgress`) to the simulated time of each call."""

    def __init__(self, loop: ClosedLoop):
        self.loop, self.calls, self.progress = loop, 0, None
        self.budget: guards.AdaptiveBudget | None = None  # guards26

    def __call__(self, t: Tensor, x: Tensor) -> Tensor:
        self.calls += 1
        if self.budget is not None:  # guards26: stops a solve that would never end
            self.budget.charge(float(t))
        if self.progress is not None:
            self.progress.to(float(t))
        return self.loop.rhs(t, x)


def _adaptive_solver(method: str, func, x: Tensor, grid: Tensor, rtol: float, atol: float,
                     options: dict | None = None):
    """A torchdiffeq solver set up as ``odeint`` does (its input checks and wrappers)."""
    from torchdiffeq._impl.misc import _check_inputs
    from torchdiffeq._impl.odeint import SOLVERS

    shapes, func, y0, grid, rtol, atol, method, options, _, reversed_ = _check_inputs(
        func, x, grid, rtol, atol, method, options, None, SOLVERS)
    return SOLVERS[method](func=func, y0=y0, rtol=rtol, atol=atol, **options), grid


def _simulate_adaptive(run: _Run, x, method, record_every, on_divergence, rtol, atol,
                       options=None):
    """One solve over the record grid: the solver advances from record time to record
    time (``_advance``), so its step size and error control carry over; solvers without
    that entry point (fixed-grid torchdiffeq methods, scipy) integrate the grid in one
    ``integrate`` call."""
    loop, n_steps = run.loop, run.n_steps
    rec_steps = list(range(0, n_steps, record_every)) + [n_steps]
    grid = torch.tensor([run.time_of(s) for s in rec_steps], dtype=x.dtype, device=x.device)
    func = _CountingRHS(loop)
    # guards26: options["max_rhs_calls"] is the budget of the solve, not a solver option
    options, func.budget = guards.adaptive_budget(method, run.t0, float(grid[-1]), options)
    run.timings.pop("compiled", None)
    run.sim_time = True

    def body(run: _Run, bar) -> Tensor:
        x = run.x
        func.progress = bar
        _, outs = loop.evaluate(grid[0], x, need_derivative=False)
        run.rec.add(run.t0, x, outs)
        solver, g = _adaptive_solver(method, func, x, grid, rtol, atol, options)
        stepwise = hasattr(solver, "_advance") and hasattr(solver, "_before_integrate")
        if stepwise:
            advance = _guarded(solver._advance)
            _guarded(solver._before_integrate)(g)
        else:
            sol = _guarded(solver.integrate)(g)
            advance = iter(sol[1:]).__next__ if sol is not None else None
        for k in range(1, len(rec_steps)):
            x_new = advance(g[k]) if stepwise else (advance() if advance else None)
            message = ""
            if x_new is None and func.budget.exceeded:  # guards26: the budget stopped it
                raise run.diverged(func.budget.exceeded, time=run.time_of(rec_steps[k - 1]),
                                   col=0, sample=0, value=math.nan, x_last=x)
            if x_new is None:  # the solver gave up (underflow in dt, too many steps)
                x_new, message = torch.full_like(x, float("nan")), _guarded.last
            bad = _first_bad(x_new, run.max_abs)
            if bad is not None:
                sample, col = bad
                a, b = run.time_of(rec_steps[k - 1]), run.time_of(rec_steps[k])
                raise run.diverged(
                    f"simulation diverged between t = {a:.6g} s and {b:.6g} s: {{where}} in "
                    f"sample {sample} {message}".strip(), time=b, col=col, sample=sample,
                    value=float(x_new[sample, col]), x_last=x)
            x = x_new
            run.x = x
            run.step = rec_steps[k]
            _, outs = loop.evaluate(grid[k], x, need_derivative=False)
            run.rec.add(run.time_of(run.step), x, outs)
            bar.to(run.time_of(run.step))
            run.timings["rhs_calls"] = float(func.calls)
        return x

    traj, stopped = run.drive(body, x, on_divergence)
    if stopped:
        return traj
    traj.timings["rhs_calls"] = float(func.calls)
    return traj


class _Guard:
    """Calls a solver entry point; torchdiffeq reports "underflow in dt" and
    "max_num_steps exceeded" by ``AssertionError``: returned as ``None`` (a divergence),
    with the message kept in ``last``."""

    last = ""

    def __call__(self, fn):
        def wrapped(*args):
            try:
                return fn(*args)
            except AssertionError as exc:
                _Guard.last = str(exc)
                return None
        return wrapped


_guarded = _Guard()
