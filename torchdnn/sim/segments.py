"""Runs made of segments: trajectories joined in time.

A long run integrated piece by piece, each segment continuing from the last state of the
one before (:func:`simulate_segments`; e.g. to keep what was computed before a failure of
a stiff solver, as the distillation column experiments do), is one
:class:`~torchdnn.sim.Trajectory` again with :func:`concat`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

from torchdnn.sim import ClosedLoop, SimulationDiverged, Trajectory, simulate


def _additive(key: str) -> bool:
    """Timings that add up over segments: durations (``*_s``) and ``rhs_calls``."""
    return key.endswith("_s") or key == "rhs_calls"


def concat(parts: Sequence[Trajectory], *, rtol: float = 1e-9) -> Trajectory:
    """Trajectories of consecutive segments joined into one.

    Each part after the first must start at the time the previous one ended (its first
    record, that shared instant, is dropped; within ``rtol`` relative to the time) and
    record the same signals with the same batch size. The result has the times ``(T,)``
    and signals ``(T, B, ...)`` in order, the last part's ``final`` state, ``status``,
    ``message``, ``diverged_at`` and loop; its ``timings`` add the durations (``*_s``) and
    ``rhs_calls`` of the parts and take the other entries (flags) from the last part."""
    if not parts:
        raise ValueError("parts: expected at least one trajectory")
    first = parts[0]
    names = set(first.signals)
    for k, (a, b) in enumerate(zip(parts[:-1], parts[1:], strict=True), start=1):
        if set(b.signals) != names:
            raise ValueError(f"parts[{k}]: signals {sorted(b.signals)} differ from parts[0]'s "
                             f"{sorted(names)}")
        end, start = float(a.t[-1]), float(b.t[0])
        if not math.isclose(end, start, rel_tol=rtol, abs_tol=rtol):
            raise ValueError(f"parts[{k}]: starts at t = {start:g} s, but parts[{k - 1}] ends "
                             f"at t = {end:g} s; expected consecutive segments")
        if b.final.shape[0] != first.final.shape[0]:
            raise ValueError(f"parts[{k}]: batch {b.final.shape[0]}, parts[0]'s "
                             f"{first.final.shape[0]}")
    t = torch.cat([first.t] + [p.t[1:] for p in parts[1:]])
    signals = {k: torch.cat([first.signals[k]] + [p.signals[k][1:] for p in parts[1:]])
               for k in first.signals}
    last = parts[-1]
    timings = dict(last.timings)
    for key in {k for p in parts for k in p.timings if _additive(k)}:
        timings[key] = sum(float(p.timings.get(key, 0.0)) for p in parts)
    return Trajectory(t=t, signals=signals, final=last.final, loop=last.loop,
                      status=last.status, message=last.message, timings=timings,
                      diverged_at=last.diverged_at)


def simulate_segments(loop: ClosedLoop, t_span: tuple[float, float], dt: float, *,
                      segment: float, stop: tuple[type[BaseException], ...] = (),
                      x0: Tensor | None = None,
                      overrides: Mapping[str, Tensor | float] | None = None,
                      **kwargs) -> tuple[Trajectory | None, str, str]:
    """:func:`~torchdnn.sim.simulate` over ``t_span`` (s) in pieces of at most ``segment``
    s, each started from the last state of the one before (time stays absolute, so
    schedules see the same times as in one run), joined by :func:`concat`. ``x0`` /
    ``overrides`` set the first piece's initial state; ``kwargs`` go to every piece
    (``method``, ``rtol``, ``dtype``, ...; not ``on_divergence``: a failure must raise to
    be seen). A :class:`~torchdnn.sim.SimulationDiverged` (its partial trajectory kept)
    or an exception of a type in ``stop`` ends the run there. Returns ``(trajectory,
    status, message)``: status ``"ok"``, or ``"diverged"`` with the error's message and
    the pieces before it (``None`` when nothing was computed)."""
    if not segment > 0:
        raise ValueError(f"segment: expected > 0 s, got {segment}")
    if "on_divergence" in kwargs:
        raise ValueError("on_divergence: not an option of simulate_segments (a failure "
                         "ends the run and keeps the segments before it)")
    t0, t_end = float(t_span[0]), float(t_span[1])
    parts: list[Trajectory] = []
    status, message = "ok", ""
    while t0 < t_end - 1e-9:
        t1 = min(t_end, t0 + segment)
        try:
            tr = simulate(loop, (t0, t1), dt, x0=x0,
                          overrides=overrides if x0 is None else None, **kwargs)
        except stop as err:
            status, message = "diverged", str(err)
            break
        except SimulationDiverged as err:
            parts.append(err.trajectory)
            status, message = "diverged", str(err)
            break
        parts.append(tr)
        x0, t0 = tr.final, t1
    return (concat(parts) if parts else None), status, message


__all__ = ["concat", "simulate_segments"]
