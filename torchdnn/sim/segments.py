"""Runs made of segments: trajectories joined in time.

A long run integrated piece by piece (each segment continuing from the last state of the
one before, e.g. to keep the part before a failure, see ``experiments/column_run.py``)
is one :class:`~torchdnn.sim.Trajectory` again with :func:`concat`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from torchdnn.sim import Trajectory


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


__all__ = ["concat"]
