"""``train_from_config``: Lightning training of a config's model, with loggers, callbacks,
resume and Ctrl-C handling (the files it writes: :mod:`torchdnn.training.config`)."""

from __future__ import annotations

import logging
import signal
import threading
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from torchdnn.data.generate import LoadedDataset
from torchdnn.data.windows import WindowDataModule
from torchdnn.training.models import (
    build_model_for,
    count_parameters,
    get_dataset,
    import_target,
    observation_matrix,
    observed_dataset,
    read_checkpoint,
    require_split,
)
from torchdnn.training.settings import PRECISIONS, merge_config, validate_config


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C during training; ``model_dir`` holds ``model.json`` with status
    ``"interrupted"`` and ``checkpoints/interrupted.ckpt`` (resume with it)."""

    def __init__(self, message: str, model_dir: Path, step: int):
        super().__init__(message)
        self.message, self.model_dir, self.step = message, model_dir, step


def _quiet_lightning() -> None:
    for name in ("lightning.pytorch", "lightning.fabric", "lightning"):
        logging.getLogger(name).setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", message=".*LeafSpec.*")
    warnings.filterwarnings("ignore", message=".*does not have many workers.*")
    warnings.filterwarnings("ignore", message=".*GPU available but not used.*")


def _loggers(tc: Mapping[str, Any], out: Path, name: str) -> list:
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    found: list = []
    for spec in tc["loggers"]:
        if spec == "tensorboard":
            found.append(TensorBoardLogger(save_dir=str(out), name="tb", version=name,
                                           default_hp_metric=False))
        elif spec == "csv":
            found.append(CSVLogger(save_dir=str(out), name="csv", version=name))
        elif isinstance(spec, Mapping) and "target" in spec:
            found.append(import_target(spec["target"], "train.loggers")(**spec.get("kwargs", {})))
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
            found.append(import_target(spec["target"], "train.callbacks")(**spec.get("kwargs", {})))
        except TypeError as exc:
            raise ValueError(f"train.callbacks {spec['target']}: {exc}") from None
    return found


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
            precision=f"{tc['precision']}-true",  # type: ignore[arg-type]  # "64-true" or "32-true"
            log_every_n_steps=max(1, min(10, n_batches // _processes(tc))),
            limit_train_batches=tc["limit_train_batches"], default_root_dir=str(mdir))
    except (ValueError, TypeError, RuntimeError) as exc:  # Lightning's checks of the options
        raise ValueError(f"train (accelerator/devices/strategy/num_nodes): {exc}") from None
    try:
        from torchdnn.threads import oversubscription_warning

        oversubscription_warning("training")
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
