"""Checks of measured records made before an import computes anything: the files given,
infinite cells, the size of a resampling grid, and runs of very unequal length.
Used by :mod:`torchdnn.data.importer`; each error names the file, row and column."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from torchdnn.data.generate import SPLITS, DatasetError

if TYPE_CHECKING:
    from torchdnn.data.importer import Run


#: ``--fill`` choices: refuse missing cells, or interpolate them in time
FILLS = (None, "linear")


class RecordError(DatasetError):
    """A measured record cannot be imported (the message names file, row and column)."""


def check_files(files: Sequence[str | Path], labels: Sequence[str] | None = None) -> None:
    """Each FILE an existing file (not a folder), given once; ``labels`` (one per file,
    e.g. ``--val``) start the messages."""
    seen: dict[Path, str] = {}
    for k, f in enumerate(files):
        path = Path(f)
        named = f"{labels[k]} {path}" if labels else str(path)
        if path.is_dir():
            raise RecordError(f"{named}: is a folder; FILE must be a CSV or .npz file (give "
                              "the files inside it)")
        if not path.is_file():
            raise RecordError(f"{named}: no such file")
        key = path.resolve()
        if key in seen:
            raise RecordError(f"{named}: given twice (also as {seen[key]}); each run would "
                              "land in several splits")
        seen[key] = str(f)


def check_inputs_outside(files: Sequence[str | Path], out: Path) -> None:
    """No input file inside ``out`` (before ``--force`` could replace an input by the
    dataset read from it)."""
    from torchdnn.io import inside

    for f in files:
        if inside(f, out):
            raise RecordError(f"{f}: input file inside --out {str(out)!r}; the import "
                              "would replace its own input, choose another --out")


def check_options(fill: str | None, resampling: Mapping[str, str], period: float | None,
                  window: int) -> None:
    """``--fill``, the ``--*-resampling`` choices (option -> value), ``--period`` and
    ``--window`` of an import."""
    from torchdnn.data.resampling import RESAMPLING

    if fill not in FILLS:
        raise RecordError(f"--fill: expected linear (or none to refuse NaNs), got {fill!r}")
    for what, how in resampling.items():
        if how not in RESAMPLING:
            raise RecordError(f"{what}: expected linear or zoh, got {how!r}")
    if period is not None and (not math.isfinite(period) or period <= 0):
        raise RecordError(f"--period: expected a time step > 0 s, got {period!r}")
    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise RecordError(f"--window: expected an integer >= 1 samples, got {window!r}")


def check_finite(runs: Sequence[Run], columns: Sequence[str]) -> None:
    """Refuse infinite cells (``inf``, ``Infinity``, ``1e400``) with file, row and column;
    NaN is a missing cell (:func:`missing_cells`)."""
    for run in runs:
        tab = run.table
        for c in columns:
            v = tab.cells[c][run.rows]
            k = np.flatnonzero(np.isinf(v))
            if k.size:
                raise RecordError(f"{tab.path}: {tab.where(run.rows[k[0]])}, column {c!r}: "
                                  f"infinite value {float(v[k[0]])} ({k.size} such cell(s) in "
                                  f"{run.name}); data must be finite")


def estimate_grid(runs: Sequence[Run], T: float, n_cols: int) -> None:
    """Refuse (before allocating) a resampling grid that cannot fit in memory."""
    from torchdnn.limits import TooLargeError, check_allocation

    samples = sum(math.floor(r.t[-1] / T) + 1 for r in runs)
    # per sample and column: the grid, the resampled values, the stacked segments,
    # the split arrays (x, y) and their compressed copy: about 6 float64
    try:
        check_allocation(f"--period {T:g}", 6 * 8 * samples * (n_cols + 1),
                         hint=f"{samples:.3g} samples on the grid; give a larger --period")
    except TooLargeError as exc:
        raise RecordError(str(exc)) from None


class UnequalRunsWarning(UserWarning):
    """Runs of very unequal length: the splits' shares of the data differ from --split."""


def warn_unequal_shares(arrays, n_runs: dict[str, int], lengths) -> None:
    """Warn when runs cut into segments of the shortest run's length give splits whose
    shares of the segments are far (> 0.2 absolute) from their shares of the runs."""
    import warnings

    counts = [int(arrays[sp]["x"].shape[0]) for sp in SPLITS]
    total = sum(counts)
    asked = {sp: n_runs[sp] / sum(n_runs.values()) for sp in SPLITS}
    shares = {sp: c / total for sp, c in zip(SPLITS, counts, strict=True)} if total else {}
    off = [sp for sp in shares if abs(shares[sp] - asked[sp]) > 0.2]
    if off:
        got = ", ".join(f"{sp} {100 * shares[sp]:.0f} %" for sp in SPLITS)
        want = ", ".join(f"{sp} {100 * asked[sp]:.0f} %" for sp in SPLITS)
        warnings.warn(UnequalRunsWarning(
            f"runs of very unequal length ({min(lengths)} to {max(lengths)} samples, cut into "
            f"segments of {min(lengths)}): the splits hold {got} of the data but {want} "
            f"of the runs; drop or cut the long runs, or choose the split by --run labels"),
            stacklevel=3)


def missing_cells(runs: Sequence[Run], columns: Sequence[str]) -> dict[str, Any]:
    """NaN count per ``file: column`` and the first one's place."""
    found: dict[str, Any] = {}
    for run in runs:
        tab = run.table
        for c in columns:
            v = tab.cells[c][run.rows]
            k = np.flatnonzero(np.isnan(v))
            if k.size:
                key = f"{tab.path.name}: {c}"
                if key not in found:
                    found[key] = {"count": 0, "first": f"{tab.path}: {tab.where(run.rows[k[0]])}"}
                found[key]["count"] += int(k.size)
    return found
