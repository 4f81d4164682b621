"""Command line of torchdnn: differential neural networks for identification, observation
and control of nonlinear plants.

Exit status of every command: 0 done (a run whose documented divergence happened is a
result: status "diverged" is printed, exit 0 unless --fail-on-divergence); 1 a failure
while computing or writing; 2 a bad argument or a refused output folder; 130 interrupted
by Ctrl-C (SIGINT), 143 by SIGTERM (kill, a batch scheduler): both stop the same way,
with the same partial or resumable result marked interrupted. A second command writing
into a folder a running one writes into is refused (exit 2) with the first one's pid.
"""

from __future__ import annotations

import argparse
import contextlib
import sys

from torchdnn.arguments import add_threads_argument


def _cmd_list(args: argparse.Namespace) -> int:
    from torchdnn.runner import load_all

    registry = load_all()
    width = max(len(n) for n in registry)
    for name in sorted(registry):
        print(f"{name:<{width}}  {registry[name].help}")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from torchdnn.io import OutputDirError, OutputExistsError
    from torchdnn.runner import run_experiment
    from torchdnn.runner.base import format_config, get_experiment
    from torchdnn.training.background import BaselineFailed

    def error(msg: object, code: int) -> int:
        print(f"torchdnn run: error: {msg}", file=sys.stderr)
        return code

    try:
        exp = get_experiment(args.name)
        if args.show_config:
            print(format_config(exp))
            return 0
        result, out = run_experiment(args.name, out=args.out, overrides=args.set,
                                     dtype=args.dtype, device=args.device, seed=args.seed,
                                     progress=not args.quiet, force=args.force)
    except KeyboardInterrupt:
        print("torchdnn run: interrupted before the run's files were written", file=sys.stderr)
        return 130
    except (ValueError, OutputExistsError, OutputDirError, NotADirectoryError) as exc:
        return error(exc, 2)  # refused before computing
    except (OSError, BaselineFailed) as exc:  # RunWriteError (says where the result went),
        return error(exc, 1)  # a background training that failed, or another fault
    print(f"wrote {out}")
    if result.status != "ok":  # said before the numbers, so that none reads as a result
        print(f"status: {result.status}: {result.message}", file=sys.stderr)
    partial = result.status == "interrupted"
    what = "PARTIAL metrics (interrupted run)" if partial else "metrics"
    if result.notes.get("summary"):  # the experiment printed its numbers in words already
        print(f"  {len(result.metrics)} {what} in {out / 'metrics.json'}")
    else:
        if partial:
            print(f"  {what}, computed before the interrupt:" if result.metrics else
                  f"  no metrics (the run stopped inside a simulation); the partial "
                  f"trajectory is in {out / 'trajectory.npz'}")
        for k, v in result.metrics.items():
            print(f"  {k} = {v:.6g}")
    if partial:
        return 130
    if result.status != "ok":
        return 1 if result.status != "diverged" or args.fail_on_divergence else 0
    return 0


def _experiments_epilog() -> str:
    from torchdnn.runner import load_all

    registry = load_all()
    width = max(len(n) for n in registry)
    return "experiments:\n" + "\n".join(f"  {n:<{width}}  {registry[n].help}"
                                         for n in sorted(registry))


def _lazy_epilog(parser: argparse.ArgumentParser, make) -> None:
    """Fill ``parser``'s epilog only when its help is printed (importing every experiment
    module for each command line would slow down every command)."""
    format_help = parser.format_help

    def fmt() -> str:
        parser.epilog = make()
        return format_help()

    parser.format_help = fmt  # type: ignore[method-assign]  # the lazy epilog above


def build_parser() -> argparse.ArgumentParser:
    from torchdnn import __version__

    p = argparse.ArgumentParser(
        prog="torchdnn", description=__doc__.split("\n\n")[0],
        epilog=__doc__.split("\n\n", 1)[1].strip()
        + "\n\nRun `torchdnn COMMAND --help` for the options of a command.",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"torchdnn {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND",
                           title="commands")
    sub.add_parser("list", help="list the experiments", description="List the experiments "
                   "with one line each.").set_defaults(func=_cmd_list)
    r = sub.add_parser("run", help="run an experiment and write the run contract files",
                       description="Run experiment NAME and write trajectory.npz, "
                       "metrics.json, config.json,\nfigures and TensorBoard logs into --out.",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    _lazy_epilog(r, _experiments_epilog)
    r.add_argument("name", metavar="NAME", help="experiment name (listed below)")
    r.add_argument("--out", default=None, help="output directory (default runs/NAME-TIME); "
                   "must be empty unless --force")
    r.add_argument("--force", action="store_true",
                   help="write into a non-empty --out (files of the same names are replaced)")
    r.add_argument("--fail-on-divergence", action="store_true",
                   help="exit 1 when the run diverged (default: a divergence is a result, "
                   "reported with status 'diverged' and exit 0)")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key (repeatable); see --show-config")
    r.add_argument("--dtype", default="float64", choices=["float32", "float64"])
    r.add_argument("--device", default="cpu", help="cpu or cuda")
    r.add_argument("--seed", type=int, default=None)
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    add_threads_argument(r)
    r.add_argument("--show-config", action="store_true",
                   help="print every config key with its default, meaning and unit, and exit")
    r.set_defaults(func=_cmd_run)
    for register in _extra_commands():
        register(sub)
    return p


def _extra_commands():
    """Sub-commands contributed by other modules (datasets, training, sweeps)."""
    import importlib

    out = []
    for mod in ("torchdnn.data.cli", "torchdnn.training.cli", "torchdnn.runner.sweep_cli",
                "torchdnn.export_cli"):
        try:
            out.append(importlib.import_module(mod).register)
        except ModuleNotFoundError as exc:
            if exc.name != mod:
                raise
    return out


@contextlib.contextmanager
def _library_warnings(command: str):
    """While a command runs, the library's own warnings (classes defined in ``torchdnn``)
    print as ``torchdnn COMMAND: warning: message``, without Python's file:line prefix;
    every other warning shows as Python shows it."""
    import warnings

    default = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if category.__module__.startswith("torchdnn"):
            print(f"torchdnn {command}: warning: {message}", file=file or sys.stderr)
        else:
            default(message, category, filename, lineno, file, line)

    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = default


def main(argv: list[str] | None = None) -> int:
    from torchdnn import interrupts

    args = build_parser().parse_args(argv)
    installed = interrupts.install()
    try:
        with _library_warnings(args.command):
            code = _main(args)
    finally:
        if installed:
            interrupts.uninstall()
        from torchdnn.io import release_locks

        release_locks()  # the output folders this command claimed
    return interrupts.exit_code() if code == interrupts.EXIT_SIGINT else code


def _main(args: argparse.Namespace) -> int:
    from torchdnn import threads

    try:
        threads.apply(getattr(args, "threads", None))
    except ValueError as exc:
        print(f"torchdnn {args.command}: error: {exc}", file=sys.stderr)
        return 2
    try:
        with threads.thread_write_errors() as failed:  # e.g. a logger's writer thread
            code = args.func(args)
        if failed:  # the command's own handling did not see it: one line, exit 1
            print(f"torchdnn {args.command}: error: a background writer failed "
                  f"({failed[0].strerror or failed[0]}); the outputs are incomplete",
                  file=sys.stderr)
            return code if code else 1
        return code
    except KeyboardInterrupt:  # commands that do not handle Ctrl-C themselves
        print(f"torchdnn {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into e.g. `head`: not an error of the run
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
