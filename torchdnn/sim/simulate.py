"""Batched simulation of a :class:`~torchdnn.sim.loop.ClosedLoop`: the entry point.

:func:`simulate` checks its arguments (:mod:`torchdnn.sim.checks`), builds the initial
state and hands the run to one driver:

* fixed-step explicit Runge–Kutta (``euler``, ``heun``, ``rk4``): :mod:`torchdnn.sim.fixed`,
  stepping eagerly, traced (the default) or compiled (:mod:`torchdnn.sim.steppers`,
  :mod:`torchdnn.sim.tracing`);
* any :mod:`torchdiffeq` method (``"dopri5"``, ``"bosh3"``, ...):
  :mod:`torchdnn.sim.adaptive`, one solve over the whole record grid;
* ``"bdf"``, ``"radau"``, ``"lsoda"``: scipy's stiff solvers, :mod:`torchdnn.sim.stiff`.

The drivers share one :class:`~torchdnn.sim.recording.Run` (recording, progress, Ctrl-C,
divergence reports) and start with the shape probe (:mod:`torchdnn.sim.probe`).
"""

from __future__ import annotations

import sys
from collections.abc import Mapping

import torch
from torch import Tensor

from torchdnn.sim import guards
from torchdnn.sim.adaptive import simulate_adaptive
from torchdnn.sim.batching import infer_batch
from torchdnn.sim.checks import check_arguments, initial_state
from torchdnn.sim.fixed import simulate_fixed
from torchdnn.sim.history import InitialHistory
from torchdnn.sim.loop import ClosedLoop
from torchdnn.sim.recording import Run
from torchdnn.sim.stiff import simulate_stiff
from torchdnn.sim.trajectory import Trajectory

#: runs of at least this many steps check the thread count against the free cores
LONG_RUN_STEPS = 10_000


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
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
    convert: bool = False,
    rtol: float = 1e-7,
    atol: float = 1e-9,
    options: Mapping[str, object] | None = None,
) -> Trajectory:
    """Integrate ``loop`` over ``t_span`` (s) and record every ``record_every`` steps.

    ``dt`` is the step (fixed-step methods) or the record spacing divided by
    ``record_every`` (adaptive methods), s. ``batch`` is the number of scenarios B:
    default ``x0``'s, else the one the batched ``overrides`` (``(B, *shape)``) share,
    else 1; values that disagree are refused naming them. ``x0`` is a flat initial state
    ``(B, N)``, otherwise it is built from the components and ``overrides``.
    ``initial_history`` gives delayed state signals before ``t0`` (default: constant);
    ``interpolation`` (``"cubic"`` or ``"linear"``) is how the history buffer
    interpolates between steps.
    ``compile``: ``"trace"`` (default: a TorchScript trace of one step, made for this
    run; a loop it cannot reproduce steps eagerly with a warning naming the component,
    :mod:`torchdnn.sim.steppers`), ``False`` (eager), ``True`` (:func:`torch.compile`
    the chunks; the compiled code is cached on the loop for later runs, and inductor
    keeps its kernels in its on-disk cache across processes) or ``"auto"`` (traced,
    compiled only when the measured speed projects more than
    ``AUTO_COMPILE_BREAK_EVEN_S`` for the rest of the run; a compilation failure then
    falls back with a warning), or an object with ``make_stepper(eager, hdata, x, size,
    timings)`` returning the fixed-step run's own :class:`~torchdnn.sim.steppers.Stepper`
    (or ``None``: traced), e.g. :class:`torchdnn.control.backstepping_fused.FusedStep`.
    ``Trajectory.timings`` has ``traced`` (1.0 / 0.0) and
    ``trace_s``.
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
    sides. ``dtype`` / ``device`` (default None): the loop's own, the one all its
    floating parameters and buffers share (float64 on the cpu for a loop without any);
    a loop that disagrees with itself or with a given ``dtype``/``device`` is refused
    with a message naming each component and how to convert it, unless ``convert=True``,
    which moves the loop's parameters and buffers in place (:meth:`torch.nn.Module.to`);
    the loop is never changed otherwise (:mod:`torchdnn.sim.placement`). Every argument
    is checked first; a bad one raises a ``ValueError`` naming it.
    """
    spec, overrides = check_arguments(
        loop, t_span, dt, method=method, batch=batch, x0=x0, overrides=overrides,
        record_every=record_every, compile=compile, max_abs=max_abs,
        on_divergence=on_divergence, interpolation=interpolation, dtype=dtype,
        device=device, rtol=rtol, atol=atol, options=options, convert=convert)
    batch = infer_batch(loop, batch, x0, overrides)
    # the components' step checks and the memory estimate, before allocating
    guards.preflight(loop, spec.dt, spec.method, batch, x0, spec.n_steps, spec.record_every,
                     spec.dtype, spec.device)
    x = initial_state(loop, spec, batch, x0, overrides)
    if spec.n_steps >= LONG_RUN_STEPS:
        from torchdnn.threads import oversubscription_warning

        oversubscription_warning(f"simulate ({spec.n_steps} steps)")
    if progress is None:
        progress = sys.stderr.isatty()
    run = Run(loop, spec.t0, spec.dt, spec.n_steps, bool(progress), spec.max_abs)
    # default inputs (an unwired weight is the module's parameter, cast to the run's dtype)
    # are made afresh for each run, so weights loaded between runs are seen
    loop._defaults_cache.clear()
    return drive(run, x, spec, initial_history)


def drive(run: Run, x: Tensor, spec, initial_history: InitialHistory | None) -> Trajectory:
    """Hand the checked run to its driver (fixed-step, stiff or adaptive)."""
    if spec.kind == "fixed":
        return simulate_fixed(run, x, spec.method, spec.record_every, spec.compile,
                              spec.on_divergence, initial_history, spec.interpolation)
    if spec.kind == "stiff":
        return simulate_stiff(run, x, spec.method, spec.record_every, spec.on_divergence,
                              spec.rtol, spec.atol, spec.options)
    return simulate_adaptive(run, x, spec.method, spec.record_every, spec.on_divergence,
                             spec.rtol, spec.atol, spec.options)
