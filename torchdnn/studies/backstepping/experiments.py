"""Adaptive NN backstepping of strict-feedback plants with unknown delays (Ge, Hong & Lee
2003; ``docs/theory/backstepping.md``): the second-order example with its comparison variants, a
third-order example of ours, and a batched sweep of the design parameters (Remark 3.2).

Every run is one batched simulation: the variants (``backstepping_`` = the full
controller, ``nocomp_`` = without the delay-window term of ``k_i``, ``nonn_`` = without
the networks) or the sweep points are the samples of one batch, with
``on_divergence="freeze"`` so that a diverging sample keeps the others going.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from torchdnn.control.backstepping import AdaptiveBackstepping
from torchdnn.control.backstepping_blocks import SineReference
from torchdnn.control.backstepping_fused import FusedStep
from torchdnn.control.backstepping_loop import backstepping_loop
from torchdnn.plants.delay import GeExamplePlant, GeThirdOrderPlant
from torchdnn.plotting import plot_signals
from torchdnn.runner.base import ExperimentResult, RunContext, experiment
from torchdnn.runner.schema_rules import Cross, Rule, fixed_step_methods
from torchdnn.runner.schema_tables import GE0

VARIANTS = ("backstepping", "nocomp", "nonn")
#: display names of the swept design parameters (plot legends)
SYMBOLS = {"gamma": "Gamma", "sigma": "sigma", "eps0": "eps_i0", "c_z": "c_z"}


def _run(plant, ctrl, ref, cfg: dict, ctx: RunContext, batch: int):
    loop = backstepping_loop(plant, ctrl, ref).to(ctx.dtype)
    record = max(1, int(round(cfg["record_dt"] / cfg["dt"])))
    step = cfg.get("step", "loop")
    if step not in ("fused", "loop"):
        raise ValueError(f"step: expected 'fused' or 'loop', got {step!r}")
    own = {"compile": FusedStep()} if step == "fused" else {}
    return ctx.simulate(loop, cfg, batch=batch, record_every=record,
                        initial_history=plant.history_function("plant"),
                        on_divergence="freeze", **own)


def _sample_metrics(tr, b: int, n: int, transient: float) -> dict[str, float]:
    """RMS and max |z1| for t >= transient, max |u|, max weight norm, divergence time."""
    t = tr.t
    z1 = tr["ctrl.z"][:, b, 0]
    u = tr["ctrl.u"][:, b, 0]
    diverged = tr.diverged_at is not None and math.isfinite(float(tr.diverged_at[b]))
    late = (t >= transient) & torch.isfinite(z1)
    wn = torch.stack([tr[f"ctrl.W{i + 1}"][:, b].norm(dim=-1) for i in range(n)], -1)
    nan = float("nan")
    return {
        "rms_z1": nan if diverged or not bool(late.any())
        else float(z1[late].pow(2).mean().sqrt()),
        "max_z1": nan if diverged or not bool(late.any()) else float(z1[late].abs().max()),
        "max_u": float(u[torch.isfinite(u)].abs().max()),
        "max_weight_norm": float(wn[torch.isfinite(wn)].max()),
        "diverged": float(diverged),
        "divergence_time": float(tr.diverged_at[b]) if diverged else nan,
    }


def _traj(tr, n: int) -> dict:
    wn = torch.stack([tr[f"ctrl.W{i + 1}"].norm(dim=-1) for i in range(n)], -1)
    return {"t": tr.t, "x": tr["plant.x"], "x_ref": tr["ref.value"][..., 0],
            "z": tr["ctrl.z"], "u": tr["ctrl.u"], "alpha": tr["ctrl.alpha"],
            "k": tr["ctrl.k"], "weight_norms": wn, "I": tr["ctrl.I"]}


def _variant_run(plant, cfg: dict, ctx: RunContext, per_dim, box) -> tuple:
    n = plant.n
    ctrl = AdaptiveBackstepping(
        plant, gamma=cfg["gamma"], sigma=cfg["sigma"], eps0=cfg["eps0"], c_z=cfg["c_z"],
        compensate=[True, False, True], use_nn=[True, True, False], per_dim=per_dim,
        box=box, width=cfg["width"],
        integral_gain=cfg["integral_gain"], partials=cfg["partials"])
    ref = SineReference(cfg["ref_amplitude"], cfg["ref_omega"], order=n)
    tr = _run(plant, ctrl, ref, cfg, ctx, batch=len(VARIANTS))
    metrics: dict[str, float] = {}
    for b, name in enumerate(VARIANTS):
        for k, v in _sample_metrics(tr, b, n, cfg["transient"]).items():
            metrics[f"{name}_{k}"] = v
    metrics["run_s"] = float(tr.timings.get("run_s", float("nan")))
    t = tr.t
    figs = {
        "tracking": plot_signals(t, {f"x1 {v}": tr["plant.x"][:, b, 0]
                                     for b, v in enumerate(VARIANTS)}
                                 | {"y_d": tr["ref.value"][:, 0, 0]},
                                 ylabel="x1, y_d", title="output and reference"),
        "z1": plot_signals(t, {f"z1 {v}": tr["ctrl.z"][:, b, 0]
                               for b, v in enumerate(VARIANTS)},
                           ylabel="z1 = x1 - y_d", title="tracking error"),
        "u": plot_signals(t, {f"u {v}": tr["ctrl.u"][:, b, 0] for b, v in enumerate(VARIANTS)},
                          ylabel="u", title="control"),
        "weights": plot_signals(t, {f"|W{i + 1}| {v}": tr[f"ctrl.W{i + 1}"][:, b].norm(dim=-1)
                                    for b, v in enumerate(VARIANTS[:2]) for i in range(n)},
                                ylabel="weight norm", title="NN weight norms"),
    }
    status = "ok" if metrics["backstepping_diverged"] == 0 else "diverged"
    message = tr.message
    return tr, metrics, figs, status, message


_COMMON = {"dt": 2e-3, "method": "rk4", "compile": "trace", "record_dt": 0.01, "transient": 10.0,
           "gamma": 2.0, "sigma": 0.2, "eps0": 1.0, "c_z": 0.02, "width": 2.0,
           "integral_gain": None, "partials": "jvp", "step": "loop",
           "ref_amplitude": [0.5, 0.5], "ref_omega": [1.0, 0.5]}

# --show-config: one line per key, with its unit (see ``experiment(key_help=...)``);
# the Ge-Hong-Lee examples are dimensionless: "state units" for x, z, y_d.
BACKSTEPPING_HELP = {
    "t_end": "simulated horizon (s)",
    "dt": "integration step; at 2e-3 the nominal eps0 = 1 may lose tracking (so may 1e-3: "
          "a margin of the tuning, not of the step), eps0 = 0.25 stays bounded (s)",
    "method": "integration method: euler, heun, rk4 or a torchdiffeq method (-)",
    "record_dt": "recording interval, rounded to a whole number of steps dt (s)",
    "transient": "initial interval left out of the rms/max |z1| metrics (s)",
    "gamma": "adaptation gain gamma_i of Gamma_i = gamma_i I in the W_i law, eqs. 29/34/40 "
             "(-)",
    "sigma": "sigma-modification gain sigma_i > 0 of the W_i law, eqs. 29/34/40 (-)",
    "eps0": "design constant eps_i0 in (0, 2] of the gain k_i, eqs. 12-16 (-)",
    "c_z": "dead-zone width: p(z_i) = 1 if |z_i| >= c_z else 0, eq. 4 (state units)",
    "width": "width eta of the Gaussian RBF nodes, same for every step (state units)",
    "integral_gain": "c_Ui weighting I_i / z_i^2 in k_i; null: 1/eps_i0 as in the proof "
                     "(-)",
    "partials": "virtual-control partials: jvp (forward-mode AD, the recorded results of "
                "the second-order runs) or analytic (step 1 by the chain rule, ~20 % faster; "
                "the same maths in another rounding order) (-)",
    "step": "loop: the loop stepped as `compile` says, with `partials` (the recorded "
            "results); fused: the order-2 loop's fused RK4 step, compiled ahead of time once "
            "and cached on disk (torchdnn.sim.aot; the analytic partials' maths, equal to "
            "the loop to round-off over the first 3 s; `partials` and `compile` do not "
            "apply; the first run compiles for about a minute) (-)",
    "ref_amplitude": "amplitudes a_k of y_d = sum_k a_k sin(w_k t), per tone (state units)",
    "ref_omega": "angular frequencies w_k of the reference tones, per tone (rad/s)",
}
SWEEP_HELP = {
    **BACKSTEPPING_HELP,
    "gamma": "nominal adaptation gain gamma_i of the W_i law, eqs. 29/34/40 (-)",
    "sigma": "nominal sigma-modification gain sigma_i of the W_i law (-)",
    "eps0": "nominal design constant eps_i0 in (0, 2] of k_i, eqs. 12-16 (-)",
    "c_z": "nominal dead-zone width of p(z_i), eq. 4 (state units)",
    "sweep_gamma": "values of gamma swept one at a time, others nominal (-)",
    "sweep_sigma": "values of sigma swept one at a time, others nominal (-)",
    "sweep_eps0": "values of eps_i0 swept one at a time, others nominal (-)",
    "sweep_c_z": "values of c_z swept one at a time, others nominal (state units)",
}

_NOTES = {
    "controller": "Ge, Hong & Lee eqs. 4, 21/33/39, 29/34/40; gains derived from eqs. "
                  "12-16 (torchdnn.control.backstepping docstring): k_i = (1/eps_i0)"
                  "[1 + int_0^1 gbar_i] + c_Ui I_i / z_i^2, c_Ui = 1/eps_i0 unless "
                  "integral_gain is set",
    "integral": "I_i = int_{t - tau_max}^t U_i ds carried as a controller state, "
                "I_i' = U_i(t) - U_i(t - tau_max), one history read at tau_max",
    "networks": "Gaussian RBF on a grid of per_dim centres per input over [-box, box], "
                "width 2; W_i0 = 0, W_i(0) = 0",
    "A2.1": "xbar_{n-1}' from a derivative sensor (the plant's own vector field)",
    "variants": "backstepping_ = full; nocomp_ = k_i without the delay-window term; "
                "nonn_ = no W^T S term, weights frozen",
    "metrics": "rms/max |z1| over t >= transient (NaN for a diverged sample), max |u| and "
               "max weight norm over the run (up to divergence)",
}


#: the config rules of the delay-backstepping experiments (beside the shared ones)
BACKSTEPPING_RULES = {"eps0": Rule(gt=0.0, le=2.0), "c_z": GE0,  # c_z = 0: no dead zone
                      "integral_gain": Rule(nullable=True, type=float, gt=0.0),
                      "partials": Rule(choices=("analytic", "jvp")),
                      "step": Rule(choices=("fused", "loop")),
                      "ref_amplitude": Rule(free_shape=True, min_length=1),
                      "ref_omega": Rule(free_shape=True, min_length=1, gt=0.0),
                      "method": Rule(choices=fixed_step_methods)}  # delayed signals: fixed step
BACKSTEPPING_CROSS = (
    Cross(("ref_amplitude", "ref_omega"),
          lambda c: len(c["ref_amplitude"]) == len(c["ref_omega"]),
          "ref_amplitude and ref_omega of the same length (one entry per tone)"),)
SWEEP_RULES = {
    **BACKSTEPPING_RULES, "sweep_gamma": Rule(free_shape=True, gt=0.0),
    "sweep_sigma": Rule(free_shape=True, gt=0.0),
    "sweep_eps0": Rule(free_shape=True, gt=0.0, le=2.0),
    "sweep_c_z": Rule(free_shape=True, gt=0.0)}


@experiment("delay-backstepping",
            rules=BACKSTEPPING_RULES, cross=BACKSTEPPING_CROSS,
            help="Ge-Hong-Lee adaptive NN backstepping on the second-order delay example, "
                 "with the nocomp_ and nonn_ variants in one batch (docs/theory/backstepping.md)",
            defaults={**_COMMON, "t_end": 40.0, "dt": 1e-3}, key_help=BACKSTEPPING_HELP)
def delay_backstepping(cfg: dict, ctx: RunContext) -> ExperimentResult:
    """``y_d = 0.5 (sin t + sin 0.5 t)``, GeExamplePlant (tau = 1, 2 s, tau_max = 3 s,
    history 0.1), RBF grids of 3 centres per input on [-1, 1] (27 and 729 nodes).
    dt = 1e-3 as in ``docs/theory/backstepping.md``: at dt = 2e-3 the full controller diverges
    (t = 24.35 s with the autograd partials, 36.0 s with the forward-mode ones, 34.42 s
    with the analytic ones; a ramp of p over [c_z, 2 c_z] diverges at 8.8 s), but alone
    it diverges at 1e-3 too (35.88 s) with no mode amplified by the RK4 step
    (``benchmarks/backstepping_stability.py``): the nominal tuning's margin. With
    ``eps0=0.25`` every variant stays bounded at 2e-3 over 40 s. The chattering at the
    band edge amplifies round-off (two runs equal to 1e-12 until t = 3 s part by 1e-6 at
    3.9 s): at 1e-3 too, whether the full
    controller stays bounded over 40 s depends on round-off (bounded with the forward-mode
    partials, this experiment's default ``partials="jvp"``, which keeps its recorded
    results; 34.14 s with the analytic ones, ``--set partials=analytic``; 34.1 s with the
    autograd ones and one thread), so metrics after ~3 s reproduce only to their chaotic
    spread. ``--set step=fused`` (the analytic partials' maths in closed form, compiled
    ahead of time and cached) equals the traced loop to ~1e-11 over the first 3 s and its
    full controller stays bounded over 40 s too (rms |z1| 0.086 against 0.073: the
    spread). It is not the default: in the sweep the same round-off spread makes c_z =
    0.005 diverge at 10.6 s (bounded on the traced loop), and a cold compile takes about a
    minute (62 s at low load; docs/benchmarks.md)."""
    plant = GeExamplePlant()
    tr, metrics, figs, status, message = _variant_run(plant, cfg, ctx, 3, 1.0)
    return ExperimentResult(trajectory=_traj(tr, plant.n), metrics=metrics, figures=figs,
                            status=status, message=message,
                            notes={**_NOTES,
                                   "plant": "GeExamplePlant (docs/theory/backstepping.md)",
                                   "batch": list(VARIANTS)})


@experiment("delay-backstepping-order3",
            rules=BACKSTEPPING_RULES, cross=BACKSTEPPING_CROSS,
            help="the same controller on a third-order delay plant of ours (one negative "
                 "g_i), showing order-n generality",
            defaults={**_COMMON, "t_end": 10.0, "dt": 5e-3, "gamma": 0.2,
                      "ref_amplitude": [0.5], "ref_omega": [1.0], "transient": 5.0,
                      "partials": "analytic", "step": "loop"},
            key_help=BACKSTEPPING_HELP)
def delay_backstepping_order3(cfg: dict, ctx: RunContext) -> ExperimentResult:
    """GeThirdOrderPlant (tau = 0.5, 1, 1.5 s, tau_max = 2 s, signs +, -, +),
    ``y_d = 0.5 sin t``; RBF grids of 3, 2, 2 centres per input on [-1, 1] (27, 64, 512
    nodes: 3 per input would make 3^9 = 19683 nodes in step 3). Gamma = 0.2 (with the
    second-order tuning Gamma = 2 the weights of steps 2-3 grow and |z| reaches 10 within
    4 s, measured at dt = 5e-3)."""
    plant = GeThirdOrderPlant()
    tr, metrics, figs, status, message = _variant_run(plant, cfg, ctx, (3, 2, 2), 1.0)
    return ExperimentResult(trajectory=_traj(tr, plant.n), metrics=metrics, figures=figs,
                            status=status, message=message,
                            notes={**_NOTES, "plant": "GeThirdOrderPlant (ours)",
                                   "batch": list(VARIANTS)})


def sweep_points(cfg: dict) -> list[dict[str, float]]:
    """One-at-a-time grid around the nominal point: each design parameter over its list,
    the others nominal (the nominal point once)."""
    nominal = {"gamma": cfg["gamma"], "sigma": cfg["sigma"], "eps0": cfg["eps0"],
               "c_z": cfg["c_z"]}
    points = [dict(nominal)]
    for key in ("gamma", "sigma", "eps0", "c_z"):
        for v in cfg[f"sweep_{key}"]:
            if float(v) != float(nominal[key]):
                points.append({**nominal, key: float(v)})
    return points


def sweep_z1_figure(t, z1, names: list[str], cut: list[float]):
    """|z1| of each design point (``z1``: (T, B)) on a log axis, legend ``names``; a run
    cut at its divergence time (``cut[b]`` finite, else NaN) says so in its legend entry
    and ends with an ``x`` at its last finite sample."""
    fig = plot_signals(
        t, {name + (f" (diverged at t = {c:.2f} s)" if math.isfinite(c) else ""):
            z1[:, b].abs() for b, (name, c) in enumerate(zip(names, cut, strict=True))},
        ylabel="|z1|", logy=True,
        title="tracking error over the sweep; x: a diverged run ends there")
    ax = fig.axes[0]
    for line, c in zip(ax.get_lines(), cut, strict=True):
        x, y = np.asarray(line.get_xdata()), np.asarray(line.get_ydata())
        ok = np.isfinite(y)
        if math.isfinite(c) and ok.any():
            ax.plot(x[ok][-1], y[ok][-1], "x", ms=8, mew=2, color=line.get_color())
    return fig


@experiment("delay-backstepping-sweep",
            rules=SWEEP_RULES, cross=BACKSTEPPING_CROSS,
            help="batched sweep of Gamma, sigma, eps_i0 and c_z (Remark 3.2) in one "
                 "simulation of the second-order example",
            defaults={**_COMMON, "t_end": 20.0, "sweep_gamma": [0.5, 8.0],
                      "sweep_sigma": [0.05, 0.8], "sweep_eps0": [0.25, 0.5, 2.0],
                      "sweep_c_z": [0.005, 0.08]}, key_help=SWEEP_HELP)
def delay_backstepping_sweep(cfg: dict, ctx: RunContext) -> ExperimentResult:
    plant = GeExamplePlant()
    pts = sweep_points(cfg)
    col = lambda k: torch.tensor([[p[k]] for p in pts], dtype=torch.float64)  # noqa: E731
    ctrl = AdaptiveBackstepping(plant, gamma=col("gamma"), sigma=col("sigma"),
                                eps0=col("eps0"), c_z=col("c_z"), width=cfg["width"],
                                integral_gain=cfg["integral_gain"], partials=cfg["partials"])
    ref = SineReference(cfg["ref_amplitude"], cfg["ref_omega"], order=plant.n)
    tr = _run(plant, ctrl, ref, cfg, ctx, batch=len(pts))
    metrics: dict[str, float] = {}
    labels, names = [], []
    for b, p in enumerate(pts):
        changed = [k for k in p if p[k] != pts[0][k]]
        labels.append("nominal" if b == 0 else "_".join(f"{k}{p[k]:g}" for k in changed))
        names.append("nominal" if b == 0 else ", ".join(f"{SYMBOLS[k]} = {p[k]:g}"
                                                        for k in changed))
        for k, v in _sample_metrics(tr, b, plant.n, cfg["transient"]).items():
            metrics[f"{labels[-1]}_{k}"] = v
    metrics["run_s"] = float(tr.timings.get("run_s", float("nan")))
    cut = [metrics[f"{lab}_divergence_time"] for lab in labels]
    figs = {"z1": sweep_z1_figure(tr.t, tr["ctrl.z"][:, :, 0], names, cut)}
    return ExperimentResult(trajectory=_traj(tr, plant.n), metrics=metrics, figures=figs,
                            status=tr.status, message=tr.message,
                            notes={**_NOTES, "sweep": {"points": pts, "labels": labels}})
