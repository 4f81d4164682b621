"""``torchdnn sweep NAME --grid KEY=V1,V2 ...``: the command line of
:mod:`torchdnn.runner.sweep`, kept apart so that ``torchdnn --help`` need not import
torch."""

from __future__ import annotations

import argparse
import math
import sys


def _cmd_sweep(args: argparse.Namespace) -> int:
    from torchdnn.io import OutputDirError, OutputExistsError
    from torchdnn.runner.sweep import SweepFailed, format_table, run_sweep

    try:
        res = run_sweep(args.name, args.grid, overrides=args.set, out=args.out,
                        dtype=args.dtype, device=args.device, seed=args.seed,
                        progress=not args.quiet, force=args.force,
                        batched=False if args.sequential else None)
    except KeyboardInterrupt:
        print("torchdnn sweep: interrupted", file=sys.stderr)
        return 130
    except SweepFailed as exc:  # sweep.json holds what finished and the error
        print(f"torchdnn sweep: error: {exc}", file=sys.stderr)
        return 2 if isinstance(exc.__cause__, ValueError) else 1
    except (ValueError, OutputExistsError, OutputDirError, NotADirectoryError) as exc:
        print(f"torchdnn sweep: error: {exc}", file=sys.stderr)
        return 2
    metrics = [m.strip() for m in args.metrics.split(",")] if args.metrics else None
    unknown = set(metrics or []) - set(res.metric_names)
    if unknown:
        print(f"torchdnn sweep: --metrics {sorted(unknown)} unknown; metrics: "
              f"{res.metric_names}", file=sys.stderr)
        metrics = None
    print(format_table(res, metrics))
    print(f"\n{len(res.rows)} variants, {res.mode}, {res.wall_s:.1f} s; wrote {res.out}")
    bad = [r["variant"] for r in res.rows if r["status"] != "ok"]
    if bad:
        print(f"variants not ok: {bad}", file=sys.stderr)
    if res.status == "interrupted":  # the sweep stopped at the interrupted variant
        where = "in the batch" if res.mode == "batched" else \
            f"at variant {res.rows[-1]['variant']}"
        print(f"torchdnn sweep: interrupted {where} of "
              f"{math.prod(len(v) for v in res.grid.values())} variants; "
              f"{res.out / 'sweep.json'} holds the variants run so far", file=sys.stderr)
        return 130
    return 0


def register(subparsers) -> None:
    """The ``sweep`` sub-command (see :mod:`torchdnn.cli`)."""
    from torchdnn.arguments import add_threads_argument

    s = subparsers.add_parser(
        "sweep", help="run an experiment over a grid of config values (batched when the "
        "loop allows)",
        description="Run experiment NAME for every combination of the --grid values; "
        "write sweep.json, sweep.md and sweep.png into --out. Batched sweeps (one "
        "simulate call): ricalde-tracking over chi, phi, umax; *-identification over "
        "x_hat0. Other keys run the variants one after the other.")
    s.add_argument("name", metavar="NAME", help="experiment name (see `torchdnn list`)")
    s.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="values of one config key (repeatable: the Cartesian product)")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="fix a config key for all variants (repeatable)")
    s.add_argument("--out", default=None, help="output folder (default runs/NAME-sweep-TIME)")
    s.add_argument("--force", action="store_true", help="write into a non-empty --out")
    s.add_argument("--sequential", action="store_true",
                   help="run the variants one by one even where a batch is possible")
    s.add_argument("--metrics", default=None, help="comma-separated metrics for the table")
    s.add_argument("--dtype", default="float64", choices=["float32", "float64"])
    s.add_argument("--device", default="cpu", help="cpu or cuda")
    s.add_argument("--seed", type=int, default=None)
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    add_threads_argument(s)
    s.set_defaults(func=_cmd_sweep)
