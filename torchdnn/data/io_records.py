"""Import input-output records whose states are not measured (latent state of order N).

``torchdnn dataset import FILE... --time COL --inputs COLS --outputs COLS --order N
[--val FILE...] [--test FILE...] --out DIR`` (:func:`import_io_records`): no ``--states``;
the model's state is latent, of dimension ``N >= p`` (number of outputs).

* Splits by record, as given: the positional FILEs are training records, ``--val`` and
  ``--test`` records go whole into those splits. Without ``--val`` the last
  ``val_fraction`` (default 0.2) of every training record, in time, becomes a validation
  record (never by shuffling samples). A record is never cut into segments: the records
  of one split are stored on one grid, shorter ones padded with NaN at the end, and
  ``lengths`` (N,) gives each record's number of samples.
* Reading, sampling period, resampling of irregular records (outputs linear, inputs
  zero-order hold), missing cells (refused or ``fill="linear"``), units from the column
  names and the atomic writing are those of :mod:`torchdnn.data.importer`.

Split files: ``t`` (T,) s, ``y`` (N, T, p), ``u`` (N, T, m), ``lengths`` (N,) int64,
``x`` (N, T, 0) and ``x0`` (N, 0) (no measured state). The manifest says
``"latent": true``, ``n = order``, ``"records"`` per split (file, samples, first sample
in the file).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from torchdnn.data.generate import FORMAT_VERSION, SPLITS
from torchdnn.data.importer import (
    parse_columns,
    read_runs,
    unit_of,
    write_dataset,
)
from torchdnn.data.record_checks import (
    RecordError,
    check_files,
    check_finite,
    check_inputs_outside,
    check_options,
)
from torchdnn.data.resampling import (
    UNIFORM_RTOL,
    fill_missing,
    resample,
    sampling_period,
)
from torchdnn.io import prepare_output_dir


def import_io_records(files: Sequence[str | Path], *, time: str,
                      inputs: str | Sequence[str], outputs: str | Sequence[str], order: int,
                      out: str | Path, val: Sequence[str | Path] = (),
                      test: Sequence[str | Path] = (), val_fraction: float = 0.2,
                      fill: str | None = None, period: float | None = None,
                      outputs_resampling: str = "linear", inputs_resampling: str = "zoh",
                      window: int = 20, name: str | None = None, force: bool = False
                      ) -> dict[str, Any]:
    """Import input-output records into dataset folder ``out`` (module docstring);
    returns the manifest. ``window``: samples of one training window (a training
    record needs ``window + 1``). Raises :class:`RecordError` (nothing written)."""
    from torchdnn import __version__

    us = parse_columns(inputs, "--inputs")
    ys = parse_columns(outputs, "--outputs") if outputs is not None else []
    if not ys:
        raise RecordError("--outputs: input-output records need the measured output columns")
    if isinstance(order, bool) or not isinstance(order, int) or order < len(ys):
        raise RecordError(f"--order: expected an integer >= the number of outputs "
                          f"({len(ys)}), got {order!r}")
    check_options(fill, {"--states-resampling": outputs_resampling,
                         "--inputs-resampling": inputs_resampling}, period, window)
    if not (isinstance(val_fraction, float | int) and 0.0 < val_fraction < 1.0):
        raise RecordError(f"--val-fraction: expected a fraction in (0, 1), got {val_fraction!r}")
    both = sorted(set(ys) & set(us) | ({time} & set(ys + us)))
    if both:
        raise RecordError(f"column {both[0]!r} given in two roles (time, inputs, outputs)")
    if not files:
        raise RecordError("FILE: give at least one training record (CSV or npz)")
    out = Path(out)
    check_inputs_outside([*files, *val, *test], out)
    created = not out.exists()
    prepare_output_dir(out, force=force, what="--out")
    try:
        return _import(files, list(val), list(test), time, us, ys, order, out, val_fraction,
                       fill, period, outputs_resampling, inputs_resampling, window,
                       name or out.name, __version__)
    except BaseException:
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        raise


def _import(files, val, test, time, us, ys, order, out, val_fraction, fill, period, y_how,
            u_how, window, name, version) -> dict[str, Any]:
    cols = [time, *ys, *us]
    for label, group in (("FILE", files), ("--val", val), ("--test", test)):
        check_files(group, [label] * len(group))  # a record may serve in two splits
    groups = {"train": read_runs(files, cols, time), "val": read_runs(val, cols, time),
              "test": read_runs(test, cols, time)}
    runs = [r for g in groups.values() for r in g]
    check_finite(runs, [*ys, *us])
    missing = fill_missing(runs, [*ys, *us], fill)
    T, uniform = sampling_period(runs)
    if period is not None:
        uniform = uniform and abs(period - T) <= UNIFORM_RTOL * T
        T = float(period)
    for r in runs:
        if not uniform:
            grid = np.arange(0.0, r.t[-1] * (1 + 1e-12) + 1e-12, T)
            r.values = {c: resample(r.t, v, grid, u_how if c in us else y_how)
                        for c, v in r.values.items()}
            r.t = grid
    records: dict[str, list[dict[str, Any]]] = {sp: [] for sp in SPLITS}
    for sp, g in groups.items():
        for r in g:
            records[sp].append({"run": r, "start": 0, "stop": len(r.t)})
    if not val:  # the end of each training record, in time
        for rec in list(records["train"]):
            r, L = rec["run"], len(rec["run"].t)
            n_val = max(1, int(round(val_fraction * L)))
            if L - n_val < window + 1 or n_val < 2:
                raise RecordError(
                    f"{r.table.path}: {L} samples cannot give a training part of "
                    f"{window + 1} (--window {window}) and a validation part of "
                    f"{val_fraction:g} of the record cut from its end; give a longer record, "
                    "a lower --window or a --val record")
            rec["stop"] = L - n_val
            records["val"].append({"run": r, "start": L - n_val, "stop": L})
    for rec in records["train"]:
        n = rec["stop"] - rec["start"]
        if n < window + 1:
            r = rec["run"]
            raise RecordError(f"{r.table.path}: too short for training: {n} samples, a "
                              f"training window needs {window + 1} (--window {window})")
    listing: dict[str, list]
    arrays, listing = {}, {}
    for sp in SPLITS:
        recs = records[sp]
        Lmax = max((r["stop"] - r["start"] for r in recs), default=0)
        y = np.full((len(recs), Lmax, len(ys)), np.nan)
        u = np.full((len(recs), Lmax, len(us)), np.nan)
        lengths = np.zeros(len(recs), dtype=np.int64)
        listing[sp] = []
        for i, rec in enumerate(recs):
            r, sl = rec["run"], slice(rec["start"], rec["stop"])
            n = rec["stop"] - rec["start"]
            y[i, :n] = np.stack([r.values[c][sl] for c in ys], -1)
            if us:
                u[i, :n] = np.stack([r.values[c][sl] for c in us], -1)
            lengths[i] = n
            listing[sp].append({"file": str(r.table.path), "samples": int(n),
                                "first_sample": int(rec["start"])})
        arrays[sp] = {"t": np.arange(Lmax) * T, "y": y, "u": u, "lengths": lengths,
                      "x": np.zeros((len(recs), Lmax, 0)), "x0": np.zeros((len(recs), 0))}
    t_unit = unit_of(time) if unit_of(time) != "-" else "s"
    return write_dataset(out, arrays, {
        "format_version": FORMAT_VERSION, "name": name, "torchdnn_version": version,
        "recipe": None, "latent": True, "order": order, "n": order, "m": len(us),
        "p": len(ys), "n_samples": int(max(a["t"].shape[0] for a in arrays.values())),
        "sample_period": T, "splits": {sp: len(records[sp]) for sp in SPLITS},
        "units": {"t": t_unit, "x": [], "y": [unit_of(c) for c in ys],
                  "u": [unit_of(c) for c in us]},
        "C": None, "records": listing,
        "source": {"files": [str(Path(f)) for f in files], "val_files": [str(f) for f in val],
                   "test_files": [str(f) for f in test],
                   "columns": {"time": time, "u": us, "y": ys},
                   "val_from_training_end": None if val else val_fraction,
                   "resampled": not uniform,
                   "resampling": {"outputs": y_how, "inputs": u_how},
                   "missing_cells": missing, "fill": fill, "window": window}})



def io_arguments(args) -> dict[str, Any]:
    """Keyword arguments of :func:`import_io_records` from ``dataset import``'s parsed
    command line; refuses the full-state options that do not apply."""
    if args.states is not None:
        raise RecordError("--order, --val and --test are for input-output records (a latent "
                          "state): drop --states, or drop them to import measured states")
    if args.order is None:
        raise RecordError("--states or --order: give the state columns (full-state records) "
                          "or the latent state's order N (input-output records)")
    if args.run is not None:
        raise RecordError("--run: input-output records are one record per file (use --val / "
                          "--test to assign files to splits)")
    if args.outputs is None:
        raise RecordError("--outputs: input-output records need the measured output columns")
    if args.split != "0.7,0.15,0.15":
        raise RecordError("--split: input-output records are split by file (positional FILEs "
                          "train, --val, --test), not by fractions of runs")
    return {"files": args.files, "time": args.time, "inputs": args.inputs,
            "outputs": args.outputs, "order": args.order, "out": args.out,
            "val": args.val, "test": args.test, "val_fraction": args.val_fraction,
            "fill": None if args.fill == "none" else args.fill, "period": args.period,
            "outputs_resampling": args.states_resampling,
            "inputs_resampling": args.inputs_resampling, "window": args.window,
            "name": args.name, "force": args.force}


def describe(out: str | Path, man: dict[str, Any]) -> str:
    """One line for the command line: records and samples per split."""
    recs = man["records"]
    parts = ", ".join(f"{sp} {len(recs[sp])} record(s) ({sum(r['samples'] for r in recs[sp])} "
                      "samples)" for sp in SPLITS)
    how = ("resampled onto a uniform grid" if man["source"]["resampled"]
           else "uniform sampling kept")
    cut = man["source"]["val_from_training_end"]
    return (f"wrote {out}: input-output records, latent order {man['order']}, "
            f"{man['p']} output(s), {man['m']} input(s) every {man['sample_period']:.6g} s: "
            f"{parts}; {how}" + (f"; validation = last {cut:g} of each training record"
                                 if cut else ""))
