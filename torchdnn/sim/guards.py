"""Guards of :func:`torchdnn.sim.simulate`: what refuses a run before any work,
or stops one that would never end.

* :func:`preflight`: every component's step check (the one hook
  :meth:`~torchdnn.sim.component.Component.step_check`) and the memory estimate of the
  run (state, Runge-Kutta stages, history buffer and recorded states) against the
  memory available, both before the initial state is allocated.
* :class:`AdaptiveBudget`: the adaptive (torchdiffeq) driver counts right-hand sides and
  stops a solve whose projected cost over the horizon exceeds ``max_rhs_calls`` (e.g.
  dopri5 chattering on an exact Coulomb friction: steps of ~1e-10 s).
* :func:`stop_on_interrupt` / :func:`run_finished`: inside the context (what
  :func:`~torchdnn.runner.base.run_experiment` and sweeps open) an interrupted
  simulate raises :class:`SimulationInterrupted` carrying the partial trajectory, so the
  first Ctrl-C stops an experiment that runs several simulations. Outside it (direct
  library use) simulate keeps returning the partial trajectory with
  ``status="interrupted"``.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from contextvars import ContextVar
from typing import TYPE_CHECKING, Any

import torch

from torchdnn.sim.integrators import TABLEAUX

if TYPE_CHECKING:
    from torchdnn.sim.loop import ClosedLoop
    from torchdnn.sim.trajectory import Trajectory


# ---------------------------------------------------------------------- step checks
class UnstableStepError(ValueError):
    """A component refuses the integration step (its own stability check)."""


def check_steps(loop: ClosedLoop, dt: float, method: str) -> None:
    """Ask every component for :meth:`Component.step_check`; the first refusal raises
    :class:`UnstableStepError` naming the component, ``dt`` and the component's reason
    (which names its limit)."""
    for name, comp in loop.blocks.items():
        why = comp.step_check(dt, method)
        if why:
            raise UnstableStepError(f"dt={dt:g} s, method={method!r}: component {name!r} "
                                    f"refuses the step: {why}")


# ---------------------------------------------------------------------- memory
#: fraction of the available memory a run may plan to use
MEMORY_FRACTION = 0.8


def available_memory(device: torch.device) -> int | None:
    """Bytes available on ``device``: ``MemAvailable`` of ``/proc/meminfo`` for the CPU
    (else ``os.sysconf`` free pages), :func:`torch.cuda.mem_get_info` for CUDA; None
    when unknown."""
    if device.type == "cuda":
        try:
            return int(torch.cuda.mem_get_info(device)[0])
        except (RuntimeError, AssertionError):
            return None
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def run_bytes(loop: ClosedLoop, batch: int, n_steps: int, record_every: int, dt: float,
              itemsize: int, stages: int) -> int:
    """Lower bound (bytes) of what a run holds: the state ``(B, N)`` with ``stages``
    Runge-Kutta stages and a few temporaries, the history buffer of a delayed loop
    (``max_delay / dt`` steps) and the recorded states (one ``(B, N)`` per record; the
    recorded outputs come on top)."""
    n = max(loop.state_dim, 1)
    records = n_steps // record_every + 2
    history = int(math.ceil(loop.max_delay / dt)) + 4 if loop.history_slots else 0
    return itemsize * batch * n * (records + stages + 4 + history)


class RunTooLarge(MemoryError, ValueError):
    """The run would not fit in memory (a ``ValueError`` too: a refused argument)."""


def check_memory(loop: ClosedLoop, batch: int, n_steps: int, record_every: int, dt: float,
                 dtype: torch.dtype, device: torch.device, stages: int = 6) -> None:
    """Refuse (:class:`RunTooLarge`) a run whose :func:`run_bytes` exceed
    :data:`MEMORY_FRACTION` of :func:`available_memory`, with both numbers."""
    itemsize = torch.empty((), dtype=dtype).element_size()
    need = run_bytes(loop, batch, n_steps, record_every, dt, itemsize, stages)
    have = available_memory(device)
    if have is not None and need > MEMORY_FRACTION * have:
        raise RunTooLarge(
            f"batch={batch}: the run needs at least {_gib(need)} (its state of {batch} x "
            f"{loop.state_dim} values of {itemsize} bytes, kept for "
            f"{n_steps // record_every + 2} records, the stages and the history) but "
            f"{_gib(have)} are available on {device}; reduce batch or the horizon, or "
            "record less often (record_every)")


def _gib(n: float) -> str:
    return f"{n / 2**30:.3g} GiB"


def preflight(loop: ClosedLoop, dt: float, method: str, batch: int | None, x0: Any,
              n_steps: int, record_every: int, dtype: torch.dtype,
              device: torch.device) -> None:
    """Before any allocation: the components' step checks, then the memory estimate."""
    check_steps(loop, dt, method)
    if x0 is not None and getattr(x0, "shape", None) is not None and len(x0.shape) == 2:
        batch = int(x0.shape[0])
    stages = len(TABLEAUX[method][1]) if method in TABLEAUX else 7
    check_memory(loop, 1 if batch is None else int(batch), n_steps, record_every, dt, dtype,
                 device, stages)


# ---------------------------------------------------------------------- adaptive budget
#: default budget of right-hand-side calls of one adaptive solve
MAX_RHS_CALLS = 1_000_000
#: the projection over the horizon starts after this many calls
PROJECT_AFTER = 2_000


class StepBudgetExceeded(AssertionError):
    """The adaptive solver's projected cost exceeds its budget. An ``AssertionError``,
    as torchdiffeq's own "underflow in dt" / "max_num_steps exceeded", so the driver's
    guard reports it the same way (a stop that keeps what was recorded)."""


class AdaptiveBudget:
    """Counts the right-hand sides of one adaptive solve over ``[t0, t1]`` (s) and
    raises :class:`StepBudgetExceeded` once ``calls > max_rhs_calls``, or once, after
    :data:`PROJECT_AFTER` calls, the calls so far times ``(t1 - t0) / (t - t0)`` (the
    projected total at the rate so far) exceed it; ``exceeded`` then holds the message."""

    def __init__(self, method: str, t0: float, t1: float, max_rhs_calls: int = MAX_RHS_CALLS):
        self.method, self.t0, self.t1 = method, t0, t1
        self.max_calls = max_rhs_calls
        self.calls, self.t_max = 0, t0
        self.exceeded = ""  # the message, once the budget stopped the solve

    def charge(self, t: float) -> None:
        self.calls += 1
        self.t_max = max(self.t_max, t)
        if self.calls < PROJECT_AFTER or self.calls % 100:
            return
        done = self.t_max - self.t0
        projected = math.inf if done <= 0 else self.calls * (self.t1 - self.t0) / done
        if self.calls > self.max_calls or projected > self.max_calls:
            per_call = done / self.calls
            self.exceeded = (
                f"adaptive solver {self.method!r} took {self.calls} right-hand sides to "
                f"reach t = {self.t_max:.6g} s (step size ~{per_call:.3g} s per call; the "
                f"horizon to {self.t1:g} s would need ~{projected:.3g} > max_rhs_calls="
                f"{self.max_calls}); use a fixed-step method (euler, heun, rk4), smooth the "
                "discontinuity (e.g. friction='tanh') or raise options['max_rhs_calls']")
            raise StepBudgetExceeded(self.exceeded)


def adaptive_budget(method: str, t0: float, t1: float,
                    options: Mapping[str, Any] | None) -> tuple[dict | None, AdaptiveBudget]:
    """Split our ``options["max_rhs_calls"]`` (int >= 1) from the solver's options."""
    if options is None:
        return None, AdaptiveBudget(method, t0, t1)
    opts = dict(options)
    limit = opts.pop("max_rhs_calls", MAX_RHS_CALLS)
    if isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
        raise ValueError(f"options['max_rhs_calls']: expected an int >= 1, got {limit!r}")
    return opts, AdaptiveBudget(method, t0, t1, limit)


# ---------------------------------------------------------------------- interrupts
class SimulationInterrupted(KeyboardInterrupt):
    """Ctrl-C inside :func:`stop_on_interrupt`: ``trajectory`` is the interrupted run's
    partial trajectory, ``run_index`` its number (1 = the first simulate in the
    context), ``message`` where it stopped."""

    def __init__(self, trajectory: Trajectory, run_index: int):
        self.trajectory, self.run_index = trajectory, run_index
        self.message = f"{trajectory.message} (simulation {run_index} of the run)"
        super().__init__(self.message)


_STOP: ContextVar[dict | None] = ContextVar("torchdnn_stop_on_interrupt", default=None)


@contextmanager
def stop_on_interrupt() -> Iterator[dict]:
    """Within: an interrupted simulate raises :class:`SimulationInterrupted`. Yields the
    context's record: ``runs`` (simulations finished or interrupted so far) and ``last``
    (the last finished run's Trajectory, or None), what a caller can still save when
    Ctrl-C lands outside every simulation (e.g. while plotting)."""
    state: dict = {"runs": 0, "last": None}
    token = _STOP.set(state)
    try:
        yield state
    finally:
        _STOP.reset(token)


def run_finished(traj: Trajectory) -> Trajectory:
    """Called by simulate's shared driver at the end of every run: returns ``traj``, or
    raises :class:`SimulationInterrupted` for an interrupted one inside
    :func:`stop_on_interrupt`."""
    state = _STOP.get()
    if state is None:
        return traj
    state["runs"] += 1
    if traj.status == "interrupted":
        raise SimulationInterrupted(traj, state["runs"])
    state["last"] = traj
    return traj


def partial_arrays(traj: Trajectory) -> dict[str, torch.Tensor]:
    """``t`` and every recorded signal of an interrupted run (by its loop name,
    ``"plant.x"``, (T, ...) for one sample, (T, B, ...) for a batch): what
    ``trajectory.npz`` holds when the experiment could not finish."""
    out = {"t": traj.t}
    for name, v in traj.signals.items():
        out[name] = v[:, 0] if v.dim() >= 2 and v.shape[1] == 1 else v
    return out


def keep_partial(exc: BaseException, trajectory: Any) -> None:
    """Attach to ``exc`` (raised by a component inside a step, then re-raised unchanged)
    the trajectory recorded up to that step: ``exc.partial_trajectory`` with status
    ``"failed"``, as :class:`SimulationDiverged` carries its ``trajectory``; a note on
    the exception says so. Exceptions that take no attributes are left as they are."""
    try:
        exc.partial_trajectory = trajectory  # type: ignore[attr-defined]
    except AttributeError:
        return
    n = int(trajectory.t.shape[0])
    upto = f"up to t = {float(trajectory.t[-1]):.6g} s" if n else "(none recorded)"
    if sys.version_info >= (3, 11):  # BaseException.add_note is new in Python 3.11
        exc.add_note(f"simulate: the {n} recorded sample(s) {upto} are kept in this "
                     "exception's partial_trajectory")
