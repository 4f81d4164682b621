"""``torchdnn train CONFIG`` and ``torchdnn eval CONFIG|MODEL_DIR|CKPT``.

Exit codes: 0 done, 2 bad input (a one-line error naming the key or file), 130 Ctrl-C,
143 SIGTERM (``model.json`` then says ``"status": "interrupted"``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _overrides(cfg: dict, items: list[str]) -> dict:
    """``section.key=value`` (YAML value) into the nested config (``eval.mlp.lr=...``)."""
    from torchdnn import yaml_loader
    from torchdnn.validation import excerpt

    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or "." not in key:
            raise ValueError(f"--set {item!r}: expected section.key=value")
        *path, k = key.split(".")
        node = cfg
        for part in path:
            if not isinstance(node, dict) or part not in node or not isinstance(node[part], dict):
                raise ValueError(f"--set {key}: unknown config key")
            node = node[part]
        if k not in node:
            raise ValueError(f"--set {key}: unknown config key; valid: {sorted(node)}")
        if not raw.strip():  # YAML reads "" as null: no silent "unset"
            raise ValueError(f"--set {key}=: empty value; write null for none")
        try:
            node[k] = yaml_loader.safe_load(raw)
        except yaml_loader.YAMLError as exc:
            raise ValueError(f"--set {key}: cannot parse value {excerpt(raw)}: {exc}") from None
    return cfg


def _cmd_train(args: argparse.Namespace) -> int:
    from torchdnn.training.config import evaluate_from_config
    from torchdnn.training.models import get_dataset, require_split
    from torchdnn.training.settings import load_config, validate_config
    from torchdnn.training.trainer import TrainingInterrupted, train_from_config

    try:
        cfg = _overrides(load_config(args.config), args.set)
        if args.out:
            cfg["out"] = args.out
        if args.resume:
            cfg["train"]["resume"] = args.resume
        validate_config(cfg)
        if args.eval:  # the report's test split, checked before training
            require_split(get_dataset(cfg), "test", "--eval scores the test split")
        res = train_from_config(cfg, progress=not args.quiet, force=args.force)
        print(f"wrote {res['dir']}: {json.dumps(res['summary'])}")
        if args.eval:
            ev = evaluate_from_config(cfg, progress=not args.quiet)
            _print_report(ev["report"], ev["report_dir"])
    except TrainingInterrupted as exc:
        print(f"torchdnn train: interrupted: {exc.message}", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("torchdnn train: interrupted (Ctrl-C) before training started; nothing written",
              file=sys.stderr)
        return 130
    except ValueError as exc:
        print(f"torchdnn train: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # writing failed (disk full, permission lost)
        print(f"torchdnn train: error: writing failed ({exc.strerror or exc}: "
              f"{getattr(exc, 'filename', None) or '?'}); the model folder is incomplete",
              file=sys.stderr)
        return 1
    return 0


def _print_report(rep: dict, where) -> None:
    print(f"scored: {rep.get('weights', '?')}")
    print(f"test split of {rep['dataset']} ({rep['n_trajectories']} trajectories, free run):")
    for name, m in rep["models"].items():
        fits = ", ".join(f"{k}={v:.1f}%" for k, v in m.items() if k.startswith("fit_"))
        print(f"  {name:<8} {fits}  parameters={m.get('parameters', '?')}  "
              f"diverged={m['diverged']}")
    print(f"report: {Path(where) / 'eval_report.json'}")


def _fresh(base: Path) -> Path:
    """``base`` if absent or empty, else ``base-2``, ``base-3``, ... (never overwrite)."""
    cand, i = base, 1
    while cand.exists() and (not cand.is_dir() or any(cand.iterdir())):
        i += 1
        cand = base.with_name(f"{base.name}-{i}")
    return cand


def _cmd_eval(args: argparse.Namespace) -> int:
    from torchdnn.io import prepare_output_dir
    from torchdnn.training.config import evaluate_from_config
    from torchdnn.training.models import describe_weights, load_trained
    from torchdnn.training.settings import load_config, merge_config

    try:
        path = Path(args.target)
        if path.suffix in (".yaml", ".yml"):
            cfg = _overrides(load_config(path), args.set)
            from torchdnn.training.settings import validate_names

            validate_names(cfg)
            mdir = Path(cfg["out"]) / cfg["name"]
            target = mdir
        else:
            target = path
            mdir = path if path.is_dir() else (path.parent.parent if path.suffix == ".ckpt"
                                               else path.parent)
            cfg = None
        if not target.exists():
            raise ValueError(f"{target}: no such model folder or file")
        model, meta = load_trained(target)
        which = describe_weights(meta)
        tag = Path(meta["weights_file"]).stem if Path(meta["weights_file"]).suffix == ".ckpt" \
            else "best"
        if cfg is None:  # a model folder, model.pt or checkpoint: config from model.json
            cfg = merge_config({"dataset": {"recipe": None, "dir": meta["dataset"]["path"]},
                                "model": meta["model"], "windows": meta["windows"],
                                "train": meta["train"] | {"resume": None},
                                "observe": meta.get("observe", {"C": None, "samples": 5}),
                                "eval": {"baselines": ["linear"]}, "name": meta["name"],
                                "out": str(mdir.parent)})
            cfg = _overrides(cfg, args.set)
        if args.out:
            rdir = prepare_output_dir(args.out, force=args.force)
        else:  # next to the training outputs, never over what `train --eval` wrote
            rdir = prepare_output_dir(_fresh(mdir.parent / f"eval-{meta['name']}-{tag}"))
        print(f"scoring {which}")
        ev = evaluate_from_config(cfg, out=mdir.parent, progress=not args.quiet,
                                  models={meta["name"]: model}, report_dir=rdir, weights=which)
        _print_report(ev["report"], rdir)
    except KeyboardInterrupt:
        print("torchdnn eval: interrupted (Ctrl-C); no report written", file=sys.stderr)
        return 130
    except (ValueError, OSError) as exc:
        print(f"torchdnn eval: error: {exc}", file=sys.stderr)
        return 2
    return 0


def register(subparsers) -> None:
    from torchdnn.arguments import add_threads_argument

    t = subparsers.add_parser("train", help="train an identifier from a YAML config")
    t.add_argument("config")
    t.add_argument("--out", default=None, help="output folder (default: the config's out)")
    t.add_argument("--resume", default=None, help="checkpoint to resume from, or 'last'")
    t.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    t.add_argument("--eval", action="store_true", help="evaluate on the test split afterwards")
    t.add_argument("--force", action="store_true",
                   help="train into a non-empty model folder (its old checkpoints/logs go)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    add_threads_argument(t)
    t.set_defaults(func=_cmd_train)
    e = subparsers.add_parser(
        "eval", help="free-run test-split report vs baselines (default: the best checkpoint, "
                     "as `train --eval`; name a .ckpt for another)")
    e.add_argument("target", help="config YAML, or a trained model folder / model.pt / .ckpt")
    e.add_argument("--out", default=None,
                   help="report folder (default: a fresh OUT/eval-<name>-<weights>)")
    e.add_argument("--force", action="store_true", help="write into a non-empty --out")
    e.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    e.add_argument("--quiet", action="store_true")
    add_threads_argument(e)
    e.set_defaults(func=_cmd_eval)
    _register_fit(subparsers)


def _cmd_fit(args: argparse.Namespace) -> int:
    from torchdnn.data.generate import DatasetError
    from torchdnn.io import OutputDirError, OutputExistsError
    from torchdnn.training.fit import fit_dataset
    from torchdnn.training.trainer import TrainingInterrupted

    try:
        met = fit_dataset(args.data, args.out, model=args.model, hidden=args.hidden,
                          epochs=args.epochs, online=args.online, seed=args.seed,
                          force=args.force, progress=not args.quiet, budget=args.budget,
                          substeps=args.substeps, init_samples=args.init_samples,
                          window=args.window)
    except TrainingInterrupted as exc:  # fit has no --resume: say so, not train's hint
        status = exc.model_dir / "model.json"
        print(f"torchdnn fit: interrupted: training of {exc.model_dir.name!r} stopped at step "
              f"{exc.step}; no trained model and no metrics.json written ({status} says "
              f"status interrupted); fit does not resume: rerun it with --force into "
              f"{args.out}", file=sys.stderr)
        return 130
    except (ValueError, DatasetError, OutputExistsError, OutputDirError,
            NotADirectoryError) as exc:
        print(f"torchdnn fit: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # writing failed (disk full, permission lost): no metrics.json
        print(f"torchdnn fit: error: writing into {args.out} failed "
              f"({exc.strerror or exc}); no metrics.json written, the run is incomplete",
              file=sys.stderr)
        return 1
    if "scored_split" in met:  # input-output records: a latent state
        from torchdnn.training.latent_fit import summary_lines

        print("\n".join(summary_lines(args.out, met)))
        return 0
    print(f"wrote {args.out} ({met['seconds']:.0f} s); held-out free-run fit on "
          f"{met['test_runs']} test trajectories (100 (1 - |y - y_hat| / |y - mean y|), mean "
          "over outputs):")
    for k, v in met.items():
        if k.startswith("fit_percent_"):
            print(f"  {k.removeprefix('fit_percent_'):<7} {v:6.1f} %")
    if "online" in met:
        on = met["online"]
        sel = on.get("gain_selection")
        if sel is not None:
            print(f"gain K1 = {sel['chosen_K1']:g} chosen on the training runs" if
                  sel["learning"] else "learning off: every gain tried made the replay on "
                  "the training runs worse than the initial model (online.json: tried)")
        print(f"on-line {on['law']} law on the recorded {on['split']} runs, RMS x_hat - x:")
        for r in on["rms_over_time"]:
            print(f"  t {r['t_from']:8.3g} .. {r['t_to']:8.3g} s   {r['rms']:.4g}")
    return 0


def _register_fit(subparsers) -> None:
    f = subparsers.add_parser(
        "fit", help="identify DNN / MLP / linear models from a dataset folder",
        description="Train the identifiers on DATA_DIR (from `torchdnn dataset import` or "
                    "`torchdnn generate`) with the Lightning pipeline and score them in "
                    "free run on the test runs: OUT/metrics.json (fit_percent_<model>), "
                    "OUT/test_run<i>.png, checkpoints and TensorBoard logs (OUT/tb).")
    f.add_argument("data", metavar="DATA_DIR")
    f.add_argument("--out", required=True, metavar="DIR", help="output folder (new or empty "
                   "unless --force)")
    f.add_argument("--model", default="all", choices=["dnn", "mlp", "linear", "all"])
    f.add_argument("--hidden", type=int, default=None, metavar="K",
                   help="hidden width of the DNN (default 64)")
    f.add_argument("--epochs", type=int, default=None, metavar="N",
                   help="training epochs of the DNN and the MLP (default 20)")
    f.add_argument("--online", default=None, choices=["riccati", "sliding", "observer"],
                   help="also run this on-line learning law on the recorded test runs "
                        "(observer: input-output datasets, the trained model as a DNN "
                        "observer from a wrong initial state)")
    f.add_argument("--budget", type=float, default=None, metavar="S",
                   help="input-output datasets: wall-time budget of the fit, all models "
                        "(default 100)")
    f.add_argument("--substeps", type=int, default=None, metavar="N",
                   help="input-output datasets: RK4 steps per sample (default: chosen from "
                        "the linear model's fastest mode; too few is refused)")
    f.add_argument("--init-samples", type=int, default=None, metavar="K",
                   help="input-output datasets: the initial state of every scored record is "
                        "estimated from its first K samples (default 20)")
    f.add_argument("--window", type=int, default=None, metavar="SAMPLES",
                   help="input-output datasets: training window length (default 64)")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--force", action="store_true", help="write into a non-empty --out")
    f.add_argument("--quiet", action="store_true", help="no progress bar")
    f.set_defaults(func=_cmd_fit)
