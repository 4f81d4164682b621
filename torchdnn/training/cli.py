"""``torchdnn train CONFIG`` and ``torchdnn eval CONFIG|MODEL_DIR|CKPT``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _overrides(cfg: dict, items: list[str]) -> dict:
    """``section.key=value`` (YAML value) into the nested config."""
    import yaml

    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or "." not in key:
            raise ValueError(f"--set {item!r}: expected section.key=value")
        sec, k = key.split(".", 1)
        if sec not in cfg or not isinstance(cfg[sec], dict) or k not in cfg[sec]:
            raise ValueError(f"--set {key}: unknown config key")
        cfg[sec][k] = yaml.safe_load(raw)
    return cfg


def _cmd_train(args: argparse.Namespace) -> int:
    from torchdnn.training.config import evaluate_from_config, load_config, train_from_config

    try:
        cfg = _overrides(load_config(args.config), args.set)
        if args.out:
            cfg["out"] = args.out
        if args.resume:
            cfg["train"]["resume"] = args.resume
        res = train_from_config(cfg, progress=not args.quiet)
        print(f"wrote {res['dir']}: {json.dumps(res['summary'])}")
        if args.eval:
            rep = evaluate_from_config(cfg, progress=not args.quiet)["report"]
            _print_report(rep)
    except ValueError as exc:
        print(f"torchdnn train: error: {exc}", file=sys.stderr)
        return 2
    return 0


def _print_report(rep: dict) -> None:
    print(f"test split of {rep['dataset']} ({rep['n_trajectories']} trajectories, free run):")
    for name, m in rep["models"].items():
        fits = ", ".join(f"{k}={v:.1f}%" for k, v in m.items() if k.startswith("fit_"))
        print(f"  {name:<8} {fits}  diverged={m['diverged']}")


def _cmd_eval(args: argparse.Namespace) -> int:
    from torchdnn.training.config import evaluate_from_config, load_config, load_trained

    try:
        path = Path(args.target)
        if path.suffix in (".yaml", ".yml"):
            cfg = _overrides(load_config(path), args.set)
            if args.out:
                cfg["out"] = args.out
        else:  # a model folder, model.pt or checkpoint: rebuild the config from model.json
            model, meta = load_trained(path)
            mdir = path if path.is_dir() else (path.parent.parent if path.suffix == ".ckpt"
                                               else path.parent)
            cfg = {"dataset": {"recipe": None, "dir": meta["dataset"]["path"]},
                   "model": meta["model"], "windows": meta["windows"], "train": meta["train"],
                   "name": meta["name"], "out": args.out or str(mdir.parent)}
            cfg["eval"] = {"baselines": ["linear"]}
            rep = evaluate_from_config(cfg, progress=not args.quiet,
                                       models={meta["name"]: model})["report"]
            _print_report(rep)
            return 0
        _print_report(evaluate_from_config(cfg, progress=not args.quiet)["report"])
    except ValueError as exc:
        print(f"torchdnn eval: error: {exc}", file=sys.stderr)
        return 2
    return 0


def register(subparsers) -> None:
    t = subparsers.add_parser("train", help="train an identifier from a YAML config")
    t.add_argument("config")
    t.add_argument("--out", default=None, help="output folder (default: the config's out)")
    t.add_argument("--resume", default=None, help="checkpoint to resume from, or 'last'")
    t.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    t.add_argument("--eval", action="store_true", help="evaluate on the test split afterwards")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=_cmd_train)
    e = subparsers.add_parser("eval", help="free-run test-split report vs baselines")
    e.add_argument("target", help="config YAML, or a trained model folder / model.pt / .ckpt")
    e.add_argument("--out", default=None)
    e.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    e.add_argument("--quiet", action="store_true")
    e.set_defaults(func=_cmd_eval)
