"""Import measured records (CSV or npz) of any plant into the library's dataset format.

``torchdnn dataset import FILE [FILE ...] --time COL --states COLS --inputs COLS
[--outputs COLS] [--run COL] --out DIR`` (:func:`import_records`) reads

* CSV files with a header row, comma- or semicolon-separated (the header decides; with
  semicolons a decimal comma ``1,5`` is accepted), empty / ``nan`` / ``NA`` / ``null``
  cells are missing values;
* npz files with one 1-D array per column (the array names are the column names);

one run per file, or several per file told apart by a ``--run`` column (any labels). Time
is in seconds, relative to each run's first sample. The output is the folder layout of
:mod:`torchdnn.data.generate` (``train/val/test.npz`` with ``t`` (T,), ``x`` (N, T, n)
the state columns, ``y`` (N, T, p) the output columns (the states when ``--outputs`` is
not given), ``u`` (N, T, m), ``x0`` (N, n); ``manifest.json`` with sha256 per file) and
loads with :func:`~torchdnn.data.generate.load_dataset`.

Choices (ours; the user's records have no recipe):

* Sampling. The period is the median time step over all runs (``period`` overrides it).
  Runs whose steps all equal it (to 1e-6 relative) are kept sample for sample; otherwise
  every run is resampled onto ``0, T, 2T, ...`` up to its last time: states and outputs by
  linear interpolation, inputs by zero-order hold (the value last applied, as a
  sample-and-hold actuator does); both configurable (``linear`` or ``zoh``).
* Missing cells (NaN) are counted and refused, or with ``fill="linear"`` interpolated in
  time from the neighbouring samples of the same run and column (held at the ends).
* Equal lengths. The format stores all runs on one time grid, so every run is cut into
  consecutive segments of the shortest run's length (the remainder is dropped and
  reported); the segments of one run stay in the same split.
* Split by run (never inside a run): the runs are shuffled with ``seed`` and dealt
  ``round(fraction * runs)`` to val and test (at least one each), the rest to train.
* Partial measurement (``--outputs`` a subset of the state columns, p < n): the manifest
  records the selection matrix ``C`` (p, n) of ``y = C x`` for the partial-observation
  training path.

Every error names the file, and where it applies the row (data row, 1 = first after the
header), the file line and the column. The destination is checked before anything is
read; files are written into a hidden staging folder and moved into place manifest last,
so an error leaves nothing that loads (a folder this call created is removed).
"""

from __future__ import annotations

import csv
import math
import re
import shutil
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from torchdnn.data.generate import (
    FORMAT_VERSION,
    SPLITS,
    npz_bytes,
    publish_staged,
    sha256,
)
from torchdnn.data.record_checks import (
    RecordError,
    check_files,
    check_finite,
    check_inputs_outside,
    check_options,
    estimate_grid,
    warn_unequal_shares,
)
from torchdnn.data.resampling import (
    UNIFORM_RTOL,
    fill_missing,
    resample,
    sampling_period,
)
from torchdnn.io import (
    atomic_write_bytes,
    atomic_write_json,
    prepare_output_dir,
    staging_dir,
)

MISSING = frozenset({"", "nan", "na", "n/a", "null", "none"})


@dataclass
class Table:
    """Numeric columns of one file: ``cells[col]`` (R,) float (NaN = missing),
    ``labels`` (R,) run labels (``None`` without a run column), ``lines`` (R,) the file
    line of each row (npz: the row index + 1)."""

    path: Path
    cells: dict[str, np.ndarray]
    labels: list[str] | None
    lines: np.ndarray
    line_word: str = "line"

    def where(self, k: int) -> str:
        """``row R (line L)`` of row index ``k``."""
        if self.line_word == "line":
            return f"row {k + 1} (line {int(self.lines[k])})"
        return f"row {k + 1} (index {k})"


@dataclass
class Run:
    """One run: ``t`` (T,) s from 0, ``values[col]`` (T,), ``label`` and its source."""

    label: str
    table: Table
    rows: np.ndarray  # row indices into the table
    t: np.ndarray
    values: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return f"{self.table.path.name}" + (f" run {self.label!r}" if self.table.labels
                                              is not None else "")


def parse_columns(spec: str | Sequence[str] | None, what: str) -> list[str]:
    """``"a,b [m]"`` or ``["a", "b [m]"]`` -> stripped names; duplicates refused. A name
    holding a comma is quoted as in CSV: ``'"flow, in [l/s]",h2'``."""
    if spec is None:
        return []
    if isinstance(spec, str):
        try:
            parts = next(csv.reader([spec], skipinitialspace=True), [])
        except csv.Error:
            parts = spec.split(",")
    else:
        parts = list(spec)
    names = [s.strip() for s in parts]
    if not names or any(not s for s in names):
        raise RecordError(f"{what}: expected comma-separated column names, got {spec!r}")
    dup = sorted({s for s in names if names.count(s) > 1})
    if dup:
        raise RecordError(f"{what}: column {dup[0]!r} named twice")
    return names


def parse_split(spec: str | Sequence[float]) -> tuple[float, float, float]:
    """``"0.7,0.15,0.15"`` -> fractions (train, val, test) summing to 1."""
    try:
        parts = [float(s) for s in (spec.split(",") if isinstance(spec, str) else spec)]
    except ValueError:
        parts = []
    if len(parts) != 3 or any(not math.isfinite(f) or f < 0 for f in parts) or \
            abs(sum(parts) - 1) > 1e-6 or parts[0] <= 0:
        raise RecordError(f"--split: expected three fractions train,val,test >= 0 summing "
                          f"to 1 (train > 0), e.g. 0.7,0.15,0.15; got {spec!r}")
    return parts[0], parts[1], parts[2]


def _cell(raw: str, decimal_comma: bool) -> float:
    s = raw.strip()
    if s.lower() in MISSING:
        return math.nan
    try:
        return float(s)
    except ValueError:
        if decimal_comma and s.count(",") == 1:
            return float(s.replace(",", "."))
        raise


def read_csv(path: Path, columns: Sequence[str], run: str | None) -> Table:
    """The ``columns`` (and ``run``) of a CSV file with a header row."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise RecordError(f"{path}: not a UTF-8 text file ({exc.reason} at byte "
                          f"{exc.start})") from None
    lines = text.splitlines()
    if not lines or not lines[0].strip():
        raise RecordError(f"{path}: empty file or empty header row (line 1)")
    head = lines[0]
    delim = ";" if head.count(";") > head.count(",") else ","
    reader = csv.reader(lines, delimiter=delim)
    header = [h.strip() for h in next(reader)]
    _check_present(path, header, [*columns, *([run] if run else [])], "CSV header (line 1)")
    for c in [*columns, *([run] if run else [])]:
        at = [i + 1 for i, h in enumerate(header) if h == c]
        if len(at) > 1:
            raise RecordError(f"{path}: column {c!r} appears {len(at)} times in the CSV header "
                              f"(line 1, columns {at}); rename the duplicates")
    idx = {c: header.index(c) for c in columns}
    ridx = header.index(run) if run else None
    vals: dict[str, list[float]] = {c: [] for c in columns}
    labels: list[str] = []
    nums: list[int] = []
    for lineno, row in enumerate(reader, start=2):
        if not row or all(not c.strip() for c in row):
            continue  # blank line
        r = len(nums) + 1
        if len(row) != len(header):
            raise RecordError(f"{path}: row {r} (line {lineno}): {len(row)} cells, the "
                              f"header has {len(header)} (separator {delim!r})")
        for c in columns:
            try:
                vals[c].append(_cell(row[idx[c]], delim == ";"))
            except ValueError:
                raise RecordError(f"{path}: row {r} (line {lineno}), column {c!r}: "
                                  f"non-numeric cell {row[idx[c]].strip()!r}") from None
        if ridx is not None:
            labels.append(row[ridx].strip())
        nums.append(lineno)
    if not nums:
        raise RecordError(f"{path}: no data rows after the header")
    return Table(path, {c: np.asarray(v, dtype=np.float64) for c, v in vals.items()},
                 labels if run else None, np.asarray(nums))


def read_npz(path: Path, columns: Sequence[str], run: str | None) -> Table:
    """The ``columns`` (and ``run``) of an npz file of 1-D arrays named by column."""
    with open(path, "rb") as f:
        head = f.read(4)
    if head != b"PK\x03\x04" and head != b"PK\x05\x06":
        raise RecordError(f"{path}: named .npz but not an npz (zip) archive (starts with "
                          f"{head!r}); a CSV file must be named .csv")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (ValueError, OSError, zipfile.BadZipFile) as exc:
        raise RecordError(f"{path}: unreadable npz ({exc})") from None
    _check_present(path, list(arrays), [*columns, *([run] if run else [])], "npz arrays")
    lengths = {k: arrays[k].shape for k in [*columns, *([run] if run else [])]}
    bad = [k for k, s in lengths.items() if len(s) != 1]
    if bad:
        raise RecordError(f"{path}: column {bad[0]!r}: expected a 1-D array, got shape "
                          f"{lengths[bad[0]]}")
    if len({s[0] for s in lengths.values()}) != 1:
        raise RecordError(f"{path}: columns of different lengths {lengths}")
    cells = {}
    for c in columns:
        a = arrays[c]
        try:
            cells[c] = a.astype(np.float64)
        except (TypeError, ValueError):
            for k, v in enumerate(a):
                try:
                    float(v)
                except (TypeError, ValueError):
                    raise RecordError(f"{path}: row {k + 1} (index {k}), column {c!r}: "
                                      f"non-numeric cell {str(v)!r}") from None
            cells[c] = a.astype(np.float64)
    R = next(iter(lengths.values()))[0]
    if R == 0:
        raise RecordError(f"{path}: no data rows")
    labels = [str(v) for v in arrays[run]] if run else None
    return Table(path, cells, labels, np.arange(1, R + 1), line_word="index")


def _check_present(path: Path, have: list[str], want: list[str], where: str) -> None:
    missing = [c for c in want if c not in have]
    if missing:
        raise RecordError(f"{path}: missing column {missing[0]!r} in its {where}; columns "
                          f"there: {have}")


def runs_of(table: Table) -> list[Run]:
    """The runs of a table: one, or one per ``run`` label in order of appearance."""
    if table.labels is None:
        groups = {"": np.arange(len(table.lines))}
    else:
        order: dict[str, list[int]] = {}
        for k, lab in enumerate(table.labels):
            order.setdefault(lab, []).append(k)
        groups = {k: np.asarray(v) for k, v in order.items()}
    return [Run(label, table, rows, np.empty(0)) for label, rows in groups.items()]


def check_time(run: Run, time: str) -> None:
    """``run.t`` from the time column: finite, strictly increasing, starting at 0."""
    tab, rows = run.table, run.rows
    t = tab.cells[time][rows]
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise RecordError(f"{tab.path}: {tab.where(rows[bad[0]])}, column {time!r}: missing "
                          "or non-finite time (time cells cannot be filled)")
    dt = np.diff(t)
    for test, what in ((dt == 0, "duplicate time"), (dt < 0, "time goes backwards")):
        k = np.flatnonzero(test)
        if k.size:
            i = int(k[0]) + 1
            raise RecordError(
                f"{tab.path}: {tab.where(rows[i])}, column {time!r}: {what} ({t[i]!r} after "
                f"{t[i - 1]!r} at {tab.where(rows[i - 1])}"
                + (f", {run.name}" if tab.labels is not None else "")
                + "); time must increase strictly within a run")
    run.t = t - t[0]


def read_runs(files: Sequence[str | Path], columns: Sequence[str], time: str,
              run: str | None = None) -> list[Run]:
    """The runs of ``files`` (CSV, or npz by its suffix in any case), each with its time
    column checked (:func:`check_time`)."""
    runs: list[Run] = []
    for f in files:
        path = Path(f)
        reader = read_npz if path.suffix.lower() == ".npz" else read_csv
        for r in runs_of(reader(path, columns, run)):
            check_time(r, time)
            runs.append(r)
    return runs


def split_runs(n_runs: int, fractions: tuple[float, float, float], seed: int
               ) -> dict[str, list[int]]:
    """Run indices per split (module docstring)."""
    _, fv, ft = fractions
    n_val = max(1, round(fv * n_runs)) if fv > 0 else 0
    n_test = max(1, round(ft * n_runs)) if ft > 0 else 0
    if n_runs - n_val - n_test < 1:
        raise RecordError(f"--split {','.join(f'{f:g}' for f in fractions)}: {n_runs} run(s) "
                          f"cannot give train, val ({n_val}) and test ({n_test}) at least one "
                          "run each; give more runs (files or --run labels)")
    perm = np.random.default_rng(seed).permutation(n_runs).tolist()
    return {"val": sorted(perm[:n_val]), "test": sorted(perm[n_val:n_val + n_test]),
            "train": sorted(perm[n_val + n_test:])}


def unit_of(column: str) -> str:
    """``"h1 [m]"`` / ``"h1 (m)"`` -> ``"m"``; ``"-"`` without a unit."""
    m = re.search(r"[\[(]([^\])]+)[\])]\s*$", column)
    return m.group(1).strip() if m else "-"


def import_records(files: Sequence[str | Path], *, time: str, states: str | Sequence[str],
                   inputs: str | Sequence[str], out: str | Path,
                   outputs: str | Sequence[str] | None = None, run: str | None = None,
                   split: str | Sequence[float] = (0.7, 0.15, 0.15), fill: str | None = None,
                   period: float | None = None, states_resampling: str = "linear",
                   inputs_resampling: str = "zoh", window: int = 20, seed: int = 0,
                   name: str | None = None, force: bool = False) -> dict[str, Any]:
    """Import ``files`` into dataset folder ``out`` (module docstring); returns the
    manifest. ``window``: samples of one training window (a run needs ``window + 1``).
    Raises :class:`RecordError` (nothing written) on bad input."""
    from torchdnn import __version__

    xs, us = parse_columns(states, "--states"), parse_columns(inputs, "--inputs")
    ys = parse_columns(outputs, "--outputs") if outputs is not None else list(xs)
    fractions = parse_split(split)
    check_options(fill, {"--states-resampling": states_resampling,
                         "--inputs-resampling": inputs_resampling}, period, window)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2 ** 63:
        raise RecordError(f"--seed: expected an integer 0 <= seed < 2**63, got {seed!r}")
    extra = [c for c in ys if c not in xs]
    if extra:
        raise RecordError(f"--outputs: column {extra[0]!r} is not a --states column; the "
                          "partial-observation path needs y = C x with a known C, here a "
                          "selection of the state columns")
    both = sorted(set(xs) & set(us) | ({time} & set(xs + us)) | ({run} & set(xs + us + [time])))  # type: ignore[type-var]  # None: in no list
    if both:
        raise RecordError(f"column {both[0]!r} given in two roles (time, run, states, inputs)")
    if not files:
        raise RecordError("FILE: give at least one CSV or npz file")
    out = Path(out)
    check_inputs_outside(files, out)
    created = not out.exists()
    prepare_output_dir(out, force=force, what="--out")
    try:
        manifest = _import(files, time, xs, us, ys, run, out, fractions, fill, period,
                           states_resampling, inputs_resampling, window, seed,
                           name or out.name, __version__)
    except BaseException:
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        raise
    return manifest


def _import(files, time, xs, us, ys, run_col, out, fractions, fill, period, x_how, u_how,
            window, seed, name, version) -> dict[str, Any]:
    cols = [time, *xs, *us]
    check_files(files)
    runs = read_runs(files, cols, time, run_col)
    check_finite(runs, [*xs, *us])
    missing = fill_missing(runs, [*xs, *us], fill)
    T, uniform = sampling_period(runs)
    if period is not None:
        uniform = uniform and abs(period - T) <= UNIFORM_RTOL * T
        T = float(period)
    if not uniform:
        estimate_grid(runs, T, len(xs) + len(us))
    lengths = []
    for r in runs:
        if not uniform:
            grid = np.arange(0.0, r.t[-1] * (1 + 1e-12) + 1e-12, T)
            r.values = {c: resample(r.t, v, grid, u_how if c in us else x_how)
                        for c, v in r.values.items()}
            r.t = grid
        lengths.append(len(r.t))
        if len(r.t) < window + 1:
            raise RecordError(
                f"{r.table.path}: {r.name} is too short: {len(r.t)} samples "
                f"({r.t[-1]:.6g} s at a period of {T:.6g} s), a training window needs "
                f"{window + 1} (--window {window}); drop the run or lower --window")
    L = min(lengths)
    parts = split_runs(len(runs), fractions, seed)
    C = np.eye(len(xs))[[xs.index(c) for c in ys]]
    members: dict[str, list]
    arrays, members, dropped = {}, {}, {}
    for sp in SPLITS:
        segs: dict[str, list] = {"x": [], "y": [], "u": []}
        members[sp] = []
        for i in parts[sp]:
            r = runs[i]
            k = len(r.t) // L
            dropped[r.name] = len(r.t) - k * L
            members[sp].append({"run": r.name, "segments": k})
            for s in range(k):
                sl = slice(s * L, (s + 1) * L)
                segs["x"].append(np.stack([r.values[c][sl] for c in xs], -1))
                segs["u"].append(np.stack([r.values[c][sl] for c in us], -1) if us else
                                 np.zeros((L, 0)))
                segs["y"].append(segs["x"][-1] @ C.T)
        width = {"x": len(xs), "y": len(ys), "u": len(us)}
        x, y, u = (np.stack(segs[k]) if segs[k] else np.zeros((0, L, width[k]))
                   for k in ("x", "y", "u"))
        arrays[sp] = {"t": np.arange(L) * T, "x": x, "y": y, "u": u, "x0": x[:, 0].copy()}
    warn_unequal_shares(arrays, {sp: len(parts[sp]) for sp in SPLITS}, lengths)
    manifest = write_dataset(out, arrays, {
        "format_version": FORMAT_VERSION, "name": name, "torchdnn_version": version,
        "recipe": None, "n": len(xs), "m": len(us), "p": len(ys), "n_samples": L,
        "sample_period": T, "splits": {sp: int(arrays[sp]["x"].shape[0]) for sp in SPLITS},
        "units": {"t": unit_of(time) if unit_of(time) != "-" else "s",
                  "x": [unit_of(c) for c in xs], "y": [unit_of(c) for c in ys],
                  "u": [unit_of(c) for c in us]},
        "C": None if ys == xs else C.tolist(),
        "source": {"files": [str(Path(f)) for f in files], "columns": {
            "time": time, "x": xs, "u": us, "y": ys, "run": run_col},
            "runs": members, "dropped_samples": dropped,
            "resampled": not uniform, "resampling": {"states": x_how, "inputs": u_how},
            "missing_cells": missing, "fill": fill, "window": window, "seed": seed,
            "split": list(fractions)}})
    return manifest


def write_dataset(out: Path, arrays: dict[str, dict[str, np.ndarray]], manifest: dict) -> dict:
    """Stage the split files and the manifest, then publish them (manifest last)."""
    staging = staging_dir(out)
    try:
        files = {}
        for sp in SPLITS:
            data = npz_bytes(arrays[sp])
            atomic_write_bytes(staging / f"{sp}.npz", data)
            files[f"{sp}.npz"] = {
                "sha256": sha256(data), "bytes": len(data),
                "trajectories": int(arrays[sp]["x"].shape[0]),
                "arrays": {k: {"shape": list(v.shape), "dtype": str(v.dtype)}
                           for k, v in sorted(arrays[sp].items())}}
        manifest["files"] = files
        atomic_write_json(staging / "manifest.json", manifest)
        publish_staged(staging, out, list(files))
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return manifest
