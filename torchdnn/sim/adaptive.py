"""The adaptive driver: one :mod:`torchdiffeq` solve (``dopri5``, ``bosh3``, ...) over
the whole record grid, the solver advanced from record time to record time (its step size
and error control carry over), so it costs the same right-hand-side calls as one
``torchdiffeq.odeint`` call on that grid."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchdnn.sim import guards
from torchdnn.sim.loop import ClosedLoop
from torchdnn.sim.probe import probe_signals
from torchdnn.sim.recording import Run, first_bad


class _CountingRHS:
    """``loop.rhs`` counting its calls and moving ``progress`` (a
    :class:`SimTimeProgress`) to the simulated time of each call."""

    def __init__(self, loop: ClosedLoop):
        self.loop, self.calls, self.progress = loop, 0, None
        self.budget: guards.AdaptiveBudget | None = None

    def __call__(self, t: Tensor, x: Tensor) -> Tensor:
        self.calls += 1
        if self.budget is not None:  # stops a solve that would never end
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


def simulate_adaptive(run: Run, x, method, record_every, on_divergence, rtol, atol,
                       options=None):
    """One solve over the record grid: the solver advances from record time to record
    time (``_advance``), so its step size and error control carry over; solvers without
    that entry point (fixed-grid torchdiffeq methods, scipy) integrate the grid in one
    ``integrate`` call."""
    loop, n_steps = run.loop, run.n_steps
    rec_steps = list(range(0, n_steps, record_every)) + [n_steps]
    grid = torch.tensor([run.time_of(s) for s in rec_steps], dtype=x.dtype, device=x.device)
    func = _CountingRHS(loop)
    # options["max_rhs_calls"] is the budget of the solve, not a solver option
    options, func.budget = guards.adaptive_budget(method, run.t0, float(grid[-1]), options)
    run.timings.pop("compiled", None)
    run.sim_time = True

    def body(run: Run, bar) -> Tensor:
        x = run.x
        func.progress = bar
        outs = probe_signals(loop, grid[0], x)
        run.rec.add(run.t0, x, outs)
        solver, g = _adaptive_solver(method, func, x, grid, rtol, atol, options)
        stepwise = hasattr(solver, "_advance") and hasattr(solver, "_before_integrate")
        if stepwise:
            advance = _guarded(solver._advance)
            _guarded(solver._before_integrate)(g)
        else:
            sol = _guarded(solver.integrate)(g)
            advance = iter(sol[1:]).__next__ if sol is not None else None
        assert func.budget is not None  # set above by guards.adaptive_budget
        for k in range(1, len(rec_steps)):
            x_new = advance(g[k]) if stepwise else (advance() if advance else None)
            message = ""
            if x_new is None and func.budget.exceeded:  # the budget stopped it
                raise run.diverged(func.budget.exceeded, time=run.time_of(rec_steps[k - 1]),
                                   col=0, sample=0, value=math.nan, x_last=x)
            if x_new is None:  # the solver gave up (underflow in dt, too many steps)
                x_new, message = torch.full_like(x, float("nan")), _guarded.last
            bad = first_bad(x_new, run.max_abs)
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
