"""Flagship main job: dataset -> Lightning training -> evaluation -> on-line adaptation.

``torchdnn run pipeline``: generate a dataset from a simulated plant (default: the
modified Van der Pol oscillator with its time forcing off, both states actuated),
train a single-layer DNN ``x_hat' = A x_hat + W1 sigma(x_hat) + u`` by free-run gradient
training through ``torchdiffeq``, evaluate it and the baselines (linear least squares,
MLP neural ODE) in free run on the test split, then put the trained DNN in a closed
loop with the plant and its Riccati learning law continuing from the trained weights
("pre-train, then adapt"), next to a frozen copy, on a fresh excitation.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import torch

from torchdnn.experiments.base import ExperimentResult, RunContext, experiment
from torchdnn.experiments.plotting import compare_states, plot_signals

DEFAULTS = {
    "recipe": "datasets/van_der_pol.yaml", "n_trajectories": 48, "horizon": 10.0,
    "max_epochs": 12, "mlp_epochs": 12, "lr": 0.05, "window": 20, "stride": 10,
    "batch_size": 32, "A": -2.0, "sigma_b": 1.0, "mode": "free-run", "adjoint": False,
    "baselines": ["linear", "mlp"], "adapt_t_end": 40.0, "adapt_dt": 0.01, "K1": 20.0,
    "adapt_seed": 12345, "record_every": 5, "progress_bar": False, "seed": 0,
}


def resolve_recipe(path: str) -> Path:
    """A recipe path relative to the working directory, else to the repository root."""
    p = Path(path)
    if p.exists():
        return p
    root = Path(__file__).resolve().parents[2] / path
    if root.exists():
        return root
    raise ValueError(f"recipe: no such file {path} (also looked in {root.parent})")


def _train_config(cfg: dict, out: Path, recipe: dict) -> dict:
    b = float(cfg["sigma_b"])
    return {
        "dataset": {"recipe": recipe, "dir": str(out / "dataset")},
        "model": {"kind": "dnn", "A": cfg["A"], "input_mode": "direct",
                  "sigma": {"name": "sigmoid", "a": 4.0 / b, "b": b, "c": 2.0 / b}},
        "windows": {"length": cfg["window"], "stride": cfg["stride"],
                    "batch_size": cfg["batch_size"]},
        "train": {"mode": cfg["mode"], "adjoint": cfg["adjoint"], "lr": cfg["lr"],
                  "max_epochs": cfg["max_epochs"], "patience": 0, "seed": cfg["seed"]},
        "eval": {"baselines": list(cfg["baselines"]), "mlp": {"max_epochs": cfg["mlp_epochs"]}},
        "name": "dnn", "out": str(out),
    }


def adaptation_loop(recipe, model, K1: float, seed: int, horizon: float):
    """Plant + fresh excitation + frozen trained DNN + adapted DNN with its Riccati law
    (``W1`` initialised from the trained parameters, book ch. 2 law)."""
    from torchdnn.data.generate import build_excitation
    from torchdnn.laws.riccati import RiccatiLaw
    from torchdnn.plants import make_plant
    from torchdnn.sim import ClosedLoop

    plant = make_plant(recipe["plant"], **recipe["params"])
    r = copy.deepcopy(recipe.raw)
    r["horizon"] = horizon
    from torchdnn.data.recipe import validate_recipe

    exc = build_excitation(validate_recipe(r), 1, torch.Generator().manual_seed(seed), plant.m)
    frozen, adapted = copy.deepcopy(model), copy.deepcopy(model)
    law = RiccatiLaw(adapted, K1=K1)
    wiring = {"plant.u": "exc.value", "frozen.u": "exc.value", "dnn.u": "exc.value",
              "dnn.W1": "law.W1", "law.x_hat": "dnn.x_hat", "law.x": "plant.x",
              "law.u": "exc.value"}
    return ClosedLoop({"plant": plant, "exc": exc, "frozen": frozen, "dnn": adapted,
                       "law": law}, wiring)


def run_pipeline(cfg: dict, ctx: RunContext) -> ExperimentResult:
    from torchdnn.data.recipe import load_recipe, validate_recipe
    from torchdnn.sim import simulate
    from torchdnn.training.config import evaluate_from_config, train_from_config

    out = Path(ctx.out)
    base = load_recipe(resolve_recipe(cfg["recipe"]))
    raw = copy.deepcopy(base.raw)
    raw["n_trajectories"], raw["horizon"] = cfg["n_trajectories"], cfg["horizon"]
    raw["seed"] = cfg["seed"]
    recipe = validate_recipe(raw)
    tcfg = _train_config(cfg, out, recipe.raw)
    trained = train_from_config(tcfg, out=out, progress=cfg["progress_bar"])
    model = trained["model"]
    ev = evaluate_from_config(tcfg, out=out, progress=cfg["progress_bar"],
                              models={"dnn": model}, dataset=trained["datamodule"].dataset)
    report = ev["report"]["models"]
    metrics: dict[str, float] = {}
    for name, m in report.items():
        for k, v in m.items():
            metrics[f"{name}_{k}"] = float(v)
    metrics["train_global_step"] = float(trained["summary"]["global_step"])
    if trained["summary"]["best_val_loss"] is not None:
        metrics["best_val_loss"] = trained["summary"]["best_val_loss"]

    # -- pre-train, then adapt -----------------------------------------------------------
    loop = adaptation_loop(recipe, model, cfg["K1"], cfg["adapt_seed"], cfg["adapt_t_end"])
    loop = loop.to(ctx.dtype)
    g = torch.Generator().manual_seed(cfg["adapt_seed"])
    lo, hi = (torch.tensor(recipe["x0"].get(k, recipe["x0"].get("value")), dtype=ctx.dtype)
              for k in ("low", "high"))
    x0 = (lo + (hi - lo) * torch.rand(1, len(lo), generator=g, dtype=ctx.dtype))
    tr = simulate(loop, (0.0, cfg["adapt_t_end"]), cfg["adapt_dt"], batch=1,
                  overrides={"plant.x": x0, "frozen.x_hat": x0, "dnn.x_hat": x0},
                  record_every=cfg["record_every"], progress=ctx.progress, dtype=ctx.dtype,
                  device=ctx.device, on_divergence="return")
    t = tr.t
    x, u = tr["plant.x"][:, 0], tr["exc.value"][:, 0]
    xf, xa, W1 = tr["frozen.x_hat"][:, 0], tr["dnn.x_hat"][:, 0], tr["law.W1"][:, 0]
    late = t >= cfg["adapt_t_end"] / 2
    rms = lambda e: float(e.pow(2).mean().sqrt()) if e.numel() else math.nan  # noqa: E731
    metrics["adapt_rms_error_frozen"] = rms((xf - x)[late])
    metrics["adapt_rms_error_adapted"] = rms((xa - x)[late])
    metrics["adapt_rms_error_frozen_all"] = rms(xf - x)
    metrics["adapt_rms_error_adapted_all"] = rms(xa - x)
    metrics["adapt_error_ratio"] = metrics["adapt_rms_error_adapted"] / max(
        metrics["adapt_rms_error_frozen"], 1e-300)
    metrics["adapt_weight_change"] = float((W1[-1] - W1[0]).norm())
    test = ev["dataset"]["test"]
    figs = {
        "test_free_run": compare_states(test["t"], {"measured": test["y"][0]}
                                        | {k: v[0] for k, v in ev["predictions"].items()},
                                        title="free run on test trajectory 0"),
        "adaptation": compare_states(t, {"plant": x, "frozen DNN": xf, "adapted DNN": xa},
                                     title="pre-trained DNN: frozen vs on-line adaptation"),
        "adaptation_error": plot_signals(t, {"frozen": (xf - x).norm(dim=-1),
                                             "adapted": (xa - x).norm(dim=-1)},
                                         ylabel="|x_hat - x|", logy=True,
                                         title="identification error"),
        "weights": plot_signals(t, {"W1": W1.reshape(len(t), -1)}, ylabel="W1",
                                title="on-line weights from the trained W1"),
    }
    notes = {
        "plant": f"{recipe['plant']} with params {recipe['params']} (time forcing off, so the "
                 "autonomous DNN can represent it given u)",
        "dnn": "x_hat' = A x_hat + W1 sigma(x_hat) + u, A = A I fixed, sigma = a/(1+exp(-b x))"
               " - c with a = 4/b, c = 2/b (slope 1 at 0); W1 trained by free-run backprop "
               "through torchdiffeq rk4 on windows from the measured state",
        "loss": "mean squared free-run error over each window scaled by the training-split std",
        "baselines": "linear: x_{k+1} = A x_k + B u_k + c least squares on the train split; "
                     "mlp: neural ODE trained like the DNN",
        "adaptation": "Riccati law W1' = -K1 P D sigma^T from the trained W1 (P solves "
                      "A^T P + P A + P P + I = 0), on a fresh excitation and initial state; "
                      "errors are RMS over the second half of the run",
        "tensorboard": f"tensorboard --logdir {out / 'tb'}",
    }
    return ExperimentResult(
        trajectory={"t": t, "x": x, "u": u, "y": tr["plant.y"][:, 0], "x_hat": xa,
                    "x_hat_frozen": xf, "W1": W1},
        metrics=metrics, figures=figs, notes=notes, status=tr.status, message=tr.message)


@experiment("pipeline", help="main job: dataset -> Lightning/torchdiffeq training -> "
            "evaluation vs baselines -> on-line adaptation", defaults=DEFAULTS)
def pipeline(cfg: dict, ctx: RunContext) -> ExperimentResult:
    return run_pipeline(cfg, ctx)


@experiment("gradient-identification",
            help="design card: off-line torchdiffeq training of a DNN, then on-line adaptation "
                 "(the pipeline with a smaller budget)",
            defaults=DEFAULTS | {"n_trajectories": 24, "max_epochs": 6, "mlp_epochs": 6,
                                 "adapt_t_end": 20.0})
def gradient_identification(cfg: dict, ctx: RunContext) -> ExperimentResult:
    return run_pipeline(cfg, ctx)
