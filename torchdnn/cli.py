"""Command line: ``torchdnn list`` and ``torchdnn run NAME [--out DIR] [--set k=v ...]``."""

from __future__ import annotations

import argparse
import json
import sys


def _cmd_list(args: argparse.Namespace) -> int:
    from torchdnn.experiments import load_all

    registry = load_all()
    width = max(len(n) for n in registry)
    for name in sorted(registry):
        print(f"{name:<{width}}  {registry[name].help}")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from torchdnn.experiments import run_experiment
    from torchdnn.experiments.base import get_experiment

    try:
        exp = get_experiment(args.name)
        if args.show_config:
            print(json.dumps(exp.defaults, indent=2))
            return 0
        result, out = run_experiment(args.name, out=args.out, overrides=args.set,
                                     dtype=args.dtype, device=args.device, seed=args.seed,
                                     progress=not args.quiet)
    except ValueError as exc:
        print(f"torchdnn run: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    for k, v in result.metrics.items():
        print(f"  {k} = {v:.6g}")
    if result.status != "ok":
        print(f"status: {result.status}: {result.message}", file=sys.stderr)
        return 130 if result.status == "interrupted" else 1
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="torchdnn", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="list the experiments").set_defaults(func=_cmd_list)
    r = sub.add_parser("run", help="run an experiment and write the run contract files")
    r.add_argument("name")
    r.add_argument("--out", default=None, help="output directory (default runs/NAME-TIME)")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key (repeatable); see --show-config")
    r.add_argument("--dtype", default="float64", choices=["float32", "float64"])
    r.add_argument("--device", default="cpu", help="cpu or cuda")
    r.add_argument("--seed", type=int, default=None)
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--show-config", action="store_true", help="print the defaults and exit")
    r.set_defaults(func=_cmd_run)
    for register in _extra_commands():
        register(sub)
    return p


def _extra_commands():
    """Sub-commands contributed by other modules (datasets, training)."""
    import importlib

    out = []
    for mod in ("torchdnn.data.cli", "torchdnn.training.cli"):
        try:
            out.append(importlib.import_module(mod).register)
        except ModuleNotFoundError as exc:
            if exc.name != mod:
                raise
    return out


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except BrokenPipeError:  # output piped into e.g. `head`: not an error of the run
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
