"""Flagship main job: dataset -> Lightning training -> evaluation -> adaptation -> tracking.

``torchdnn run pipeline``: generate a dataset from a simulated plant (default: the
modified Van der Pol oscillator with its time forcing off, both states actuated),
train a single-layer DNN ``x_hat' = A x_hat + W1 sigma(x_hat) + u`` by free-run gradient
training through ``torchdiffeq``, evaluate it and the baselines (linear least squares,
MLP neural ODE) in free run on the test split, then put the trained DNN in a closed
loop with the plant and its Riccati learning law continuing from the trained weights
("pre-train, then adapt"), next to a frozen copy, on a fresh excitation.

Final stage ``tracking`` (config ``tracking: true``): the trained DNN, loaded back from
``OUT/dnn`` and run as its series-parallel twin ``x_hat' = A x_hat + W1 sigma(x) + u``
(same weights; features of the measured state), keeps adapting with the Riccati law and
is wrapped by the direct-linearisation controller (book 6.8-6.9)
``u = sat(v1 + u2)``, ``v1 = x*' - A x* - W1 sigma(x)``, with the local-optimal
compensator ``u2 = -R^-1 P D*`` (6.28 with gain 1), ``A^T P + P A + P Lambda P + Q = 0``
(6.25). It tracks the "circle" ``x1*' = x2*``, ``x2*' = -sin(x1*)``, ``x*(0) = (r, 0)``,
with the plant's input box ``|u_i| <= umax`` applied by a :class:`Saturation` block
(identifier and law see the applied input). Compared on the same plant, reference and
saturation: the same controller with the untrained identifier (initial weights), both
also frozen (no law), and a model-free PID (:class:`PIDController`).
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
    "tracking": True, "track_t_end": 20.0, "track_dt": 0.02, "track_transient": 5.0,
    "track_radius": 1.0, "track_x0": [0.0, 0.5], "track_K1": 20.0, "track_R": 0.3,
    "track_Lambda": 1.0, "track_Q": 1.0, "track_pid_Kp": 20.0, "track_pid_Ki": 50.0,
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


def series_parallel_twin(mcfg: dict, n: int, m: int, weights: dict | None):
    """The identifier of model config ``mcfg`` in series-parallel form (features
    ``sigma(x)`` of the measured state), with ``weights`` (a state dict of the trained
    model) or its initial weights (``None``: the untrained identifier)."""
    from torchdnn.training.config import build_model

    dnn = build_model(mcfg, n, m, series_parallel=True)
    if weights is not None:
        dnn.load_state_dict(weights)
    return dnn.double()


def tracking_loop(plant, ref, identifier, *, umax: float, K1: float | None, R: float,
                  Lambda: float, Q: float):
    """Plant + reference + series-parallel DNN + Riccati law (``K1 = None``: frozen
    weights) + direct linearisation (book 6.9) + local-optimal ``u2`` (6.28, P from 6.25
    with the identifier's A) + ``u = clamp(u1 + u2, -umax, umax)`` (:class:`Saturation`).
    Signals: ``sat.u`` applied input, ``ctl.u`` requested input, ``law.W1`` weights."""
    from torchdnn.control.compensators import LocalOptimalCompensator
    from torchdnn.control.linearization import CompensatedInput, DirectLinearization
    from torchdnn.control.saturation import Saturation
    from torchdnn.laws.riccati import RiccatiLaw
    from torchdnn.sim import ClosedLoop

    comps = {"plant": plant, "ref": ref, "dnn": identifier,
             "lin": DirectLinearization(identifier),
             "comp": LocalOptimalCompensator(R=R, A=identifier.A, Lambda=Lambda, Q=Q),
             "ctl": CompensatedInput(), "sat": Saturation(-umax, umax)}
    w = {"dnn.x": "plant.x", "dnn.u": "sat.u", "lin.x_hat": "dnn.x_hat", "lin.x": "plant.x",
         "lin.x_ref": "ref.x", "lin.dx_ref": "ref.dx", "comp.x": "plant.x",
         "comp.x_ref": "ref.x", "ctl.u1": "lin.u1", "ctl.u2": "comp.u2",
         "ctl.G_pinv": "lin.G_pinv", "sat.u": "ctl.u", "plant.u": "sat.u"}
    if K1 is not None:
        comps["law"] = RiccatiLaw(identifier, K1=K1)
        w |= {"dnn.W1": "law.W1", "lin.W1": "law.W1", "law.x_hat": "dnn.x_hat",
              "law.x": "plant.x", "law.u": "sat.u"}
    return ClosedLoop(comps, w)


def pid_tracking_loop(plant, ref, *, umax: float, Kp: float, Ki: float):
    """Model-free baseline: ``u = clamp(-Kp e - Ki int e, -umax, umax)``, ``e = x - x*``."""
    from torchdnn.control.baselines import PIDController
    from torchdnn.control.saturation import Saturation
    from torchdnn.sim import ClosedLoop

    return ClosedLoop({"plant": plant, "ref": ref, "ctl": PIDController(plant.n, Kp=Kp, Ki=Ki),
                       "sat": Saturation(-umax, umax)},
                      {"ctl.x": "plant.x", "ctl.x_ref": "ref.x", "sat.u": "ctl.u",
                       "plant.u": "sat.u"})


def tracking_stage(cfg: dict, ctx: RunContext, recipe, model_dir: Path):
    """Stage ``tracking``: returns (metrics, trajectory arrays, figures, status, message)."""
    from torchdnn.control.reference import circle_reference
    from torchdnn.plants import make_plant
    from torchdnn.sim import simulate
    from torchdnn.training.config import load_trained

    loaded, meta = load_trained(model_dir)
    n, m = meta["n"], meta["m"]
    weights = {"trained": loaded.state_dict(), "untrained": None}
    umax = float(recipe["params"].get("umax", 5.0))
    x0 = torch.as_tensor(cfg["track_x0"], dtype=ctx.dtype).reshape(1, n)
    kw = {"umax": umax, "R": cfg["track_R"], "Lambda": cfg["track_Lambda"], "Q": cfg["track_Q"]}
    runs = {}
    for name, wts in weights.items():
        for suffix, K1 in (("", cfg["track_K1"]), ("_frozen", None)):
            runs[name + suffix] = tracking_loop(
                make_plant(recipe["plant"], **recipe["params"]),
                circle_reference(2, x0=(cfg["track_radius"], 0.0), held=()),
                series_parallel_twin(meta["model"], n, m, wts), K1=K1, **kw)
    runs["pid"] = pid_tracking_loop(make_plant(recipe["plant"], **recipe["params"]),
                                    circle_reference(2, x0=(cfg["track_radius"], 0.0), held=()),
                                    umax=umax, Kp=cfg["track_pid_Kp"], Ki=cfg["track_pid_Ki"])
    rec = max(1, round(0.05 / cfg["track_dt"]))
    metrics, traj, status, msg, res = {"track_umax": umax}, {}, "ok", "", {}
    for name, loop in runs.items():
        ov = {"plant.x": x0} | ({} if name == "pid" else {"dnn.x_hat": x0})
        tr = simulate(loop.to(ctx.dtype), (0.0, cfg["track_t_end"]), cfg["track_dt"],
                      batch=1, overrides=ov, record_every=rec, progress=ctx.progress,
                      dtype=ctx.dtype, device=ctx.device, on_divergence="return")
        t, x, xr = tr.t, tr["plant.x"][:, 0], tr["ref.x"][:, 0]
        u, u_req = tr["sat.u"][:, 0], tr["ctl.u"][:, 0]
        e = (x - xr).norm(dim=-1)
        late = t >= cfg["track_transient"]
        rms = lambda v: float(v.pow(2).mean().sqrt()) if v.numel() else math.nan  # noqa: E731
        metrics[f"track_rms_error_{name}"] = rms(e[late])
        metrics[f"track_max_error_{name}"] = float(e[late].max()) if late.any() else math.nan
        metrics[f"track_rms_error_all_{name}"] = rms(e)
        metrics[f"track_peak_input_{name}"] = float(u.abs().max())
        metrics[f"track_peak_requested_input_{name}"] = float(u_req.abs().max())
        metrics[f"track_saturated_fraction_{name}"] = float(
            (u_req.abs() > umax).any(-1).to(torch.float64).mean())
        if "law.W1" in tr.signals:
            metrics[f"track_weight_change_{name}"] = float(
                (tr["law.W1"][-1, 0] - tr["law.W1"][0, 0]).norm())
        res[name] = (t, x, u, e)
        if tr.status != "ok":
            status, msg = tr.status, f"tracking {name}: {tr.message}"
        if name == "trained":
            traj |= {"t_track": t, "x_track": x, "u_track": u, "u_track_requested": u_req,
                     "x_ref_track": xr, "x_hat_track": tr["dnn.x_hat"][:, 0],
                     "W1_track": tr["law.W1"][:, 0]}
        else:
            traj |= {f"x_track_{name}": x, f"u_track_{name}": u}
    # the linear error feedback of the neuro-controller: D*' = (A - R^-1 P) D* + d (6.10)
    P, A = runs["trained"].blocks["comp"].P, runs["trained"].blocks["dnn"].A
    metrics["track_error_feedback_rate"] = float(
        -torch.linalg.eigvals(A - P / cfg["track_R"]).real.max())
    t = res["trained"][0]
    labels = {"trained": "neuro, trained + adapt", "untrained": "neuro, untrained + adapt",
              "trained_frozen": "neuro, trained frozen", "pid": "PID"}
    figs = {
        "tracking": compare_states(t, {"reference": traj["x_ref_track"]}
                                   | {labels[k]: res[k][1] for k in labels},
                                   title="tracking the circle: states vs reference"),
        "tracking_inputs": plot_signals(t, {labels[k]: res[k][2] for k in
                                            ("trained", "untrained", "pid")},
                                        ylabel="applied u", title=f"inputs (|u_i| <= {umax:g})"),
        "tracking_error": plot_signals(t, {k: res[k][3].clamp_min(1e-12) for k in res},
                                       ylabel="|x - x*|", logy=True, title="tracking error"),
    }
    for sgn in (-1, 1):
        figs["tracking_inputs"].axes[0].axhline(sgn * umax, color="k", ls=":", lw=0.8)
    return metrics, traj, figs, status, msg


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
    traj = {"t": t, "x": x, "u": u, "y": tr["plant.y"][:, 0], "x_hat": xa,
            "x_hat_frozen": xf, "W1": W1}
    status, message = tr.status, tr.message
    if cfg["tracking"]:
        tm, tt, tf, ts, tmsg = tracking_stage(cfg, ctx, recipe, out / tcfg["name"])
        metrics |= tm
        traj |= tt
        figs |= tf
        if status == "ok" and ts != "ok":
            status, message = ts, tmsg
        notes["tracking"] = (
            "trained DNN loaded from OUT/dnn, run series-parallel (x_hat' = A x_hat + "
            "W1 sigma(x) + u, same weights; the controller's W1 sigma(x) is then the model's "
            "estimate of f(x) - A x at the measured state, unlike sigma(x_hat)), Riccati law "
            f"K1 = {cfg['track_K1']} from the trained W1; u = sat(v1 + u2), v1 = x*' - A x* - "
            "W1 sigma(x) (6.9), u2 = -R^-1 P D* (local optimal 6.28, gain 1), P from "
            "A^T P + P A + P Lambda P + Q = 0 (6.25) with A = the identifier's, "
            f"Lambda = {cfg['track_Lambda']} I, Q = {cfg['track_Q']} I, R = {cfg['track_R']} I;"
            " so D*' = (A - R^-1 P) D* + d with d = f(x) - A x - W1 sigma(x) the model error: "
            "the tracking error scales with the identifier's error, which is what "
            "pre-training should lower. Not the exact (6.11) or derivative-estimate (6.18) "
            "compensators: with the true drift or a differentiated x they cancel f(x) "
            "whatever W1 is (u = x*' + A D* - f(x)), i.e. they need the plant model or a "
            "noise-amplifying derivative and would hide the identifier")
        notes["tracking_reference"] = (
            f"circle x1*' = x2*, x2*' = -sin(x1*), x*(0) = ({cfg['track_radius']}, 0) (period "
            "~6.7 s for radius 1; needs |u| <~ 2, inside |u_i| <= umax); plant x(0) = "
            f"{cfg['track_x0']} = x_hat(0); applied input clamped to |u_i| <= umax by a "
            "Saturation block (identifier and law see the applied input)")
        notes["tracking_metrics"] = (
            f"track_rms_error_* = RMS of |x - x*| over t >= {cfg['track_transient']} s; "
            "_all over the whole run; runs: trained / untrained (initial weights W1 = 0) with "
            "the law, *_frozen without it, pid = model-free PID Kp = "
            f"{cfg['track_pid_Kp']}, Ki = {cfg['track_pid_Ki']} (the tracking experiments' "
            "gains, not tuned here) with the same saturation; track_error_feedback_rate = "
            "the slowest rate of A - R^-1 P (the PID's proportional rate is Kp)")
    return ExperimentResult(trajectory=traj, metrics=metrics, figures=figs, notes=notes,
                            status=status, message=message)


@experiment("pipeline", help="main job: dataset -> Lightning/torchdiffeq training -> "
            "evaluation vs baselines -> on-line adaptation -> neuro tracking vs PID",
            defaults=DEFAULTS)
def pipeline(cfg: dict, ctx: RunContext) -> ExperimentResult:
    return run_pipeline(cfg, ctx)


@experiment("gradient-identification",
            help="design card: off-line torchdiffeq training of a DNN, then on-line adaptation "
                 "(the pipeline with a smaller budget)",
            defaults=DEFAULTS | {"n_trajectories": 24, "max_epochs": 6, "mlp_epochs": 6,
                                 "adapt_t_end": 20.0})
def gradient_identification(cfg: dict, ctx: RunContext) -> ExperimentResult:
    return run_pipeline(cfg, ctx)
