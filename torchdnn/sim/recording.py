"""What the fixed-step, adaptive and stiff drivers share: recording the signals
(:class:`Recorder`), the progress bar, the timings, Ctrl-C and the divergence report
(:class:`Run`), and the tests for a bad state."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping

import torch
from torch import Tensor

from torchdnn.sim import guards
from torchdnn.sim.clock import GridClock
from torchdnn.sim.loop import ClosedLoop
from torchdnn.sim.progress import SimTimeProgress, step_bar
from torchdnn.sim.trajectory import SimulationDiverged, Trajectory


class Recorder:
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
        if batch != 1:  # shared signals (1, m) -> (B, m)
            outs = {k: v.expand(batch, *v.shape[1:]) if v.dim() and v.shape[0] == 1 else v
                    for k, v in outs.items()}
        if alive is not None and not bool(alive.all()):
            x = mask_rows(x, alive)
            outs = {k: mask_rows(v, alive) if v.dim() and v.shape[0] == alive.shape[0] else v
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


class Run:
    """What the fixed-step and the adaptive drivers share: the recorder, the progress
    bar, the timings, Ctrl-C handling and the divergence report."""

    # set by the fixed-step driver with on_divergence="freeze": (B,) times and flags
    diverged_at: Tensor
    alive: Tensor

    def __init__(self, loop: ClosedLoop, t0: float, dt: float, n_steps: int,
                 progress: bool, max_abs: float):
        self.loop, self.t0, self.dt, self.n_steps = loop, t0, dt, n_steps
        self.clock = GridClock(t0, dt)
        self.max_abs = max_abs
        self.rec = Recorder(loop)
        self.timings: dict[str, float] = {"compile_s": 0.0, "compiled": 0.0}
        self.progress = progress
        self.step = 0
        self.sim_time = False  # the adaptive/stiff drivers: progress in simulated time

    def time_of(self, step: int) -> float:
        """The time of grid point ``step`` (s), from the run's :class:`GridClock`."""
        return self.clock.time(step)

    def drive(self, body: Callable[[Run, object], Tensor], x: Tensor,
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

    def _drive(self, body: Callable[[Run, object], Tensor], x: Tensor) -> Trajectory:
        bar = SimTimeProgress(self.t0, self.time_of(self.n_steps), self.progress) \
            if self.sim_time else progress_bar(self.n_steps, self.progress)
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
        except SimulationDiverged:
            raise
        except Exception as exc:  # a component raised inside a step: keep what was recorded
            guards.keep_partial(exc, self.rec.result(
                self.x, "failed", f"{type(exc).__name__} at t = "
                f"{self.time_of(self.step):.6g} s: {exc}", self.timings))
            raise
        finally:
            bar.close()
        self.timings["run_s"] = (time.perf_counter() - start - self.timings["compile_s"])
        # inside run_experiment an interrupted run raises SimulationInterrupted
        return guards.run_finished(self.rec.result(self.x, status, message, self.timings))

    def diverged(self, msg: str, *, time: float, col: int, sample: int, value: float,
                 x_last: Tensor) -> SimulationDiverged:
        comp, var, idx = self.loop.locate(col)
        msg = msg.replace("{where}", f"{comp}.{var}{list(idx) if idx else ''}")
        traj = self.rec.result(x_last, "diverged", msg, self.timings)
        return SimulationDiverged(msg, time=time, component=comp, variable=var, index=idx,
                                  sample=sample, value=value, trajectory=traj)


def mask_rows(v: Tensor, alive: Tensor) -> Tensor:
    keep = alive.reshape(-1, *([1] * (v.dim() - 1)))
    return torch.where(keep, v, torch.full_like(v, float("nan")))


def bad_rows(x: Tensor, max_abs: float) -> Tensor:
    """(B,) whether a sample's state is non-finite or exceeds ``max_abs``."""
    return (~torch.isfinite(x) | (x.abs() > max_abs)).any(-1)


def all_good(x: Tensor, max_abs: float) -> bool:
    """One reduction: ``max |x|`` is NaN (propagated) or above the bound for a bad state."""
    return x.numel() == 0 or bool(x.abs().max() <= max_abs)


def first_bad(x: Tensor, max_abs: float) -> tuple[int, int] | None:
    if all_good(x, max_abs):
        return None
    bad = ~torch.isfinite(x) | (x.abs() > max_abs)
    sample, col = (int(i) for i in torch.nonzero(bad)[0])
    return sample, col


def progress_bar(total: int, enabled: bool):
    """tqdm bar shown after 1 s, only on a terminal (:func:`torchdnn.sim.progress.step_bar`)."""
    return step_bar(total, enabled)
