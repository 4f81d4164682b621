"""The fixed-step driver (``euler``, ``heun``, ``rk4``): advances in chunks of
``record_every`` steps (fewer when a delay is shorter than that) with the run's
:class:`~torchdnn.sim.steppers.Stepper`, records at every ``record_every``-th step,
writes the history of delayed signals, and on a bad state locates it (re-running the
chunk eagerly step by step) or, with ``on_divergence="freeze"``, freezes the diverged
samples and goes on with the others. Traced graphs replay under
:func:`torch.inference_mode` where they may (:func:`replays_in_inference_mode`)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchdnn.sim.clock import GridClock
from torchdnn.sim.history import HistoryBuffer, InitialHistory
from torchdnn.sim.loop import ClosedLoop
from torchdnn.sim.probe import probe_signals
from torchdnn.sim.recording import Run, all_good, bad_rows, first_bad
from torchdnn.sim.steppers import AutoStepper, CompiledStepper, Stepper, TracedStepper, rk_step
from torchdnn.sim.tracing import trace_stepper
from torchdnn.sim.trajectory import SimulationDiverged, Trajectory


def choose_stepper(loop: ClosedLoop, method: str, clock: GridClock, compile: bool | str,
                   reader, hdata: Tensor | None, x: Tensor, size: int, n_steps: int,
                   timings: dict) -> Stepper:
    """The run's stepper for ``compile`` (see :mod:`torchdnn.sim.steppers`); tries the
    trace once."""
    eager = Stepper(loop, method, clock, reader, reader is not None)
    make = getattr(compile, "make_stepper", None)
    if make is not None:  # a loop's own stepper (e.g. a fused step); None: traced
        own = make(eager, hdata, x, size, timings)
        if own is not None:
            return own
        compile = "trace"
    if compile is False:
        return eager
    compiled = CompiledStepper(eager, size, x, strict=compile is True)
    if compile is True or (compile == "auto" and (compiled.key, compiled.cpp) in
                           loop.__dict__.get("_compiled_chunks", {})):
        return compiled  # "auto": compiled code made for these settings costs nothing
    first = trace_stepper(eager, hdata, x, timings)
    return first if compile == "trace" else AutoStepper(first, compiled, n_steps)


def replays_in_inference_mode(stepper: Stepper, hdata: Tensor | None, x: Tensor) -> bool:
    """Whether ``stepper``'s chunks may run under :func:`torch.inference_mode` (no
    autograd bookkeeping per operation: ~30 % less CPU per step for the book's loops,
    the same operations): only a :class:`TracedStepper` whose records are graphs
    (eager code may differentiate inside a component's own ``torch.enable_grad()``;
    the few eager steps near t0 run outside, :func:`graphs_only`), and whose graphs run
    there and give bit-identical results on the first step's inputs (a graph that
    recorded forward-mode AD, say, may not)."""
    if not isinstance(stepper, TracedStepper) or (
            stepper.outputs_graph is None and stepper.loop.order):
        return False
    graphs = [g for g in (stepper.step_graph, stepper.outputs_graph) if g is not None]
    args = TracedStepper.args(stepper.clock.step_time(0), 0, x, hdata)
    try:
        with torch.no_grad():
            want = [g(*args) for g in graphs]
        with torch.inference_mode():
            got = [g(*args) for g in graphs]
    except Exception:  # noqa: BLE001 - any failure means: replay under no_grad
        return False
    flat = [(a, b) for g, w in zip(got, want, strict=True)
            for a, b in (zip(g, w, strict=True) if isinstance(w, tuple) else [(g, w)])]
    return all(a.shape == b.shape and torch.equal(a, b) for a, b in flat)


def graphs_only(stepper: Stepper, step: int, n: int) -> bool:
    """Whether the chunk of ``n`` steps from grid point ``step`` runs no eager step."""
    return not any(k in stepper.eager_steps  # type: ignore[attr-defined]  # a TracedStepper
                   for k in range(step, step + n + 1))


def chunk_size(loop: ClosedLoop, dt: float, record_every: int) -> int:
    """Steps per chunk: ``record_every``, or its largest divisor within the smallest
    delay (a chunk reads only history written before it)."""
    if not loop.history_slots:
        return record_every
    limit = int(math.floor(loop.min_delay / dt + 1e-9))
    if limit < 1:
        raise ValueError(
            f"dt={dt}: the smallest delay {loop.min_delay} s is shorter than one step; "
            "decrease dt"
        )
    return max(k for k in range(1, min(limit, record_every) + 1) if record_every % k == 0)


def simulate_fixed(run: Run, x: Tensor, method: str, record_every: int, compile: bool | str,
                   on_divergence: str, initial_history: InitialHistory | None,
                   interpolation: str) -> Trajectory:
    loop, n_steps, max_abs = run.loop, run.n_steps, run.max_abs
    history = None
    if loop.history_slots:
        history = HistoryBuffer(loop.history_slots, x, run.t0, run.dt, loop.max_delay,
                                initial_history, interpolation)
    reader = None if history is None else history.reader
    k_chunk = chunk_size(loop, run.dt, record_every)
    run.clock = clock = GridClock(run.t0, run.dt, k_chunk)
    loop._default_inputs(x.shape[0], x)  # made eagerly, outside any traced or compiled code
    read0 = None if history is None else history.reader(history.data)
    with torch.no_grad():  # as the stepping (see Run.drive)
        outs0 = probe_signals(
            loop, torch.tensor(clock.step_time(0), dtype=x.dtype, device=x.device), x,
            None if read0 is None else lambda n, tau: read0(n, tau, 0, 0.0))
    stepper = choose_stepper(loop, method, clock, compile, reader,
                             None if history is None else history.data, x, k_chunk, n_steps,
                             run.timings)
    inference = replays_in_inference_mode(stepper, None if history is None else history.data,
                                          x)
    run.timings["inference_mode"] = float(inference)
    run.diverged_at = torch.full((x.shape[0],), float("nan"), dtype=x.dtype)

    def body(run: Run, bar) -> Tensor:
        x = run.x
        run.rec.add(run.t0, x, outs0)
        alive = torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
        run.alive = alive
        everyone = True  # alive.all(), kept as a number: no reduction per chunk
        while run.step < n_steps and (everyone or bool(alive.any())):
            step = run.step
            n = min(k_chunk, n_steps - step)
            hdata = None if history is None else history.data
            graphs = inference and graphs_only(stepper, step, n)
            with torch.inference_mode(graphs):
                x_new, xs, outs = stepper.chunk(step, n, x, hdata, run.timings)
            if graphs:  # an ordinary tensor for what follows (e.g. an eager re-run)
                x_new = x_new.clone()
            if everyone and all_good(x_new, max_abs):
                newly = None
            else:
                newly = bad_rows(x_new, max_abs) & alive
                if not bool(newly.any()):
                    newly = None
            if newly is not None:
                if on_divergence != "freeze":
                    raise _locate_divergence(run, method, x, step, n, history)
                times = _divergence_times(run, method, x, step, n, history)
                run.diverged_at[newly.cpu()] = times[newly].cpu()
                alive = alive & ~newly
                run.alive = alive
                everyone = False
            if not everyone:  # frozen samples keep their last good state
                x_new = torch.where(alive[:, None], x_new, x)
                if xs is not None:
                    xs = torch.where(alive[None, :, None], xs, x.unsqueeze(0))
            if history is not None:
                history.write(xs)
            x = x_new
            run.x = x
            run.step = step + n
            if run.step % record_every == 0 or run.step == n_steps:
                run.rec.add(run.time_of(run.step), x, outs, None if everyone else alive)
            bar.update(n)
        return x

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


def _replay(run: Run, method: str, x: Tensor, step: int, n: int, history):
    """Re-run a chunk eagerly, step by step: yields ``(t_after, x_before, x_after)``."""
    read = None if history is None else history.reader(history.data)
    with torch.no_grad():
        for k in range(n):
            x_next = rk_step(run.loop, method, run.clock, run.clock.step_time(step + k),
                             step + k, x, read)
            yield run.clock.step_time(step + k + 1, end=True), x, x_next
            x = x_next


def _divergence_times(run: Run, method: str, x: Tensor, step: int, n: int, history) -> Tensor:
    """Per sample, the time of the first bad step of the chunk (re-run eagerly); NaN for
    samples that stay good."""
    times = torch.full((x.shape[0],), float("nan"), dtype=x.dtype, device=x.device)
    for t_after, _, x_after in _replay(run, method, x, step, n, history):
        times[bad_rows(x_after, run.max_abs) & torch.isnan(times)] = t_after
    return times


def _locate_divergence(run: Run, method: str, x: Tensor, step: int, n: int,
                       history) -> SimulationDiverged:
    """Re-run the failing chunk step by step to find the first bad value."""
    max_abs = run.max_abs
    xk, t_bad = x, run.time_of(step + n)
    sample, col, value = 0, 0, float("nan")  # defaults if not reproduced step-wise
    for t_after, x_before, x_after in _replay(run, method, x, step, n, history):
        bad = first_bad(x_after, max_abs)
        if bad is not None:
            sample, col = bad
            t_bad, value, xk = t_after, float(x_after[sample, col]), x_before
            break
        xk = x_after
    msg = (f"simulation diverged at t = {t_bad:.6g} s: {{where}} = {value:.6g} in sample "
           f"{sample} (|value| > max_abs={max_abs:g} or non-finite); the last good state "
           f"is at t = {t_bad - run.dt:.6g} s")
    return run.diverged(msg, time=t_bad, col=col, sample=sample, value=value, x_last=xk)
