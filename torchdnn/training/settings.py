"""The training config: its sections and defaults, merging a user's config over them, and the
checks of every hyperparameter (errors name the key; see :mod:`torchdnn.training.config`)."""

from __future__ import annotations

import copy
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from torchdnn import yaml_loader
from torchdnn.validation import integer, nonnegative, real

#: the MLP baseline's own optimiser and size (measured on the Van der Pol split: lr 0.01
#: and ~45 epochs reach 80-88 % fit; the DNN's lr 0.05 gave 74.5 %)
MLP_DEFAULTS: dict[str, Any] = {"lr": 1e-2, "max_epochs": 45, "max_steps": -1, "patience": 10,
                                "weight_decay": 0.0, "scheduler": "none",
                                "gradient_clip_val": 1.0, "hidden": 32, "depth": 2,
                                "batch_size": None}

DEFAULTS: dict[str, Any] = {
    "dataset": {"recipe": None, "dir": None},
    "model": {"kind": "dnn", "A": -2.0, "input_mode": "direct", "input_matrix": None,
              "sigma": None, "phi": None, "series_parallel": False, "k": None,
              "V_init": "random", "V_scale": 1.0, "hidden": 32, "depth": 2,
              "target": None, "kwargs": {}},
    "observe": {"C": None, "samples": 5},
    "windows": {"length": 20, "stride": 10, "batch_size": 32},
    "train": {"mode": "free-run", "method": "rk4", "substeps": 1, "adjoint": False,
              "loss": "mse", "lr": 1e-2, "weight_decay": 0.0, "scheduler": "none",
              "max_epochs": 20, "max_steps": -1, "gradient_clip_val": 1.0, "patience": 10,
              "seed": 0, "figure_every": 5, "resume": None, "accelerator": "auto",
              "devices": 1, "strategy": "auto", "num_nodes": 1, "precision": "64",
              "limit_train_batches": None, "loggers": ["tensorboard"], "callbacks": []},
    "eval": {"baselines": ["linear", "mlp"], "mlp": MLP_DEFAULTS},
    "name": "dnn",
    "out": "runs/train",
}

#: mappings that are values, not sections (not merged key by key)
_LEAVES = ("kwargs",)
PRECISIONS = {"64": torch.float64, "32": torch.float32}
MODEL_KINDS = ("dnn", "multilayer", "mlp", "custom")  # model.kind (build_model)
BASELINES = ("linear", "mlp")  # eval.baselines (evaluate_from_config)
ACCELERATORS = ("auto", "cpu", "gpu", "cuda", "mps")


def merge_config(user: Mapping[str, Any] | None, defaults: Mapping[str, Any] = DEFAULTS,
                 prefix: str = "") -> dict[str, Any]:
    """``defaults`` updated by ``user``; unknown keys raise a ``ValueError`` naming them."""
    out = copy.deepcopy(dict(defaults))
    for k, v in (user or {}).items():
        if k not in out:
            raise ValueError(f"{prefix}{k}: unknown config key; valid: {sorted(out)}")
        if isinstance(out[k], dict) and k not in _LEAVES:
            if not isinstance(v, Mapping):
                raise ValueError(f"{prefix}{k}: expected a mapping, got {v!r}")
            out[k] = merge_config(v, out[k], f"{prefix}{k}.")
        else:
            out[k] = copy.deepcopy(v)
    return out


def validate_optimiser(sec: Mapping[str, Any], prefix: str) -> None:
    """Learning rate, decay, epochs, steps, patience, clipping of one model's settings."""
    real(f"{prefix}lr", sec["lr"], positive=True)
    nonnegative(f"{prefix}weight_decay", sec["weight_decay"])
    integer(f"{prefix}max_epochs", sec["max_epochs"], 1)
    integer(f"{prefix}max_steps", sec["max_steps"], 1, allow=(-1,))
    integer(f"{prefix}patience", sec["patience"], 0)
    if sec["gradient_clip_val"] is not None:
        nonnegative(f"{prefix}gradient_clip_val", sec["gradient_clip_val"])
    if sec["scheduler"] not in ("none", "cosine", "plateau"):
        raise ValueError(f"{prefix}scheduler: expected none, cosine or plateau, "
                         f"got {sec['scheduler']!r}")


def validate_names(cfg: Mapping[str, Any]) -> None:
    """``name``: a non-empty folder name (a string without '/'); ``out``: a path string."""
    from torchdnn.validation import excerpt

    name = cfg.get("name")
    if not isinstance(name, str) or not name.strip() or name in (".", "..") or \
            "/" in name or "\\" in name or "\0" in name:
        raise ValueError(f"name: expected a non-empty folder name (a string without '/'), "
                         f"got {excerpt(name)} ({type(name).__name__})")
    if cfg.get("out") is not None and not isinstance(cfg["out"], str):
        raise ValueError(f"out: expected a folder path (a string), got {excerpt(cfg['out'])} "
                         f"({type(cfg['out']).__name__})")


def validate_config(cfg: Mapping[str, Any]) -> None:
    """Check every training hyperparameter up front (errors name the key)."""
    validate_names(cfg)
    tc, w, mc = cfg["train"], cfg["windows"], cfg["model"]
    validate_optimiser(tc, "train.")
    integer("train.substeps", tc["substeps"], 1)
    integer("train.seed", tc["seed"], 0)
    integer("train.figure_every", tc["figure_every"], 0)
    integer("train.num_nodes", tc["num_nodes"], 1)
    if tc["devices"] != "auto":
        integer("train.devices", tc["devices"], 1)
    if tc["limit_train_batches"] is not None:
        real("train.limit_train_batches", tc["limit_train_batches"], positive=True)
    if str(tc["precision"]) not in PRECISIONS:
        raise ValueError(f"train.precision: expected 64 or 32, got {tc['precision']!r}")
    acc = tc["accelerator"]
    if acc not in ACCELERATORS:
        raise ValueError(f"train.accelerator: expected one of {ACCELERATORS}, got {acc!r}")
    if acc in ("gpu", "cuda") and not torch.cuda.is_available():
        raise ValueError(f"train.accelerator={acc}: CUDA is not available on this machine "
                         "(use auto or cpu)")
    if acc == "mps" and not torch.backends.mps.is_available():
        raise ValueError("train.accelerator=mps: MPS is not available on this machine")
    if not isinstance(tc["strategy"], str):
        raise ValueError(f"train.strategy: expected a Lightning strategy name, got "
                         f"{tc['strategy']!r}")
    for key in ("loggers", "callbacks"):
        if not isinstance(tc[key], list):
            raise ValueError(f"train.{key}: expected a list, got {tc[key]!r}")
    if tc["mode"] not in ("free-run", "series-parallel"):
        raise ValueError(f"train.mode: expected free-run or series-parallel, got {tc['mode']!r}")
    integer("windows.length", w["length"], 1)
    integer("windows.batch_size", w["batch_size"], 1)
    if w["stride"] is not None:
        integer("windows.stride", w["stride"], 1)
    if mc["k"] is not None:
        integer("model.k", mc["k"], 1)
    nonnegative("model.V_scale", mc["V_scale"])
    if mc["V_init"] not in ("random", "identity"):
        raise ValueError(f"model.V_init: expected random or identity, got {mc['V_init']!r}")
    if mc["kind"] not in MODEL_KINDS:
        raise ValueError(f"model.kind: expected one of {', '.join(MODEL_KINDS)}, "
                         f"got {mc['kind']!r}")
    unknown = [b for b in cfg["eval"]["baselines"] if b not in BASELINES]
    if unknown:  # before training, not when the evaluation after it reaches them
        raise ValueError(f"eval.baselines: unknown baseline {unknown[0]!r}; valid: "
                         f"{', '.join(BASELINES)}")
    mlp = cfg["eval"]["mlp"]
    validate_optimiser(mlp, "eval.mlp.")
    integer("eval.mlp.hidden", mlp["hidden"], 1)
    if mlp["batch_size"] is not None:
        integer("eval.mlp.batch_size", mlp["batch_size"], 1)
    integer("eval.mlp.depth", mlp["depth"], 1)
    ob = cfg["observe"]
    integer("observe.samples", ob["samples"], 1)
    if ob["C"] is not None and ob["samples"] > w["length"]:
        raise ValueError(f"observe.samples: the encoder reads {ob['samples']} samples, "
                         f"more than a window's {w['length']} + 1")


def load_config(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.exists():
        raise ValueError(f"config: no such file {path}")
    try:
        raw = yaml_loader.safe_load(path.read_text()) or {}
    except yaml_loader.YAMLError as exc:
        raise ValueError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    cfg = merge_config(raw)
    ds = cfg["dataset"]
    anchor = ds["recipe"] if isinstance(ds["recipe"], str) else ds["dir"]
    if anchor is not None and not Path(anchor).exists():
        # relative to the working dir, else to the config's folder or its parents
        for base in (path.parent, path.parent.parent, path.parent.parent.parent):
            if (base / anchor).exists():
                for key in ("recipe", "dir"):
                    v = ds[key]
                    if isinstance(v, str) and not Path(v).is_absolute():
                        ds[key] = str(base / v)
                break
    return cfg


def mlp_config(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The MLP baseline's training config: its own optimiser settings and batch size
    (``eval.mlp``; ``batch_size: null`` = the main model's); solver, seed, precision,
    hardware and windows as the main model's."""
    mcfg = merge_config(cfg)
    own = mcfg["eval"]["mlp"]
    mcfg["name"] = "mlp"
    mcfg["model"] = merge_config({"kind": "mlp", "hidden": own["hidden"], "depth": own["depth"]},
                                 DEFAULTS["model"])
    mcfg["train"]["mode"] = "free-run"
    mcfg["train"]["resume"] = None
    mcfg["train"]["callbacks"] = []
    for k in ("lr", "max_epochs", "max_steps", "patience", "weight_decay", "scheduler",
              "gradient_clip_val"):
        mcfg["train"][k] = own[k]
    if own["batch_size"] is not None:
        mcfg["windows"]["batch_size"] = own["batch_size"]
    return mcfg
