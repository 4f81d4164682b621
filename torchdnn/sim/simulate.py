"""Batched simulation of a :class:`~torchdnn.sim.loop.ClosedLoop`.

Fixed-step explicit Runge–Kutta (``euler``, ``heun``, ``rk4``) advances in *chunks* of
``record_every`` steps: one chunk is a pure function of ``(t, x, history)`` which
``compile=True`` hands to :func:`torch.compile` (the Python work of a chunk then runs
once, at compile time). Between chunks the simulator records the signals, writes the
history buffer of delayed signals, checks for divergence and updates the progress bar.

Any other ``method`` (``"dopri5"``, ``"bosh3"``, ...) goes through
:func:`torchdiffeq.odeint`, record interval by record interval, so that divergence and
Ctrl-C still keep what was computed.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
from torch import Tensor

from torchdnn.sim.history import HistoryBuffer, InitialHistory
from torchdnn.sim.loop import ClosedLoop

#: Butcher tableaux (a, b, c) of the fixed-step methods.
TABLEAUX: dict[str, tuple[list[list[float]], list[float], list[float]]] = {
    "euler": ([[]], [1.0], [0.0]),
    "heun": ([[], [1.0]], [0.5, 0.5], [0.0, 1.0]),
    "rk4": ([[], [0.5], [0.0, 0.5], [0.0, 0.0, 1.0]], [1 / 6, 1 / 3, 1 / 3, 1 / 6],
            [0.0, 0.5, 0.5, 1.0]),
}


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


def _rk_step(loop: ClosedLoop, tableau, dt: float, t: Tensor, x: Tensor, read) -> Tensor:
    a, b, c = tableau
    ks: list[Tensor] = []
    for i in range(len(b)):
        xi = x
        for j, aij in enumerate(a[i]):
            if aij != 0.0:
                xi = xi + (dt * aij) * ks[j]
        ti = t + c[i] * dt
        hist = None if read is None else (lambda name, tau, _t=ti: read(name, tau, _t))
        ks.append(loop.evaluate(ti, xi, hist)[0])
    out = x
    for bi, k in zip(b, ks, strict=True):
        out = out + (dt * bi) * k
    return out


def _make_chunk(loop: ClosedLoop, method: str, dt: float, steps: int, with_history: bool,
                keep_all: bool):
    tableau = TABLEAUX[method]

    def chunk(t0: Tensor, x: Tensor, hdata: Tensor | None, reader_factory):
        read = reader_factory(hdata) if with_history else None
        xs = []
        for k in range(steps):
            x = _rk_step(loop, tableau, dt, t0 + k * dt, x, read)
            if keep_all:
                xs.append(x)
        t_end = t0 + steps * dt
        hist = None if read is None else (lambda name, tau: read(name, tau, t_end))
        _, outs = loop.evaluate(t_end, x, hist, need_derivative=False)
        return x, (torch.stack(xs) if keep_all else None), outs

    return chunk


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
        return Trajectory(t, signals, final.detach(), loop, status, message, timings)


def _mask(v: Tensor, alive: Tensor) -> Tensor:
    keep = alive.reshape(-1, *([1] * (v.dim() - 1)))
    return torch.where(keep, v, torch.full_like(v, float("nan")))


def _bad_rows(x: Tensor, max_abs: float) -> Tensor:
    """(B,) whether a sample's state is non-finite or exceeds ``max_abs``."""
    return (~torch.isfinite(x) | (x.abs() > max_abs)).any(-1)


def _first_bad(x: Tensor, max_abs: float) -> tuple[int, int] | None:
    bad = ~torch.isfinite(x) | (x.abs() > max_abs)
    if not bool(bad.any()):
        return None
    sample, col = (int(i) for i in torch.nonzero(bad)[0])
    return sample, col


def simulate(
    loop: ClosedLoop,
    t_span: tuple[float, float],
    dt: float,
    *,
    method: str = "rk4",
    batch: int = 1,
    x0: Tensor | None = None,
    overrides: Mapping[str, Tensor | float] | None = None,
    record_every: int = 1,
    compile: bool = False,
    progress: bool | None = None,
    max_abs: float = 1e8,
    on_divergence: str = "raise",
    initial_history: InitialHistory | None = None,
    interpolation: str = "cubic",
    dtype: torch.dtype = torch.float64,
    device: torch.device | str = "cpu",
    rtol: float = 1e-7,
    atol: float = 1e-9,
) -> Trajectory:
    """Integrate ``loop`` over ``t_span`` (s) and record every ``record_every`` steps.

    ``dt`` is the step (fixed-step methods) or the record spacing divided by
    ``record_every`` (adaptive methods). ``x0`` is a flat initial state ``(B, N)``,
    otherwise it is built from the components and ``overrides``. ``initial_history``
    gives delayed state signals before ``t0`` (default: constant); ``interpolation``
    (``"cubic"`` or ``"linear"``) is how the history buffer interpolates between steps.
    ``on_divergence``:
    ``"raise"`` a :class:`SimulationDiverged` carrying the partial trajectory, or
    ``"return"`` the partial trajectory with ``status="diverged"``, or ``"freeze"`` (fixed
    steps only) the diverging samples and go on with the others (a batched sweep keeps
    its good scenarios; see ``Trajectory.diverged_at``). Ctrl-C returns the
    partial trajectory with ``status="interrupted"``. The loop's parameters and buffers
    are moved to ``dtype``/``device`` in place, as :meth:`torch.nn.Module.to` does.
    """
    t0, t1 = (float(v) for v in t_span)
    if not (math.isfinite(t0) and math.isfinite(t1) and t1 > t0):
        raise ValueError(f"t_span: expected finite (t0, t1) with t1 > t0, got {t_span}")
    if not dt > 0:
        raise ValueError(f"dt: expected > 0, got {dt}")
    if not (isinstance(record_every, int) and record_every >= 1):
        raise ValueError(f"record_every: expected an int >= 1, got {record_every!r}")
    if on_divergence not in ("raise", "return", "freeze"):
        raise ValueError("on_divergence: expected 'raise', 'return' or 'freeze', got "
                         f"{on_divergence!r}")
    fixed = method in TABLEAUX
    if not fixed and method not in _torchdiffeq_methods():
        raise ValueError(f"method: expected one of {sorted(TABLEAUX)} or a torchdiffeq method "
                         f"{sorted(_torchdiffeq_methods())}, got {method!r}")
    loop.to(device=device, dtype=dtype)
    if not fixed and on_divergence == "freeze":
        raise ValueError("on_divergence='freeze' needs a fixed-step method: an adaptive step "
                         "is shared by the whole batch")
    if not fixed and loop.history_slots:
        raise ValueError(f"method={method!r}: loops with delayed signals need a fixed-step "
                         f"method {sorted(TABLEAUX)}")
    if x0 is not None and overrides:
        raise ValueError("x0, overrides: give a full flat x0 or per-state overrides, not both")
    if x0 is None:
        x = loop.initial_state(batch, dtype=dtype, device=device, overrides=overrides)
    else:
        x = torch.as_tensor(x0, dtype=dtype, device=device)
        if x.dim() != 2 or x.shape[1] != loop.state_dim:
            raise ValueError(f"x0: expected shape (B, {loop.state_dim}), got {tuple(x.shape)}")
    n_steps = int(round((t1 - t0) / dt))
    if abs(n_steps * dt - (t1 - t0)) > 1e-9 * max(1.0, abs(t1 - t0)):
        raise ValueError(f"dt={dt}: the horizon {t1 - t0} s is not a whole number of steps")
    if progress is None:
        progress = sys.stderr.isatty()
    if fixed:
        return _simulate_fixed(loop, x, t0, dt, n_steps, method, record_every, compile,
                               progress, max_abs, on_divergence, initial_history,
                               interpolation)
    return _simulate_adaptive(loop, x, t0, dt, n_steps, method, record_every, progress,
                              max_abs, on_divergence, rtol, atol)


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


def _simulate_fixed(loop, x, t0, dt, n_steps, method, record_every, compile, progress,
                    max_abs, on_divergence, initial_history, interpolation):
    history = None
    reader_factory = None
    if loop.history_slots:
        history = HistoryBuffer(loop.history_slots, x, t0, dt, loop.max_delay, initial_history,
                                interpolation)
        reader_factory = history.reader
    k_chunk = _chunk_size(loop, dt, record_every)
    keep_all = history is not None
    chunk = _make_chunk(loop, method, dt, k_chunk, history is not None, keep_all)
    timings: dict[str, float] = {"compile_s": 0.0}
    if compile:  # cached on the loop: a later run with the same settings reuses the code
        cache = loop.__dict__.setdefault("_compiled_chunks", {})
        key = (method, dt, k_chunk, keep_all, x.shape, x.dtype, x.device)
        if key not in cache:
            cache[key] = torch.compile(chunk, dynamic=False)
        run_chunk = cache[key]
    else:
        run_chunk = chunk
    tt = lambda s: torch.tensor(t0 + s * dt, dtype=x.dtype, device=x.device)  # noqa: E731
    rec = _Recorder(loop)
    read0 = None if history is None else history.reader(history.data)
    _, outs = loop.evaluate(tt(0), x,
                            None if read0 is None else lambda n, tau: read0(n, tau, tt(0)),
                            need_derivative=False)
    rec.add(t0, x, outs)
    status, message = "ok", ""
    step = 0
    alive = torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
    diverged_at = torch.full((x.shape[0],), float("nan"), dtype=x.dtype)
    bar = _progress_bar(n_steps, progress)
    start = time.perf_counter()
    try:
        with torch.no_grad():
            while step < n_steps and bool(alive.any()):
                n = min(k_chunk, n_steps - step)
                t_start = time.perf_counter()
                if n == k_chunk:
                    hdata = None if history is None else history.data
                    x_new, xs, outs = run_chunk(tt(step), x, hdata, reader_factory)
                else:  # the last, partial chunk runs eagerly
                    x_new, xs, outs = _make_chunk(loop, method, dt, n, history is not None,
                                                  keep_all)(tt(step), x,
                                                            None if history is None
                                                            else history.data, reader_factory)
                if compile and step == 0:
                    timings["compile_s"] = time.perf_counter() - t_start
                newly = _bad_rows(x_new, max_abs) & alive
                if bool(newly.any()):
                    if on_divergence != "freeze":
                        err = _locate_divergence(loop, method, dt, x, step, t0, n, history,
                                                 max_abs, rec)
                        if on_divergence == "raise":
                            raise err
                        return err.trajectory
                    times = _divergence_times(loop, method, dt, x, step, t0, n, history,
                                              max_abs)
                    diverged_at[newly.cpu()] = times[newly].cpu()
                    alive = alive & ~newly
                if not bool(alive.all()):  # frozen samples keep their last good state
                    x_new = torch.where(alive[:, None], x_new, x)
                    if xs is not None:
                        xs = torch.where(alive[None, :, None], xs, x.unsqueeze(0))
                if history is not None:
                    history.write(xs)
                x = x_new
                step += n
                if step % record_every == 0 or step == n_steps:
                    rec.add(t0 + step * dt, x, outs, alive)
                bar.update(n)
    except KeyboardInterrupt:
        status, message = "interrupted", f"interrupted at t = {t0 + step * dt:.6g} s"
    finally:
        bar.close()
    timings["run_s"] = time.perf_counter() - start - timings["compile_s"]
    if on_divergence == "freeze" and not bool(alive.all()) and status == "ok":
        dead = torch.nonzero(~alive.cpu()).flatten().tolist()
        status = "diverged"
        message = (f"{len(dead)} of {x.shape[0]} samples diverged (first at t = "
                   f"{float(diverged_at[dead].min()):.6g} s): samples {dead[:20]}; the others "
                   "ran to the end")
    traj = rec.result(x, status, message, timings)
    traj.diverged_at = diverged_at if on_divergence == "freeze" else None
    return traj


def _divergence_times(loop, method, dt, x, step, t0, n, history, max_abs) -> Tensor:
    """Per sample, the time of the first bad step of the chunk (re-run eagerly); NaN for
    samples that stay good."""
    times = torch.full((x.shape[0],), float("nan"), dtype=x.dtype, device=x.device)
    for t_after, _, x_after in _replay(loop, method, dt, x, step, t0, n, history):
        times[_bad_rows(x_after, max_abs) & torch.isnan(times)] = t_after
    return times


def _replay(loop, method, dt, x, step, t0, n, history):
    """Re-run a chunk eagerly, step by step: yields ``(t_after, x_before, x_after)``."""
    tableau = TABLEAUX[method]
    read = None if history is None else history.reader(history.data)
    with torch.no_grad():
        for k in range(n):
            tk = torch.tensor(t0 + (step + k) * dt, dtype=x.dtype, device=x.device)
            x_next = _rk_step(loop, tableau, dt, tk, x, read)
            yield t0 + (step + k + 1) * dt, x, x_next
            x = x_next


def _locate_divergence(loop, method, dt, x, step, t0, n, history, max_abs,
                       rec) -> SimulationDiverged:
    """Re-run the failing chunk step by step to find the first bad value."""
    xk, t_bad = x, t0 + (step + n) * dt
    sample, col, value = 0, 0, float("nan")  # defaults if not reproduced step-wise
    for t_after, x_before, x_after in _replay(loop, method, dt, x, step, t0, n, history):
        bad = _first_bad(x_after, max_abs)
        if bad is not None:
            sample, col = bad
            t_bad, value, xk = t_after, float(x_after[sample, col]), x_before
            break
        xk = x_after
    comp, var, idx = loop.locate(col)
    traj = rec.result(xk, "diverged", "", {})
    msg = (f"simulation diverged at t = {t_bad:.6g} s: {comp}.{var}{list(idx) if idx else ''}"
           f" = {value:.6g} in sample {sample} (|value| > max_abs={max_abs:g} or non-finite);"
           f" the last good state is at t = {t_bad - dt:.6g} s")
    traj.message = msg
    return SimulationDiverged(msg, time=t_bad, component=comp, variable=var, index=idx,
                              sample=sample, value=value, trajectory=traj)


def _simulate_adaptive(loop, x, t0, dt, n_steps, method, record_every, progress, max_abs,
                       on_divergence, rtol, atol):
    import torchdiffeq
    rec = _Recorder(loop)
    t_of = lambda s: torch.tensor(t0 + s * dt, dtype=x.dtype, device=x.device)  # noqa: E731
    _, outs = loop.evaluate(t_of(0), x, need_derivative=False)
    rec.add(t0, x, outs)
    status, message, step = "ok", "", 0
    bar = _progress_bar(n_steps, progress)
    start = time.perf_counter()
    try:
        with torch.no_grad():
            while step < n_steps:
                n = min(record_every, n_steps - step)
                ts = torch.stack([t_of(step), t_of(step + n)])
                try:
                    x_new = torchdiffeq.odeint(loop.rhs, x, ts, method=method, rtol=rtol,
                                               atol=atol)[-1]
                except AssertionError as exc:  # torchdiffeq: "underflow in dt"
                    x_new = torch.full_like(x, float("nan"))
                    message = str(exc)
                bad = _first_bad(x_new, max_abs)
                if bad is not None:
                    sample, col = bad
                    comp, var, idx = loop.locate(col)
                    msg = (f"simulation diverged between t = {t0 + step * dt:.6g} s and "
                           f"{t0 + (step + n) * dt:.6g} s: {comp}.{var}"
                           f"{list(idx) if idx else ''} in sample {sample} {message}").strip()
                    traj = rec.result(x, "diverged", msg, {})
                    err = SimulationDiverged(msg, time=t0 + (step + n) * dt, component=comp,
                                             variable=var, index=idx, sample=sample,
                                             value=float(x_new[sample, col]), trajectory=traj)
                    if on_divergence == "raise":
                        raise err
                    return traj
                x = x_new
                step += n
                _, outs = loop.evaluate(t_of(step), x, need_derivative=False)
                rec.add(t0 + step * dt, x, outs)
                bar.update(n)
    except KeyboardInterrupt:
        status, message = "interrupted", f"interrupted at t = {t0 + step * dt:.6g} s"
    finally:
        bar.close()
    return rec.result(x, status, message, {"run_s": time.perf_counter() - start})
