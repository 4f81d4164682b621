"""``torchdnn generate RECIPE [--out DIR] [--force]``: simulate a recipe, write the dataset.

Exit status: 0 written; 1 the simulation diverged or a file could not be written;
2 a bad recipe or an output folder that is refused; 130 interrupted (Ctrl-C), 143 by
SIGTERM. In every case but 0 nothing that loads as a dataset was written.
"""

from __future__ import annotations

import argparse
import sys


def _cmd_generate(args: argparse.Namespace) -> int:
    from torchdnn.data.generate import GenerationFailed, generate_dataset, load_dataset
    from torchdnn.data.recipe import RecipeError
    from torchdnn.io import OutputDirError, OutputExistsError

    def error(msg: str, code: int) -> int:
        print(f"torchdnn generate: error: {msg}", file=sys.stderr)
        return code

    try:
        out = generate_dataset(args.recipe, args.out, progress=not args.quiet,
                               force=args.force)
        ds = load_dataset(out)
    except KeyboardInterrupt:
        print("torchdnn generate: interrupted; nothing was written", file=sys.stderr)
        return 130
    except GenerationFailed as exc:
        return error(str(exc), 1)
    except (RecipeError, OutputExistsError, OutputDirError, NotADirectoryError,
            ValueError) as exc:
        return error(str(exc), 2)
    except OSError as exc:
        return error(f"{exc}; nothing was written", 1)
    print(f"wrote {out}: " + ", ".join(f"{k} {v} trajectories"
                                       for k, v in ds.manifest["splits"].items())
          + f", {ds.manifest['n_samples']} samples each")
    return 0


def register(subparsers) -> None:
    g = subparsers.add_parser(
        "generate", help="simulate a dataset recipe (YAML) into npz files",
        description="Simulate a dataset recipe (see datasets/README.md) and write train/val/"
                    "test .npz files and manifest.json. Nothing is written unless the whole "
                    "dataset was simulated.")
    g.add_argument("recipe", help="recipe YAML, e.g. datasets/van_der_pol.yaml")
    g.add_argument("--out", default=None, help="output folder (default datasets/generated/NAME)")
    g.add_argument("--force", action="store_true",
                   help="write into a non-empty output folder (replacing the dataset there)")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    g.set_defaults(func=_cmd_generate)
    _register_dataset(subparsers)


def _cmd_import(args: argparse.Namespace) -> int:
    from torchdnn.data.importer import import_records
    from torchdnn.data.record_checks import RecordError
    from torchdnn.io import OutputDirError, OutputExistsError

    def error(msg: object, code: int) -> int:
        print(f"torchdnn dataset import: error: {msg}; nothing was written", file=sys.stderr)
        return code

    try:
        if args.states is None or args.order is not None or args.val or args.test:
            from torchdnn.data.io_records import import_io_records, io_arguments

            man = import_io_records(**io_arguments(args))
        else:
            man = import_records(
                args.files, time=args.time, states=args.states, inputs=args.inputs,
                outputs=args.outputs, run=args.run, out=args.out, split=args.split,
                fill=None if args.fill == "none" else args.fill, period=args.period,
                states_resampling=args.states_resampling,
                inputs_resampling=args.inputs_resampling, window=args.window,
                seed=args.seed, name=args.name, force=args.force)
    except (RecordError, OutputExistsError, OutputDirError, NotADirectoryError) as exc:
        return error(exc, 2)
    except OSError as exc:
        return error(exc, 1)
    if man.get("latent"):
        from torchdnn.data.io_records import describe

        print(describe(args.out, man))
        return 0
    src = man["source"]
    n_runs = sum(len(v) for v in src["runs"].values())
    how = (f"resampled onto a uniform grid (states {src['resampling']['states']}, inputs "
           f"{src['resampling']['inputs']})" if src["resampled"] else "uniform sampling kept")
    print(f"wrote {args.out}: {n_runs} runs -> " + ", ".join(
        f"{k} {v} trajectories" for k, v in man["splits"].items())
        + f", {man['n_samples']} samples each every {man['sample_period']:.6g} s; {how}")
    if src["missing_cells"]:
        total = sum(v["count"] for v in src["missing_cells"].values())
        print(f"filled {total} missing cells by linear interpolation in time")
    dropped = sum(src["dropped_samples"].values())
    if dropped:
        print(f"dropped {dropped} samples at run ends (runs cut into segments of the "
              "shortest run's length)")
    return 0


def _register_dataset(subparsers) -> None:
    d = subparsers.add_parser("dataset", help="dataset tools: import measured records",
                              description="Dataset tools.")
    sub = d.add_subparsers(dest="dataset_command", required=True, metavar="ACTION")
    i = sub.add_parser(
        "import", help="import CSV / npz records into a dataset folder",
        description="Import measured records (CSV with a header row, comma or semicolon "
                    "separated, or npz of 1-D arrays named by column) into train/val/test "
                    ".npz files and manifest.json (the format `torchdnn fit` and "
                    "`torchdnn train` read). Irregular sampling is resampled onto a uniform "
                    "grid. Nothing is written on error.")
    i.add_argument("files", nargs="+", metavar="FILE", help="CSV or .npz files (one run "
                   "each, or several told apart by --run)")
    i.add_argument("--time", required=True, metavar="COL", help="time column (s)")
    i.add_argument("--states", default=None, metavar="COLS",
                   help="state columns, comma-separated (e.g. 'h1 [m],h2 [m]'); without "
                        "it the records are input-output logs of a latent state (--order)")
    i.add_argument("--inputs", required=True, metavar="COLS", help="input columns")
    i.add_argument("--outputs", default=None, metavar="COLS",
                   help="measured subset of the state columns (p < n: partial observation)")
    i.add_argument("--order", type=int, default=None, metavar="N",
                   help="input-output records (no --states): latent state dimension "
                        "N >= number of outputs")
    i.add_argument("--val", nargs="+", default=[], metavar="FILE",
                   help="input-output records: whole records for the validation split "
                        "(default: the last --val-fraction of each training FILE)")
    i.add_argument("--test", nargs="+", default=[], metavar="FILE",
                   help="input-output records: whole records for the test split (never cut)")
    i.add_argument("--val-fraction", type=float, default=0.2, metavar="F",
                   help="input-output records without --val: the end of each training "
                        "record, in time, kept for validation (default 0.2)")
    i.add_argument("--run", default=None, metavar="COL", help="run label column")
    i.add_argument("--out", required=True, metavar="DIR", help="dataset folder (new or "
                   "empty unless --force)")
    i.add_argument("--split", default="0.7,0.15,0.15", metavar="TRAIN,VAL,TEST",
                   help="fractions of the runs per split (default 0.7,0.15,0.15)")
    i.add_argument("--fill", default="none", choices=["none", "linear"],
                   help="missing (NaN) cells: refuse (none, default) or interpolate in time")
    i.add_argument("--period", type=float, default=None, metavar="S",
                   help="sampling period of the grid (default: the median time step)")
    i.add_argument("--states-resampling", default="linear", choices=["linear", "zoh"],
                   help="how states are resampled on irregular sampling (default linear)")
    i.add_argument("--inputs-resampling", default="zoh", choices=["linear", "zoh"],
                   help="how inputs are resampled (default zoh: zero-order hold)")
    i.add_argument("--window", type=int, default=20, metavar="SAMPLES",
                   help="training window length; shorter runs are refused (default 20)")
    i.add_argument("--seed", type=int, default=0, help="seed of the run shuffle (split)")
    i.add_argument("--name", default=None, help="dataset name (default: the --out folder's)")
    i.add_argument("--force", action="store_true", help="write into a non-empty --out")
    i.set_defaults(func=_cmd_import)
