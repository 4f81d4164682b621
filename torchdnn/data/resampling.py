"""Resampling of measured records onto a uniform grid (used by the importers)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from torchdnn.data.record_checks import RecordError, missing_cells

if TYPE_CHECKING:
    from torchdnn.data.importer import Run

#: ``--states-resampling`` / ``--inputs-resampling`` choices
RESAMPLING = ("linear", "zoh")
#: steps within this relative tolerance of their median count as uniform
UNIFORM_RTOL = 1e-6


def fill_linear(t: np.ndarray, v: np.ndarray) -> np.ndarray:
    """NaNs of ``v`` (T,) linearly interpolated in ``t`` (held at the ends)."""
    ok = ~np.isnan(v)
    if ok.all():
        return v
    return np.interp(t, t[ok], v[ok])


def resample(t: np.ndarray, v: np.ndarray, grid: np.ndarray, how: str) -> np.ndarray:
    """``v`` (T,) sampled at ``t`` onto ``grid``: ``linear`` or zero-order hold (``zoh``:
    the last value at or before each grid time)."""
    if how == "linear":
        return np.interp(grid, t, v)
    k = np.searchsorted(t, grid + 1e-9 * (t[-1] - t[0] + 1.0), side="right") - 1
    return v[np.clip(k, 0, len(t) - 1)]


def sampling_period(runs: Sequence[Run]) -> tuple[float, bool]:
    """Median step over all runs, and whether every step equals it (uniform)."""
    steps = np.concatenate([np.diff(r.t) for r in runs])
    if steps.size == 0:
        raise RecordError(f"{runs[0].name}: a single sample; a run needs several")
    T = float(np.median(steps))
    return T, bool(np.all(np.abs(steps - T) <= UNIFORM_RTOL * T))


def fill_missing(runs: Sequence[Run], columns: Sequence[str], fill: str | None
                 ) -> dict[str, Any]:
    """Refuse missing (NaN) cells of ``columns`` (``fill=None``) or interpolate them in time
    (``fill="linear"``) into each run's ``values``; returns :func:`missing_cells`."""
    missing = missing_cells(runs, columns)
    if missing and fill is None:
        total = sum(v["count"] for v in missing.values())
        parts = "; ".join(f"{k}: {v['count']} (first at {v['first']})"
                          for k, v in missing.items())
        raise RecordError(f"{total} missing (NaN) cells: {parts}; refused: clean them or "
                          "pass --fill linear to interpolate them in time")
    for r in runs:
        for c in columns:
            v = r.table.cells[c][r.rows]
            if np.isnan(v).all():
                raise RecordError(f"{r.table.path}: column {c!r} has no value in "
                                  f"{r.name}; nothing to fill from")
            r.values[c] = fill_linear(r.t, v)
    return missing
