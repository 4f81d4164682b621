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

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from torchdnn.data.generate import LoadedDataset
from torchdnn.training.models import (
    count_parameters,
    describe_weights,
    get_dataset,
    load_trained,
    observation_matrix,
    observed_dataset,
    require_split,
)
from torchdnn.training.settings import (
    merge_config,
    mlp_config,
    validate_config,
)
from torchdnn.training.trainer import train_from_config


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
