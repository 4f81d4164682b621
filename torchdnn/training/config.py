"""YAML-driven training and evaluation (``torchdnn train CONFIG``, ``torchdnn eval``).

A config has the sections of :data:`DEFAULTS` (unknown keys are errors; every training
hyperparameter is checked by :func:`validate_config` before anything is computed).
``train`` writes::

    OUT/<name>/model.pt          plain state_dict (loads with torch.load(weights_only=True)),
                                 the best validation checkpoint's weights
    OUT/<name>/model.json        model config, sizes, normalisation, dataset, training summary,
                                 ``status`` ("ok" or "interrupted")
    OUT/<name>/checkpoints/      Lightning checkpoints (best.ckpt, last.ckpt; interrupted.ckpt
                                 after Ctrl-C) for resuming
    OUT/tb/<name>/               TensorBoard (train/val loss, learning rate, figures)
    OUT/csv/<name>/              CSV logger (``train.loggers: [tensorboard, csv]``)

``train --eval`` adds ``OUT/eval_report.json``, ``OUT/eval_test.png`` and ``OUT/tb/eval``;
a later ``torchdnn eval`` writes into a fresh ``OUT/eval-<name>-<weights>`` folder.

Models (``model.kind``): ``dnn`` (single layer, k = n, :class:`DNNIdentifier`),
``multilayer`` (hidden width ``model.k``: ``W1 sigma(V1 x_hat)`` with ``W1`` (n, k),
``V1`` (k, n), :class:`MultilayerDNN`; gradient training trains W1 and V1), ``mlp``
(:class:`MLPODE`) and ``custom``. Each baseline of the evaluation has its own optimiser
settings (``eval.mlp``), it does not inherit the DNN's ``train.lr``.
"""

from __future__ import annotations

import copy
import importlib
import json
import logging
import math
import signal
import threading
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from torchdnn import yaml_loader
from torchdnn.data.generate import LoadedDataset, ensure_dataset, load_dataset
from torchdnn.data.windows import Normalization, WindowDataModule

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
ACCELERATORS = ("auto", "cpu", "gpu", "cuda", "mps")


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C during training; ``model_dir`` holds ``model.json`` with status
    ``"interrupted"`` and ``checkpoints/interrupted.ckpt`` (resume with it)."""

    def __init__(self, message: str, model_dir: Path, step: int):
        super().__init__(message)
        self.message, self.model_dir, self.step = message, model_dir, step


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


def _int(name: str, v: Any, lo: int, allow: tuple = ()) -> int:
    if v in allow and not isinstance(v, bool):
        return v
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        extra = f" (or {', '.join(map(str, allow))})" if allow else ""
        raise ValueError(f"{name}: expected an integer >= {lo}{extra}, got {v!r}")
    return v


def _num(name: str, v: Any, *, positive: bool = False, allow_none: bool = False) -> Any:
    if v is None and allow_none:
        return v
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
            or (v <= 0 if positive else v < 0):
        what = "a finite number > 0" if positive else "a finite number >= 0"
        raise ValueError(f"{name}: expected {what}, got {v!r}")
    return v


def validate_optimiser(sec: Mapping[str, Any], prefix: str) -> None:
    """Learning rate, decay, epochs, steps, patience, clipping of one model's settings."""
    _num(f"{prefix}lr", sec["lr"], positive=True)
    _num(f"{prefix}weight_decay", sec["weight_decay"])
    _int(f"{prefix}max_epochs", sec["max_epochs"], 1)
    _int(f"{prefix}max_steps", sec["max_steps"], 1, allow=(-1,))
    _int(f"{prefix}patience", sec["patience"], 0)
    _num(f"{prefix}gradient_clip_val", sec["gradient_clip_val"], allow_none=True)
    if sec["scheduler"] not in ("none", "cosine", "plateau"):
        raise ValueError(f"{prefix}scheduler: expected none, cosine or plateau, "
                         f"got {sec['scheduler']!r}")


def validate_config(cfg: Mapping[str, Any]) -> None:
    """Check every training hyperparameter up front (errors name the key)."""
    tc, w, mc = cfg["train"], cfg["windows"], cfg["model"]
    validate_optimiser(tc, "train.")
    _int("train.substeps", tc["substeps"], 1)
    _int("train.seed", tc["seed"], 0)
    _int("train.figure_every", tc["figure_every"], 0)
    _int("train.num_nodes", tc["num_nodes"], 1)
    if tc["devices"] != "auto":
        _int("train.devices", tc["devices"], 1)
    if tc["limit_train_batches"] is not None:
        _num("train.limit_train_batches", tc["limit_train_batches"], positive=True)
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
    _int("windows.length", w["length"], 1)
    _int("windows.batch_size", w["batch_size"], 1)
    if w["stride"] is not None:
        _int("windows.stride", w["stride"], 1)
    if mc["k"] is not None:
        _int("model.k", mc["k"], 1)
    _num("model.V_scale", mc["V_scale"])
    if mc["V_init"] not in ("random", "identity"):
        raise ValueError(f"model.V_init: expected random or identity, got {mc['V_init']!r}")
    mlp = cfg["eval"]["mlp"]
    validate_optimiser(mlp, "eval.mlp.")
    _int("eval.mlp.hidden", mlp["hidden"], 1)
    if mlp["batch_size"] is not None:
        _int("eval.mlp.batch_size", mlp["batch_size"], 1)
    _int("eval.mlp.depth", mlp["depth"], 1)
    ob = cfg["observe"]
    _int("observe.samples", ob["samples"], 1)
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


def get_dataset(cfg: Mapping[str, Any], progress: bool = False) -> LoadedDataset:
    ds = cfg["dataset"]
    if ds["recipe"] is not None:
        from torchdnn.data.recipe import as_recipe

        recipe = as_recipe(ds["recipe"])
        return ensure_dataset(recipe, ds["dir"] or Path("datasets") / "generated" / recipe.name)
    if ds["dir"] is None:
        raise ValueError("dataset: give dataset.recipe (YAML or mapping) or dataset.dir")
    return load_dataset(ds["dir"])


def require_split(ds: LoadedDataset, split: str, why: str) -> None:
    """A ``ValueError`` naming the split when ``ds`` has no trajectory in it (a small
    ``n_trajectories``: the split fractions round down)."""
    counts = ds.manifest.get("splits", {})
    if not counts.get(split, len(ds[split]["y"])):
        raise ValueError(f"dataset {ds.path}: the {split} split is empty ({counts}) and {why}; "
                         f"raise the recipe's n_trajectories (each split gets floor(fraction "
                         f"x n_trajectories)) or its split.{split}")


def observation_matrix(cfg: Mapping[str, Any], ds: LoadedDataset):
    """``C`` (p, n) of a partial measurement, or ``None`` (full state, p = n)."""
    n, p = ds.manifest["n"], ds.manifest["p"]
    C = cfg["observe"]["C"]
    if C is None:
        if p != n:
            raise ValueError(f"observe.C: the dataset measures p = {p} < n = {n} outputs; give "
                             f"the output matrix C ({p}, {n}) of y = C x")
        return None
    C = torch.as_tensor(C, dtype=torch.float64)
    if C.dim() != 2 or C.shape[1] != n or C.shape[0] not in (p, *(range(1, n + 1)
                                                                  if p == n else ())):
        raise ValueError(f"observe.C: expected shape (p, {n}) with p = {p} (or p <= {n} "
                         f"outputs taken from a full-state dataset), got {tuple(C.shape)}")
    return C


def observed_dataset(ds: LoadedDataset, C) -> LoadedDataset:
    """The dataset as seen through ``y = C y_full`` (a full-state dataset, p = n, with a
    partial measurement applied); ``x`` (true states) is kept for diagnostics."""
    import numpy as np

    if ds.manifest["p"] != ds.manifest["n"] or C.shape[0] == ds.manifest["p"] and \
            torch.equal(C, torch.eye(C.shape[0], dtype=C.dtype)):
        return ds
    Cn = C.numpy()
    splits = {k: dict(v) | {"y": np.einsum("ntp,qp->ntq", v["y"], Cn)}
              for k, v in ds.splits.items()}
    manifest = copy.deepcopy(ds.manifest) | {"p": int(C.shape[0])}
    return LoadedDataset(ds.path, manifest, splits)


def build_model(mcfg: Mapping[str, Any], n: int, m: int, norm: Normalization | None = None,
                *, series_parallel: bool | None = None, seed: int = 0) -> nn.Module:
    """``kind``: ``dnn`` (:class:`DNNIdentifier`), ``multilayer`` (:class:`MultilayerDNN`,
    hidden width ``k``), ``mlp`` (:class:`MLPODE`) or ``custom`` (``target:
    "module:Class"`` built with ``kwargs`` plus ``n``, ``m``).

    Multilayer with ``V_init: random``: ``V1 = V_scale * N(0, 1) / sqrt(n) / s_x`` (k, n)
    (``s_x``: the training-split std per state, so ``V1 x`` is O(V_scale)), seeded by
    ``seed``; ``W1 = 0``. Random, because with ``V1 = I`` padded by zero rows (k > n) the
    extra units sit at a saddle (zero feature and zero gradient)."""
    mcfg = merge_config(mcfg, DEFAULTS["model"], "model.")
    sp = mcfg["series_parallel"] if series_parallel is None else series_parallel
    kind = mcfg["kind"]
    kw = {k: mcfg[k] for k in ("sigma", "phi", "input_matrix") if mcfg[k] is not None}
    if kind == "dnn":
        from torchdnn.identifiers.dnn import DNNIdentifier

        if mcfg["k"] not in (None, n):
            raise ValueError(f"model.k: the single-layer dnn has k = n = {n}; use "
                             "kind: multilayer for another hidden width")
        return DNNIdentifier(n, m, A=mcfg["A"], input_mode=mcfg["input_mode"],
                             series_parallel=sp, **kw, **mcfg["kwargs"])
    if kind == "multilayer":
        from torchdnn.identifiers.multilayer import MultilayerDNN

        k = n if mcfg["k"] is None else int(mcfg["k"])
        extra = dict(mcfg["kwargs"])
        if "V1" not in extra and mcfg["V_init"] == "random":
            g = torch.Generator().manual_seed(int(seed))
            s = norm.y_std if norm is not None and norm.y_std.shape[0] == n else \
                torch.ones(n, dtype=torch.float64)
            extra["V1"] = (float(mcfg["V_scale"]) / math.sqrt(n)) * torch.randn(
                k, n, generator=g, dtype=torch.float64) / s
        return MultilayerDNN(n, m, k=k, A=mcfg["A"], input_mode=mcfg["input_mode"],
                             series_parallel=sp, **kw, **extra)
    if kind == "mlp":
        from torchdnn.training.baselines import MLPODE

        if norm is not None and norm.y_std.shape[0] != n:
            norm = None  # partial observation: the state is not measured, no statistics
        return MLPODE(n, m, mcfg["hidden"], mcfg["depth"], series_parallel=sp, norm=norm)
    if kind == "custom":
        if not mcfg["target"] or ":" not in mcfg["target"]:
            raise ValueError("model.target: expected 'package.module:ClassName'")
        return _import(mcfg["target"], "model.target")(n, m, **mcfg["kwargs"]).double()
    raise ValueError(f"model.kind: expected dnn, multilayer, mlp or custom, got {kind!r}")


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters (the encoder of a partially observed model included)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def _import(target: str, what: str):
    mod, _, cls = target.partition(":")
    try:
        return getattr(importlib.import_module(mod), cls)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"{what}: cannot import {target!r} ({exc})") from None


def build_model_for(cfg: Mapping[str, Any], ds: LoadedDataset, norm: Normalization | None,
                    C=None, *, series_parallel: bool | None = None) -> nn.Module:
    """:func:`build_model` for dataset ``ds``, wrapped in :class:`ObservedIdentifier` when
    only ``y = C x`` (p < n) is measured."""
    n, m = ds.manifest["n"], ds.manifest["m"]
    model = build_model(cfg["model"], n, m, norm, series_parallel=series_parallel,
                        seed=cfg["train"]["seed"])
    if C is None:
        return model
    from torchdnn.training.module import ObservedIdentifier

    if getattr(model, "series_parallel", False):
        raise ValueError("train.mode: series-parallel training reads the full state; with a "
                         "partial measurement (observe.C) use free-run")
    return ObservedIdentifier(model, C, cfg["observe"]["samples"], norm)


def _quiet_lightning() -> None:
    for name in ("lightning.pytorch", "lightning.fabric", "lightning"):
        logging.getLogger(name).setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", message=".*LeafSpec.*")
    warnings.filterwarnings("ignore", message=".*does not have many workers.*")
    warnings.filterwarnings("ignore", message=".*GPU available but not used.*")


def _loggers(tc: Mapping[str, Any], out: Path, name: str) -> list:
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    found = []
    for spec in tc["loggers"]:
        if spec == "tensorboard":
            found.append(TensorBoardLogger(save_dir=str(out), name="tb", version=name,
                                           default_hp_metric=False))
        elif spec == "csv":
            found.append(CSVLogger(save_dir=str(out), name="csv", version=name))
        elif isinstance(spec, Mapping) and "target" in spec:
            found.append(_import(spec["target"], "train.loggers")(**spec.get("kwargs", {})))
        else:
            raise ValueError(f"train.loggers: expected 'tensorboard', 'csv' or "
                             f"{{target: 'module:Class', kwargs: {{...}}}}, got {spec!r}")
    return found


def _user_callbacks(tc: Mapping[str, Any]) -> list:
    found = []
    for spec in tc["callbacks"]:
        if not isinstance(spec, Mapping) or "target" not in spec:
            raise ValueError(f"train.callbacks: expected {{target: 'module:Class', kwargs: "
                             f"{{...}}}}, got {spec!r}")
        unknown = set(spec) - {"target", "kwargs"}
        if unknown:
            raise ValueError(f"train.callbacks: unknown key {sorted(unknown)[0]!r} in {spec!r}")
        try:
            found.append(_import(spec["target"], "train.callbacks")(**spec.get("kwargs", {})))
        except TypeError as exc:
            raise ValueError(f"train.callbacks {spec['target']}: {exc}") from None
    return found


def read_checkpoint(path: str | Path, what: str = "checkpoint") -> dict[str, Any]:
    """A Lightning checkpoint loaded with ``weights_only=True``; a missing, empty,
    truncated or corrupt file is a one-line ``ValueError`` naming it."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{what} {path}: no such file")
    if path.stat().st_size == 0:
        raise ValueError(f"{what} {path}: empty file")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises RuntimeError, UnpicklingError, EOFError, ...
        raise ValueError(f"{what} {path}: not a readable PyTorch file (truncated or corrupt; "
                         f"{type(exc).__name__})") from None
    if not isinstance(ck, dict) or "state_dict" not in ck or "global_step" not in ck:
        raise ValueError(f"{what} {path}: not a Lightning training checkpoint (no state_dict "
                         "or global_step)")
    return ck


def _resume_path(tc: Mapping[str, Any], mdir: Path, module: nn.Module) -> str | None:
    resume = tc["resume"]
    if resume is None:
        return None
    path = mdir / "checkpoints" / "last.ckpt" if resume == "last" else Path(resume)
    if not path.is_file():
        raise ValueError(f"train.resume: no checkpoint {path} (train once without --resume, or "
                         "name an existing .ckpt)")
    ck = read_checkpoint(path, "train.resume")
    want, got = set(module.state_dict()), set(ck["state_dict"])
    if want != got:
        diff = sorted(want ^ got)[:3]
        raise ValueError(f"train.resume {path}: its weights do not match this model "
                         f"(differing keys {diff}); was it written by another config?")
    done = int(ck.get("epoch", 0))  # Lightning resumes at this epoch
    # fewer: Lightning's raw MisconfigurationException; as many: nothing more to train
    # (the pipeline's resume of a trained model relies on that)
    if tc["max_epochs"] < done:
        raise ValueError(f"train.max_epochs={tc['max_epochs']}: the checkpoint {path} has "
                         f"already run {done} epochs; set train.max_epochs >= {done}")
    return str(path)


def _processes(tc: Mapping[str, Any]) -> int:
    dev = tc["devices"] if isinstance(tc["devices"], int) else 1
    return max(1, dev * tc["num_nodes"])


def _clean_model_dir(mdir: Path, out: Path, name: str, force: bool, resume: bool) -> None:
    """Refuse a non-empty model folder unless ``force`` (then our own old checkpoints and
    logs go, so that two runs never mix) or resuming."""
    from torchdnn.io import prepare_output_dir

    if resume:
        mdir.mkdir(parents=True, exist_ok=True)
        return
    try:
        prepare_output_dir(mdir, force=force, what="train: model folder")
    except OSError as exc:  # OutputExistsError, NotADirectoryError, unwritable
        raise ValueError(str(exc).replace("--force", "--force (or another --out / name)")) \
            from None
    if force:
        for f in [*(mdir / "checkpoints").glob("*.ckpt"), mdir / "model.pt", mdir / "model.json"]:
            f.unlink(missing_ok=True)
        for d in (out / "tb" / name, out / "csv" / name):
            for f in d.glob("*") if d.is_dir() else ():
                if f.is_file():
                    f.unlink()


def train_from_config(cfg: Mapping[str, Any], *, out: str | Path | None = None,
                      progress: bool = True, dataset: LoadedDataset | None = None,
                      force: bool = False) -> dict[str, Any]:
    """Train ``cfg['model']`` with Lightning; returns ``model``, ``module``, ``trainer``,
    ``datamodule``, ``dir`` (the model folder) and ``summary`` (also in model.json).

    ``force``: write into a non-empty model folder (its old checkpoints and logs are
    removed first). Ctrl-C raises :class:`TrainingInterrupted` after writing model.json
    with status ``"interrupted"`` (no model.pt) and ``checkpoints/interrupted.ckpt``."""
    _quiet_lightning()
    import lightning as L
    from lightning.pytorch.callbacks import (
        EarlyStopping,
        LearningRateMonitor,
        ModelCheckpoint,
    )

    from torchdnn.io import atomic_write_json
    from torchdnn.training.module import (
        FinalCheckpoint,
        IdentifierModule,
        InterruptFlag,
        epoch_progress_bar,
    )

    cfg = merge_config(cfg)
    validate_config(cfg)
    out = Path(out if out is not None else cfg["out"])
    name, tc = cfg["name"], cfg["train"]
    mdir = out / name
    _clean_model_dir(mdir, out, name, force, tc["resume"] is not None)
    ds = dataset if dataset is not None else get_dataset(cfg)
    require_split(ds, "val", "training monitors val/loss (early stopping, best checkpoint)")
    C = observation_matrix(cfg, ds)
    if C is not None:
        ds = observed_dataset(ds, C)
    torch.manual_seed(tc["seed"])
    dtype = PRECISIONS[str(tc["precision"])]
    w = cfg["windows"]
    dm = WindowDataModule(ds, length=w["length"], stride=w["stride"],
                          batch_size=w["batch_size"], seed=tc["seed"], dtype=dtype)
    n, m = ds.manifest["n"], ds.manifest["m"]
    model = build_model_for(cfg, ds, dm.norm, C,
                            series_parallel=tc["mode"] == "series-parallel")
    module = IdentifierModule(model, sample_period=ds.sample_period, y_scale=dm.norm.y_std,
                              mode=tc["mode"], method=tc["method"], substeps=tc["substeps"],
                              adjoint=tc["adjoint"], loss=tc["loss"], lr=tc["lr"],
                              weight_decay=tc["weight_decay"], scheduler=tc["scheduler"],
                              max_epochs=tc["max_epochs"], figure_every=tc["figure_every"])
    module = module.to(dtype)
    resume = _resume_path(tc, mdir, module)
    ckpt = ModelCheckpoint(dirpath=mdir / "checkpoints", filename="best", monitor="val/loss",
                           mode="min", save_last=False, save_top_k=1)
    watch = InterruptFlag(str(mdir / "checkpoints" / "interrupted.ckpt"))
    callbacks = [ckpt, LearningRateMonitor(logging_interval="epoch"), watch,
                 FinalCheckpoint(str(mdir / "checkpoints" / "last.ckpt"))]
    if tc["patience"] and tc["patience"] > 0:
        callbacks.append(EarlyStopping(monitor="val/loss", patience=tc["patience"]))
    callbacks += _user_callbacks(tc) + ([epoch_progress_bar()] if progress else [])
    n_batches = len(dm.train_dataloader())
    loggers = _loggers(tc, out, name)
    try:
        trainer = L.Trainer(
            accelerator=tc["accelerator"], devices=tc["devices"], strategy=tc["strategy"],
            num_nodes=tc["num_nodes"], max_epochs=tc["max_epochs"], max_steps=tc["max_steps"],
            gradient_clip_val=tc["gradient_clip_val"] or None,
            logger=loggers or False, callbacks=callbacks, enable_progress_bar=progress,
            enable_model_summary=False, num_sanity_val_steps=0,
            precision=f"{tc['precision']}-true",
            log_every_n_steps=max(1, min(10, n_batches // _processes(tc))),
            limit_train_batches=tc["limit_train_batches"], default_root_dir=str(mdir))
    except (ValueError, TypeError, RuntimeError) as exc:  # Lightning's checks of the options
        raise ValueError(f"train (accelerator/devices/strategy/num_nodes): {exc}") from None
    try:
        trainer.fit(module, datamodule=dm, ckpt_path=resume)
    except SystemExit:
        if not watch.interrupted:
            raise
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.default_int_handler)  # Lightning ignored it
        step = int(trainer.global_step)
        meta = _meta(cfg, ds, dm, n, m, {"global_step": step, "epochs": int(trainer.current_epoch),
                                         "interrupted_checkpoint": str(
                                             mdir / "checkpoints" / "interrupted.ckpt")})
        meta["status"] = "interrupted"
        atomic_write_json(mdir / "model.json", meta)
        raise TrainingInterrupted(
            f"training interrupted at step {step}; no trained model written; resume with "
            f"--resume {mdir / 'checkpoints' / 'interrupted.ckpt'}", mdir, step) from None
    spawned = "spawn" in tc["strategy"]  # the fit ran in child processes
    step, epochs = int(trainer.global_step), int(trainer.current_epoch)
    last = mdir / "checkpoints" / "last.ckpt"
    if spawned and last.is_file():  # the main process does not get the counters back
        ck = read_checkpoint(last, "last checkpoint")
        step, epochs = int(ck["global_step"]), int(ck["epoch"])
        module.steps_this_run = step - (read_checkpoint(resume)["global_step"] if resume else 0)
    if step == 0:
        raise ValueError("train: no optimisation step was taken (empty training split, "
                         "limit_train_batches or max_steps); nothing written as trained")
    best = ckpt.best_model_path
    best_score = ckpt.best_model_score
    if spawned and best and Path(best).is_file() and best_score is None:
        for key, state in read_checkpoint(best, "best checkpoint").get("callbacks", {}).items():
            if key.startswith("ModelCheckpoint") and state.get("best_model_score") is not None:
                best_score = state["best_model_score"]
    if best and Path(best).is_file():  # keep the best validation weights (weights_only)
        state = read_checkpoint(best, "best checkpoint")["state_dict"]
        module.load_state_dict(state)
    summary = {"global_step": step, "epochs": epochs,
               "best_val_loss": float(best_score) if best_score is not None else None,
               "best_checkpoint": best,
               "last_checkpoint": str(mdir / "checkpoints" / "last.ckpt"),
               "weights": "best" if best else "last",
               "steps_this_run": int(module.steps_this_run),
               "parameters": count_parameters(model), "world_size": int(trainer.world_size)}
    if not trainer.is_global_zero:
        return {"model": model, "module": module, "trainer": trainer, "datamodule": dm,
                "dir": mdir, "summary": summary}
    mdir.mkdir(parents=True, exist_ok=True)
    import io

    from torchdnn.io import atomic_write_bytes

    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    atomic_write_bytes(mdir / "model.pt", buf.getvalue())
    meta = _meta(cfg, ds, dm, n, m, summary)
    atomic_write_json(mdir / "model.json", meta)
    return {"model": model, "module": module, "trainer": trainer, "datamodule": dm,
            "dir": mdir, "summary": summary}


def _meta(cfg, ds, dm, n, m, summary) -> dict[str, Any]:
    return {"name": cfg["name"], "status": "ok", "model": cfg["model"],
            "observe": cfg["observe"], "n": n, "m": m, "p": ds.manifest["p"],
            "series_parallel": cfg["train"]["mode"] == "series-parallel",
            "sample_period": ds.sample_period, "norm": dm.norm.as_dict(),
            "dataset": {"path": str(ds.path), "name": ds.manifest["name"],
                        "sha256": {k: v["sha256"] for k, v in ds.manifest["files"].items()}},
            "train": cfg["train"], "windows": cfg["windows"], "summary": summary}


def load_trained(path: str | Path, *, parallel: bool = True) -> tuple[nn.Module, dict]:
    """Model + metadata from a model folder, its ``model.pt`` or a Lightning ``.ckpt`` in
    its ``checkpoints/``. ``parallel``: a series-parallel model comes back as its parallel
    twin (same weights), ready for free-run simulation. Weights load with
    ``weights_only=True``; a missing, corrupt or mismatching file is a ``ValueError``
    naming it. ``meta["weights_file"]`` says which file was loaded."""
    path = Path(path)
    if path.is_dir():
        mdir, wfile = path, path / "model.pt"
    elif path.suffix == ".ckpt":
        mdir, wfile = path.parent.parent, path
    else:
        mdir, wfile = path.parent, path
    mjson = mdir / "model.json"
    if not mjson.exists():
        raise ValueError(f"{path}: no model.json in {mdir} (expected a `torchdnn train` output)")
    try:
        meta = json.loads(mjson.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{mjson}: not valid JSON ({getattr(exc, 'msg', exc)}); the file is "
                         "corrupt") from None
    missing = [k for k in ("model", "n", "m", "norm", "series_parallel") if k not in
               (meta if isinstance(meta, dict) else {})]
    if missing:
        raise ValueError(f"{mjson}: missing {missing} (not a `torchdnn train` model.json)")
    if meta.get("status", "ok") != "ok" and wfile.suffix != ".ckpt":
        raise ValueError(f"{mjson}: training was {meta['status']} at step "
                         f"{meta.get('summary', {}).get('global_step')}; no trained model "
                         "(resume it with `torchdnn train ... --resume CKPT`)")
    try:
        norm = Normalization.from_dict(meta["norm"])
        sp = False if parallel else meta["series_parallel"]
        fake = {"model": meta["model"], "observe": meta.get("observe", DEFAULTS["observe"]),
                "train": {"seed": 0}}
        C = fake["observe"]["C"]
        model = build_model(fake["model"], meta["n"], meta["m"], norm, series_parallel=sp)
        if C is not None:
            from torchdnn.training.module import ObservedIdentifier

            model = ObservedIdentifier(model, torch.as_tensor(C, dtype=torch.float64),
                                       fake["observe"]["samples"], norm)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{mjson}: cannot rebuild the model ({exc})") from None
    if wfile.suffix == ".ckpt":
        state = {k.removeprefix("model."): v for k, v in
                 read_checkpoint(wfile)["state_dict"].items() if k.startswith("model.")}
    else:
        if not wfile.is_file():
            raise ValueError(f"{wfile}: no such file")
        try:
            state = torch.load(wfile, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise ValueError(f"{wfile}: not a readable PyTorch file (empty, truncated or "
                             f"corrupt; {type(exc).__name__})") from None
        if not isinstance(state, dict):
            raise ValueError(f"{wfile}: not a state_dict")
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        first = str(exc).splitlines()[1].strip() if len(str(exc).splitlines()) > 1 else ""
        raise ValueError(f"{wfile}: its weights do not match the model in {mjson.name} "
                         f"({first})") from None
    meta["weights_file"] = str(wfile)
    return model.double(), meta


def describe_weights(meta: Mapping[str, Any]) -> str:
    """Which weights ``load_trained`` returned, in words."""
    wf = Path(meta["weights_file"])
    s = meta.get("summary", {})
    if wf.suffix == ".ckpt":
        return f"checkpoint {wf}"
    if s.get("weights") == "best" or s.get("best_checkpoint"):
        loss = s.get("best_val_loss")
        at = f", val/loss {loss:.4g}" if isinstance(loss, float) else ""
        return f"best validation checkpoint ({wf}, = {Path(s['best_checkpoint']).name}{at})"
    return f"final weights ({wf})"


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


def evaluate_from_config(cfg: Mapping[str, Any], *, out: str | Path | None = None,
                         progress: bool = True, models: Mapping[str, nn.Module] | None = None,
                         dataset: LoadedDataset | None = None, report_dir: str | Path | None
                         = None, weights: str | None = None) -> dict[str, Any]:
    """Free-run test-split report of the trained model (``OUT/<name>``) and the baselines
    (linear LS fitted here; the MLP trained here with its own settings, ``eval.mlp``,
    unless ``OUT/mlp/model.pt`` exists). The report goes to ``report_dir`` (default
    ``OUT``); ``weights`` says in words which weights were scored (recorded)."""
    import matplotlib

    matplotlib.use("Agg")
    from torchdnn.training.baselines import LinearStateSpace
    from torchdnn.training.evaluate import evaluate_models, prediction_figure, write_report

    cfg = merge_config(cfg)
    validate_config(cfg)
    out = Path(out if out is not None else cfg["out"])
    rdir = Path(report_dir) if report_dir is not None else out
    ds = dataset if dataset is not None else get_dataset(cfg)
    require_split(ds, "test", "the report scores the test split")
    C = observation_matrix(cfg, ds)
    if C is not None:
        ds = observed_dataset(ds, C)
    tc = cfg["train"]
    todo: dict[str, nn.Module] = dict(models or {})
    if cfg["name"] not in todo:
        model, meta = load_trained(out / cfg["name"])
        todo[cfg["name"]] = model
        weights = weights or describe_weights(meta)
    for b in cfg["eval"]["baselines"]:
        if b == "linear":
            tr = ds["train"]
            todo["linear"] = LinearStateSpace.fit(torch.as_tensor(tr["y"]),
                                                  torch.as_tensor(tr["u"]))
        elif b == "mlp":
            if (out / "mlp" / "model.pt").exists():
                todo["mlp"] = load_trained(out / "mlp")[0]
            else:
                todo["mlp"] = train_from_config(mlp_config(cfg), out=out, progress=progress,
                                                dataset=dataset if dataset is not None else
                                                get_dataset(cfg), force=True)["model"]
        else:
            raise ValueError(f"eval.baselines: unknown baseline {b!r}; valid: linear, mlp")
    for model in todo.values():  # scored in float64 on the CPU, whatever they trained in
        model.to(device="cpu", dtype=torch.float64)
    test = ds["test"]
    start = cfg["observe"]["samples"] if C is not None else 1
    report, preds = evaluate_models(todo, test, ds.sample_period, method=tc["method"],
                                    substeps=tc["substeps"], start=start)
    for name, model in todo.items():
        report[name]["parameters"] = count_parameters(model) if not isinstance(
            model, LinearStateSpace) else int(model.A.numel() + model.B.numel() + model.c.numel())
    full = {"dataset": ds.manifest["name"], "split": "test",
            "n_trajectories": int(test["y"].shape[0]), "horizon_s": float(test["t"][-1]),
            "definition": "fit = 100 (1 - |y - y_hat| / |y - mean y|), pooled over the test "
                          f"split from sample {start} on, free run from y(0) (or the "
                          "encoder's state estimate) with the recorded input",
            "weights": weights or "given in memory", "models": report}
    y = torch.as_tensor(test["y"])
    figs = {"eval_test": prediction_figure(test["t"], y, preds, report=report)}
    write_report(rdir, full, figs, tb_dir=rdir / "tb" / "eval")
    import matplotlib.pyplot as plt

    for f in figs.values():
        plt.close(f)
    return {"report": full, "predictions": preds, "models": todo, "dataset": ds,
            "figures": ["eval_test"], "report_dir": rdir}
