"""YAML-driven training and evaluation (``torchdnn train CONFIG``, ``torchdnn eval``).

A config has the sections of :data:`DEFAULTS` (unknown keys are errors). ``train`` writes::

    OUT/<name>/model.pt          plain state_dict (loads with torch.load(weights_only=True))
    OUT/<name>/model.json        model config, sizes, normalisation, dataset, training summary
    OUT/<name>/checkpoints/      Lightning checkpoints (best.ckpt, last.ckpt) for resuming
    OUT/tb/<name>/               TensorBoard (train/val loss, learning rate, figures)

``evaluate`` adds ``OUT/eval_report.json``, ``OUT/eval_test.png`` and ``OUT/tb/eval``.
"""

from __future__ import annotations

import copy
import importlib
import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
import yaml
from torch import nn

from torchdnn.data.generate import LoadedDataset, ensure_dataset, load_dataset
from torchdnn.data.windows import Normalization, WindowDataModule

DEFAULTS: dict[str, Any] = {
    "dataset": {"recipe": None, "dir": None},
    "model": {"kind": "dnn", "A": -2.0, "input_mode": "direct", "input_matrix": None,
              "sigma": None, "phi": None, "series_parallel": False, "hidden": 32, "depth": 2,
              "target": None, "kwargs": {}},
    "windows": {"length": 20, "stride": 10, "batch_size": 32},
    "train": {"mode": "free-run", "method": "rk4", "substeps": 1, "adjoint": False,
              "loss": "mse", "lr": 1e-2, "weight_decay": 0.0, "scheduler": "none",
              "max_epochs": 20, "max_steps": -1, "gradient_clip_val": 1.0, "patience": 10,
              "seed": 0, "figure_every": 5, "resume": None, "accelerator": "cpu",
              "limit_train_batches": None},
    "eval": {"baselines": ["linear", "mlp"], "mlp": {"max_epochs": 20}},
    "name": "dnn",
    "out": "runs/train",
}


def merge_config(user: Mapping[str, Any] | None, defaults: Mapping[str, Any] = DEFAULTS,
                 prefix: str = "") -> dict[str, Any]:
    """``defaults`` updated by ``user``; unknown keys raise a ``ValueError`` naming them."""
    out = copy.deepcopy(dict(defaults))
    for k, v in (user or {}).items():
        if k not in out:
            raise ValueError(f"{prefix}{k}: unknown config key; valid: {sorted(out)}")
        if isinstance(out[k], dict) and k not in ("kwargs", "mlp"):
            if not isinstance(v, Mapping):
                raise ValueError(f"{prefix}{k}: expected a mapping, got {v!r}")
            out[k] = merge_config(v, out[k], f"{prefix}{k}.")
        else:
            out[k] = copy.deepcopy(v)
    return out


def load_config(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.exists():
        raise ValueError(f"config: no such file {path}")
    cfg = merge_config(yaml.safe_load(path.read_text()) or {})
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


def get_dataset(cfg: Mapping[str, Any]) -> LoadedDataset:
    ds = cfg["dataset"]
    if ds["recipe"] is not None:
        from torchdnn.data.recipe import as_recipe

        recipe = as_recipe(ds["recipe"])
        return ensure_dataset(recipe, ds["dir"] or Path("datasets") / "generated" / recipe.name)
    if ds["dir"] is None:
        raise ValueError("dataset: give dataset.recipe (YAML or mapping) or dataset.dir")
    return load_dataset(ds["dir"])


def build_model(mcfg: Mapping[str, Any], n: int, m: int, norm: Normalization | None = None,
                *, series_parallel: bool | None = None) -> nn.Module:
    """``kind``: ``dnn`` (:class:`DNNIdentifier`), ``mlp`` (:class:`MLPODE`) or
    ``custom`` (``target: "module:Class"`` built with ``kwargs`` plus ``n``, ``m``)."""
    sp = mcfg["series_parallel"] if series_parallel is None else series_parallel
    kind = mcfg["kind"]
    if kind == "dnn":
        from torchdnn.identifiers.dnn import DNNIdentifier

        kw = {k: mcfg[k] for k in ("sigma", "phi", "input_matrix") if mcfg[k] is not None}
        return DNNIdentifier(n, m, A=mcfg["A"], input_mode=mcfg["input_mode"],
                             series_parallel=sp, **kw, **mcfg["kwargs"])
    if kind == "mlp":
        from torchdnn.training.baselines import MLPODE

        return MLPODE(n, m, mcfg["hidden"], mcfg["depth"], series_parallel=sp, norm=norm)
    if kind == "custom":
        if not mcfg["target"] or ":" not in mcfg["target"]:
            raise ValueError("model.target: expected 'package.module:ClassName'")
        mod, cls = mcfg["target"].split(":")
        return getattr(importlib.import_module(mod), cls)(n, m, **mcfg["kwargs"]).double()
    raise ValueError(f"model.kind: expected dnn, mlp or custom, got {kind!r}")


def _quiet_lightning() -> None:
    for name in ("lightning.pytorch", "lightning.fabric", "lightning"):
        logging.getLogger(name).setLevel(logging.WARNING)


def train_from_config(cfg: Mapping[str, Any], *, out: str | Path | None = None,
                      progress: bool = True, dataset: LoadedDataset | None = None
                      ) -> dict[str, Any]:
    """Train ``cfg['model']`` with Lightning; returns ``model``, ``module``, ``trainer``,
    ``datamodule``, ``dir`` (the model folder) and ``summary`` (also in model.json)."""
    import lightning as L
    from lightning.pytorch.callbacks import EarlyStopping, LearningRateMonitor, ModelCheckpoint
    from lightning.pytorch.loggers import TensorBoardLogger

    from torchdnn.io import atomic_write_json
    from torchdnn.training.module import IdentifierModule

    _quiet_lightning()
    cfg = merge_config(cfg)
    out = Path(out if out is not None else cfg["out"])
    name, tc = cfg["name"], cfg["train"]
    ds = dataset if dataset is not None else get_dataset(cfg)
    torch.manual_seed(tc["seed"])
    w = cfg["windows"]
    dm = WindowDataModule(ds, length=w["length"], stride=w["stride"],
                          batch_size=w["batch_size"], seed=tc["seed"])
    n, m = ds.manifest["n"], ds.manifest["m"]
    if ds.manifest["p"] != n:
        raise ValueError(f"dataset: training assumes the full state is measured (p = n = {n}),"
                         f" got p = {ds.manifest['p']}")
    model = build_model(cfg["model"], n, m, dm.norm,
                        series_parallel=tc["mode"] == "series-parallel")
    module = IdentifierModule(model, sample_period=ds.sample_period, y_scale=dm.norm.y_std,
                              mode=tc["mode"], method=tc["method"], substeps=tc["substeps"],
                              adjoint=tc["adjoint"], loss=tc["loss"], lr=tc["lr"],
                              weight_decay=tc["weight_decay"], scheduler=tc["scheduler"],
                              max_epochs=tc["max_epochs"], figure_every=tc["figure_every"])
    mdir = out / name
    ckpt = ModelCheckpoint(dirpath=mdir / "checkpoints", filename="best", monitor="val/loss",
                           mode="min", save_last=True, save_top_k=1)
    callbacks = [ckpt, LearningRateMonitor(logging_interval="epoch")]
    if tc["patience"] and tc["patience"] > 0:
        callbacks.append(EarlyStopping(monitor="val/loss", patience=tc["patience"]))
    n_batches = len(dm.train_dataloader())
    trainer = L.Trainer(
        accelerator=tc["accelerator"], devices=1, max_epochs=tc["max_epochs"],
        max_steps=tc["max_steps"], gradient_clip_val=tc["gradient_clip_val"] or None,
        logger=TensorBoardLogger(save_dir=str(out), name="tb", version=name,
                                 default_hp_metric=False),
        callbacks=callbacks, enable_progress_bar=progress, enable_model_summary=False,
        num_sanity_val_steps=0, precision="64-true", log_every_n_steps=max(1, min(10, n_batches)),
        limit_train_batches=tc["limit_train_batches"], default_root_dir=str(mdir))
    resume = tc["resume"]
    if resume == "last":
        resume = str(mdir / "checkpoints" / "last.ckpt")
    trainer.fit(module, datamodule=dm, ckpt_path=resume)
    # last.ckpt at the true final step (max_steps can stop mid-epoch, after the last save)
    trainer.save_checkpoint(mdir / "checkpoints" / "last.ckpt")
    best = ckpt.best_model_path
    if best:  # keep the best validation weights; Lightning's ckpt loads weights_only
        state = torch.load(best, map_location="cpu", weights_only=True)["state_dict"]
        module.load_state_dict(state)
    summary = {"global_step": int(trainer.global_step), "epochs": int(trainer.current_epoch),
               "best_val_loss": float(ckpt.best_model_score) if ckpt.best_model_score
               is not None else None, "best_checkpoint": best,
               "last_checkpoint": str(mdir / "checkpoints" / "last.ckpt"),
               "steps_this_run": int(module.steps_this_run)}
    mdir.mkdir(parents=True, exist_ok=True)
    import io

    from torchdnn.io import atomic_write_bytes

    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    atomic_write_bytes(mdir / "model.pt", buf.getvalue())
    meta = {"name": name, "model": cfg["model"], "n": n, "m": m,
            "series_parallel": tc["mode"] == "series-parallel",
            "sample_period": ds.sample_period, "norm": dm.norm.as_dict(),
            "dataset": {"path": str(ds.path), "name": ds.manifest["name"],
                        "sha256": {k: v["sha256"] for k, v in ds.manifest["files"].items()}},
            "train": tc, "windows": w, "summary": summary}
    atomic_write_json(mdir / "model.json", meta)
    return {"model": model, "module": module, "trainer": trainer, "datamodule": dm,
            "dir": mdir, "summary": summary}


def load_trained(path: str | Path, *, parallel: bool = True) -> tuple[nn.Module, dict]:
    """Model + metadata from a model folder, its ``model.pt`` or a Lightning ``.ckpt`` in
    its ``checkpoints/``. ``parallel``: a series-parallel model comes back as its parallel
    twin (same weights), ready for free-run simulation. Weights load with
    ``weights_only=True``."""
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
    meta = json.loads(mjson.read_text())
    norm = Normalization.from_dict(meta["norm"])
    sp = False if parallel else meta["series_parallel"]
    model = build_model(meta["model"], meta["n"], meta["m"], norm, series_parallel=sp)
    state = torch.load(wfile, map_location="cpu", weights_only=True)
    if wfile.suffix == ".ckpt":
        state = {k.removeprefix("model."): v for k, v in state["state_dict"].items()
                 if k.startswith("model.")}
    model.load_state_dict(state)
    return model, meta


def evaluate_from_config(cfg: Mapping[str, Any], *, out: str | Path | None = None,
                         progress: bool = True, models: Mapping[str, nn.Module] | None = None,
                         dataset: LoadedDataset | None = None) -> dict[str, Any]:
    """Free-run test-split report of the trained model (``OUT/<name>``) and the baselines
    (linear LS fitted here; the MLP trained here unless ``OUT/mlp/model.pt`` exists)."""
    import matplotlib

    matplotlib.use("Agg")
    from torchdnn.training.baselines import LinearStateSpace
    from torchdnn.training.evaluate import evaluate_models, prediction_figure, write_report

    cfg = merge_config(cfg)
    out = Path(out if out is not None else cfg["out"])
    ds = dataset if dataset is not None else get_dataset(cfg)
    tc = cfg["train"]
    todo: dict[str, nn.Module] = dict(models or {})
    if cfg["name"] not in todo:
        todo[cfg["name"]] = load_trained(out / cfg["name"])[0]
    for b in cfg["eval"]["baselines"]:
        if b == "linear":
            tr = ds["train"]
            todo["linear"] = LinearStateSpace.fit(torch.as_tensor(tr["y"]),
                                                  torch.as_tensor(tr["u"]))
        elif b == "mlp":
            if (out / "mlp" / "model.pt").exists():
                todo["mlp"] = load_trained(out / "mlp")[0]
            else:
                mcfg = copy.deepcopy(cfg)
                mcfg["name"] = "mlp"
                mcfg["model"]["kind"] = "mlp"
                mcfg["train"]["mode"] = "free-run"
                mcfg["train"]["resume"] = None
                mcfg["train"].update(cfg["eval"]["mlp"])
                todo["mlp"] = train_from_config(mcfg, out=out, progress=progress,
                                                dataset=ds)["model"]
        else:
            raise ValueError(f"eval.baselines: unknown baseline {b!r}; valid: linear, mlp")
    test = ds["test"]
    report, preds = evaluate_models(todo, test, ds.sample_period, method=tc["method"],
                                    substeps=tc["substeps"])
    full = {"dataset": ds.manifest["name"], "split": "test",
            "n_trajectories": int(test["y"].shape[0]), "horizon_s": float(test["t"][-1]),
            "definition": "fit = 100 (1 - |y - y_hat| / |y - mean y|), pooled over the test "
                          "split, free run from y(0) with the recorded input",
            "models": report}
    y = torch.as_tensor(test["y"])
    figs = {"eval_test": prediction_figure(test["t"], y, preds)}
    write_report(out, full, figs, tb_dir=out / "tb" / "eval")
    import matplotlib.pyplot as plt

    for f in figs.values():
        plt.close(f)
    return {"report": full, "predictions": preds, "models": todo, "dataset": ds}
