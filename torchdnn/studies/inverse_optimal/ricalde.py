"""Inverse optimal tracking with input saturation via a RHONN (Ricalde & Sanchez, CDC 2003, §V).

Plant: modified Van der Pol (eq. 32), reference: Duffing (eq. 33); series-parallel RHONN
(eq. 34) with the 12 tanh terms of §V and A = -5 I, robust law (13); bounded
inverse-optimal law (22) switched on at t_on = 5 s (identification alone before).
"""

from __future__ import annotations

import time
from typing import Any

import torch
from torch import Tensor

from torchdnn.control.inverse_optimal import BoundedInverseOptimalControl, ultimate_bound_beta
from torchdnn.identifiers.rhonn import RHONN
from torchdnn.laws.projection import SigmaModificationLaw
from torchdnn.plants.chaotic import DuffingReference, ModifiedVanDerPol
from torchdnn.plotting import (
    compare_states,
    legend_outside,
    phase_portrait,
    plot_signals,
)
from torchdnn.runner.base import ExperimentResult, RunContext, experiment
from torchdnn.runner.schema_rules import Cross, Rule, choices_of
from torchdnn.runner.schema_tables import GE0, GT0
from torchdnn.runner.sweep import batched_sweep, per_sample
from torchdnn.sim import ClosedLoop

NOTES = {
    "paper": "Ricalde & Sanchez, CDC 2003, section V (figures 1-4)",
    "A": "A = -lambda I with lambda = 5 (paper: A = -5 I)",
    "terms": "z(x_p): the 12 tanh terms of section V (t_k = tanh(x_pk))",
    "law": "robust law (13), switching sigma-modification row-wise, e_i = x_hat - x_p",
    "control": "law (22) as reconstructed in docs/theory/inverse_optimal.md, followed by the "
               "radial "
               "projection onto |u| <= umax (inactive inside Lf2 <= umax |e|), so |u| <= umax "
               "(Euclidean) by construction; u = 0 before t_on (identification alone)",
    "not_in_paper": "w_b = 0.5, W(0) = 0, x_hat(0) = 0 (our choices); plant x_p(0) = (0, 0.5), "
                    "reference x_r(0) = (1, 0) from the paper",
    "input_to_rhonn": "the RHONN receives the same u as the plant (|u| <= umax_plant, so "
                      "sat(u) = u)",
    "integrator": "explicit Euler, dt = 1e-3 s: near e = 0 the law switches like a unit-vector "
                  "control, so higher-order Runge-Kutta stages gain nothing; eps > 0 smooths it",
    "cost": "J = V(t_end) + int_{t_on}^{t_end} (l + u^T R u) dt with R^{-1} = 2k I and l from "
            "the HJB (29) (the controller's state J); compared with V(t_on). Identity along the "
            "run: J = V(t_on) + int e^T A e + int (e^T w_per - w_b |e|) + int k|e|^2 (1-s)^2/2",
    "total_variation": "total variation of u summed over the recorded samples (every "
                       "record_every steps); the step-scale switching is larger",
}


def ricalde_loop(*, gamma: float = 25.0, w_max: float = 5.0, sigma: float = 5.0,
                 law_mode: str = "switching", lam: float = 5.0, chi=2.1, phi=0.1, w_b=0.5,
                 umax=5.0, eps=0.0, t_on: float = 5.0, plant_umax: float = 5.0) -> ClosedLoop:
    """The closed loop of Ricalde §V: plant, reference, RHONN, robust law, controller.

    Controller parameters may be per-sample tensors (B,) for batched scenarios."""
    plant = ModifiedVanDerPol(umax=plant_umax)
    ref = DuffingReference()
    rhonn = RHONN(2, A=-lam, dtype=torch.float64)
    law = SigmaModificationLaw(rhonn, gamma=gamma, w_max=w_max, sigma=sigma, mode=law_mode)
    ctrl = BoundedInverseOptimalControl(rhonn, ref, chi=chi, phi=phi, w_b=w_b, umax=umax,
                                        eps=eps, t_on=t_on)
    wiring = {"plant.u": "ctrl.u", "rhonn.u": "ctrl.u", "rhonn.x": "plant.x",
              "rhonn.W": "law.W", "law.x_hat": "rhonn.x_hat", "law.x": "plant.x",
              "ctrl.x": "plant.x", "ctrl.x_ref": "ref.x", "ctrl.W": "law.W"}
    return ClosedLoop({"plant": plant, "ref": ref, "rhonn": rhonn, "law": law, "ctrl": ctrl},
                      wiring)


def _trapz(y: Tensor, t: Tensor, mask: Tensor) -> Tensor:
    """Trapezoidal integral of y (T, B) over the samples where ``mask`` (T,) holds."""
    y, t = y[mask], t[mask]
    if len(t) < 2:
        return torch.zeros(y.shape[1:], dtype=y.dtype)
    return (0.5 * (y[1:] + y[:-1]) * (t[1:] - t[:-1]).unsqueeze(-1)).sum(0)


def tracking_metrics(loop: ClosedLoop, tr, *, t_on: float, window: float, w_b,
                     settle_tol: float = 0.05) -> dict[str, Tensor]:
    """Per-sample (B,) metrics of a Ricalde run (see the experiment doc)."""
    t = tr.t
    xp, xr, x_hat, u, W = (tr["plant.x"], tr["ref.x"], tr["rhonn.x_hat"], tr["ctrl.u"],
                           tr["law.W"])
    e = xp - xr
    en = e.norm(dim=-1)  # (T, B)
    last = t >= t[-1] - window + 1e-9
    on = t >= t_on - 1e-9
    i_on = int(torch.nonzero(on)[0])
    unorm = u.norm(dim=-1)
    V = tr["ctrl.V"]
    s = tr["ctrl.s"]
    k = tr["ctrl.k"]
    J = V[-1] + tr["ctrl.J"][-1]
    # terms of the exact identity for J (module NOTES["cost"]), trapezoid on the record
    rhonn, plant = loop.blocks["rhonn"], loop.blocks["plant"]
    A = rhonn.A.to(xp.dtype)
    Wz = (W * rhonn.terms(xp).unsqueeze(-2)).sum(-1)  # type: ignore[operator]  # a RHONN
    fp = plant.equations(t.reshape(-1, *([1] * (xp.dim() - 2))), xp, u)  # type: ignore[operator]  # a Plant
    w_per = fp - xp @ A.T - Wz - u
    w_b = torch.as_tensor(w_b, dtype=xp.dtype)
    term_A = _trapz((e @ A.T * e).sum(-1), t, on)
    term_w = _trapz((e * w_per).sum(-1) - w_b * en, t, on)
    term_s = _trapz(0.5 * k * en**2 * (1 - s) ** 2, t, on)
    V_on = V[i_on]
    # settling: first time after t_on from which |e| stays below settle_tol
    above = (en > settle_tol) & on.unsqueeze(-1)
    idx = torch.arange(len(t)).unsqueeze(-1).expand_as(above)
    last_above = torch.where(above, idx, torch.full_like(idx, -1)).max(0).values
    last_above = last_above.clamp(min=i_on - 1)  # never left the band: settled at t_on
    settle = torch.where(last_above + 1 < len(t), t[(last_above + 1).clamp(max=len(t) - 1)],
                         torch.full_like(t[:1], float("inf")).expand_as(last_above))
    after = on & (t <= t_on + 1.0)
    pre = (t >= t_on - 1.0) & (t < t_on)
    return {
        "rms_tracking_error": e[last].pow(2).mean((0, -1)).sqrt(),
        "max_tracking_error": en[last].max(0).values,
        "settling_time": settle - t_on,
        "rms_identification_error_before_on": (x_hat - xp)[pre].pow(2).mean((0, -1)).sqrt(),
        "max_abs_u": unorm.max(0).values,
        "max_abs_u_component": u.abs().amax((0, -1)),
        "u_norm_at_switch_on": unorm[i_on],
        "projection_active_time_first_s": _trapz((s < 1).to(xp.dtype), t, after),
        "fraction_projection_active": (s[on] < 1).to(xp.dtype).mean(0),
        "total_variation_u": (u[1:] - u[:-1]).abs().sum((0, -1)),
        "J": J, "V_switch_on": V_on, "J_minus_V_switch_on": J - V_on,
        "J_term_Ae": term_A, "J_term_disturbance": term_w, "J_term_projection": term_s,
        "J_identity_residual": J - (V_on + term_A + term_w + term_s),
        "J_full_drift": J - term_A,  # J with e^T A e counted in LfV (the paper's f_t)
        "max_w_per_after_on": w_per.norm(dim=-1)[on].max(0).values,
        "max_weight_row_norm": W.norm(dim=-1).amax((0, -1)),
    }


#: units of the metrics of :func:`tracking_metrics` (fnmatch patterns, first match wins)
RICALDE_UNITS = {"settling_time": "s", "projection_active_time_first_s": "s",
                 "*tracking_error*": "state units", "*identification_error*": "state units",
                 "*_u*": "input units", "u_norm*": "input units", "max_w_per*": "state units/s",
                 "J*": "state units^2", "V_*": "state units^2", "max_weight_row_norm": "-"}

DEFAULTS = {"t_end": 20.0, "dt": 1e-3, "method": "euler", "record_every": 10, "t_on": 5.0,
            "umax": 5.0, "gamma": 25.0, "w_max": 5.0, "sigma": 5.0, "law_mode": "switching",
            "lam": 5.0, "chi": 2.1, "phi": 0.1, "w_b": 0.5, "eps": 0.0, "window": 10.0,
            "compile": "trace"}

# --show-config: one line per key, with its unit (see ``experiment(key_help=...)``)
RICALDE_HELP = {
    "t_on": "time the controller is switched on; identification alone before (s)",
    "umax": "controller bound |u| <= umax (Euclidean) (plant input units)",
    "gamma": "learning rate of the sigma-modification law (-)",
    "w_max": "weight norm bound of the sigma-modification law (-)",
    "sigma": "sigma-modification leakage rate (1/s)",
    "law_mode": "sigma modification: switching, continuous or projection (-)",
    "lam": "RHONN A = -lam I (1/s)",
    "chi": "chi > 1 of the inverse-optimal gain, eq. 22 (-)",
    "phi": "phi > 0 of the inverse-optimal gain; ultimate bound shrinks with it (state units)",
    "w_b": "assumed bound w_b of the unmodelled term, e^T w_per <= w_b |e| (state units/s)",
    "eps": "smoothing of |e| in the gain, sqrt(|e|^2 + eps^2); 0 = switching (state units)",
    "window": "final interval over which the tracking error metrics are taken (s)",
    "phis": "swept values of phi (state units)",
    "chis": "swept values of chi (-)",
    "umaxs": "swept values of umax (plant input units)",
}


RICALDE_RULES = {"eps": GE0, "chi": Rule(gt=1.0), "phi": GT0, "w_b": GE0}
TRACKING_RULES = {**RICALDE_RULES, "w_max": GT0,
                  "law_mode": Rule(choices=choices_of("torchdnn.laws.projection", "MODES")),
                  "lam": GT0}
WINDOW_CROSS = (
    Cross(("window", "t_end"), lambda c: c["window"] <= c["t_end"], "window <= t_end"),)
SWEEP_RULES = {**RICALDE_RULES, "phis": Rule(free_shape=True, gt=0.0),
               "chis": Rule(free_shape=True, gt=1.0),
               "umaxs": Rule(free_shape=True, gt=0.0)}
SWEEP_CROSS = (
    *WINDOW_CROSS,
    Cross(("phis", "chis", "umaxs"), lambda c: bool(c["phis"] or c["chis"] or c["umaxs"]),
          "at least one swept value in phis, chis or umaxs"))


@experiment("ricalde-tracking",
            rules=TRACKING_RULES, cross=WINDOW_CROSS,
            help="Ricalde & Sanchez 2003: RHONN + bounded inverse-optimal tracking (figs. 1-4)",
            defaults=DEFAULTS, key_help=RICALDE_HELP, metric_units=RICALDE_UNITS)
def ricalde_tracking(cfg: dict, ctx: RunContext) -> ExperimentResult:
    loop = ricalde_loop(gamma=cfg["gamma"], w_max=cfg["w_max"], sigma=cfg["sigma"],
                        law_mode=cfg["law_mode"], lam=cfg["lam"], chi=cfg["chi"],
                        phi=cfg["phi"], w_b=cfg["w_b"], umax=cfg["umax"], eps=cfg["eps"],
                        t_on=cfg["t_on"]).to(ctx.dtype)
    start = time.perf_counter()
    tr = ctx.simulate(loop, cfg)
    wall = time.perf_counter() - start
    m = tracking_metrics(loop, tr, t_on=cfg["t_on"], window=cfg["window"], w_b=cfg["w_b"])
    metrics = {k: float(v[0]) for k, v in m.items()}
    metrics["simulation_wall_s"] = wall
    t = tr.t
    xp, xr, x_hat, u, W = (tr["plant.x"][:, 0], tr["ref.x"][:, 0], tr["rhonn.x_hat"][:, 0],
                           tr["ctrl.u"][:, 0], tr["law.W"][:, 0])
    e = xp - xr
    fig_u = plot_signals(t, {"u": u, "|u|": u.norm(dim=-1)}, ylabel="u",
                         title="applied inputs (paper fig. 4)")
    for sgn in (1, -1):
        fig_u.axes[0].axhline(sgn * cfg["umax"], color="k", ls=":", lw=0.8)
    cost = tr["ctrl.V"][:, 0] + tr["ctrl.J"][:, 0]
    on = t >= cfg["t_on"] - 1e-9
    eAe = (e @ loop.blocks["rhonn"].A.to(e.dtype).T * e).sum(-1)[on]
    t_on_s = t[on]
    cum_Ae = torch.cat([eAe.new_zeros(1), torch.cumsum(
        0.5 * (eAe[1:] + eAe[:-1]) * (t_on_s[1:] - t_on_s[:-1]), 0)])
    figures = {
        "states": compare_states(t, {"reference": xr, "plant": xp, "RHONN": x_hat},
                                 title="reference and plant states (paper fig. 1)"),
        "phase_reference": phase_portrait({"reference (Duffing)": xr},
                                          title="reference phase portrait (paper fig. 2)"),
        "phase_plant": phase_portrait({"plant (Van der Pol)": xp},
                                      title="plant phase portrait (paper fig. 3)"),
        "inputs": fig_u,
        "tracking_error": plot_signals(t, {"|e|": e.norm(dim=-1).clamp_min(1e-12)},
                                       ylabel="|x_p - x_r|", logy=True,
                                       title="tracking error"),
        "weights": plot_signals(t, {"W": W.reshape(len(t), -1)}, ylabel="W",
                                title="RHONN weights, robust law (13)"),
        "cost": plot_signals(t_on_s, {"J(t) = V + int(l + u'Ru)": cost[on],
                                      "J(t) with e'Ae counted in LfV": cost[on] - cum_Ae,
                                      "V(t_on)": torch.full_like(t_on_s,
                                                                 metrics["V_switch_on"])},
                             ylabel="J", title="cost functional (28) from switch-on"),
    }
    notes: dict[str, Any] = dict(NOTES)
    notes["beta_phi"] = float(ultimate_bound_beta(cfg["phi"], cfg["chi"], cfg["w_b"]))
    return ExperimentResult(
        trajectory={"t": t, "x": xp, "u": u, "x_ref": xr, "x_hat": x_hat, "W": W,
                    "e": e, "k": tr["ctrl.k"][:, 0], "s": tr["ctrl.s"][:, 0],
                    "V": tr["ctrl.V"][:, 0], "J": cost},
        metrics=metrics, figures=figures, notes=notes, status=tr.status, message=tr.message)


SWEEP_DEFAULTS = {"t_end": 15.0, "dt": 1e-3, "method": "euler", "compile": "trace",
                  "record_every": 10,
                  "t_on": 5.0, "window": 5.0, "chi": 2.1, "phi": 0.1, "umax": 5.0, "w_b": 0.5,
                  "eps": 0.0, "phis": [0.02, 0.1, 0.5, 2.0], "chis": [1.2, 2.1, 4.0],
                  "umaxs": [0.5, 1.0, 2.0, 5.0]}


def sweep_scenarios(cfg: dict) -> list[dict[str, Any]]:
    """One scenario per swept value: phi (others at their defaults), chi, umax."""
    base = {"chi": cfg["chi"], "phi": cfg["phi"], "umax": cfg["umax"]}
    out = []
    for key, values in (("phi", cfg["phis"]), ("chi", cfg["chis"]), ("umax", cfg["umaxs"])):
        for v in values:
            out.append(base | {key: float(v), "name": f"{key}_{v:g}"})
    return out


@experiment("ricalde-sweep",
            rules=SWEEP_RULES, cross=SWEEP_CROSS,
            help="Ricalde & Sanchez 2003: batched sweep over phi, chi, umax (ultimate bound)",
            defaults=SWEEP_DEFAULTS, key_help=RICALDE_HELP)
def ricalde_sweep(cfg: dict, ctx: RunContext) -> ExperimentResult:
    scen = sweep_scenarios(cfg)
    par = {k: torch.tensor([s[k] for s in scen], dtype=torch.float64)
           for k in ("chi", "phi", "umax")}
    loop = ricalde_loop(chi=par["chi"], phi=par["phi"], umax=par["umax"], w_b=cfg["w_b"],
                        eps=cfg["eps"], t_on=cfg["t_on"]).to(ctx.dtype)
    start = time.perf_counter()
    tr = ctx.simulate(loop, cfg, batch=len(scen))
    wall = time.perf_counter() - start
    m = tracking_metrics(loop, tr, t_on=cfg["t_on"], window=cfg["window"], w_b=cfg["w_b"])
    beta = ultimate_bound_beta(par["phi"], par["chi"], cfg["w_b"])
    metrics: dict[str, float] = {"simulation_wall_s": wall, "scenarios": float(len(scen))}
    for i, s in enumerate(scen):
        for key in ("rms_tracking_error", "max_tracking_error", "max_abs_u",
                    "total_variation_u", "J", "V_switch_on"):
            metrics[f"{key}_{s['name']}"] = float(m[key][i])
        metrics[f"beta_{s['name']}"] = float(beta[i])
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for ax, key in zip(axes, ("phi", "chi", "umax"), strict=True):
        idx = [i for i, s in enumerate(scen) if s["name"].startswith(key + "_")]
        xs = [scen[i][key] for i in idx]
        ax.set_xlabel(key)
        if not idx:
            ax.text(0.5, 0.5, f"{key} not swept", ha="center", transform=ax.transAxes)
            continue
        ax.plot(xs, [float(m["max_tracking_error"][i]) for i in idx], "o-",
                label=f"max |e| (last {cfg['window']:g} s)")
        ax.plot(xs, [float(m["rms_tracking_error"][i]) for i in idx], "s--", label="RMS e")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    lines = next((list(ax.get_lines()) for ax in axes if ax.get_lines()), [])
    if lines:
        legend_outside(axes[-1], handles=lines)
    axes[0].set_ylabel("tracking error [state units]")
    fig.suptitle("ultimate bound vs phi, chi, umax (batched sweep)")
    fig.tight_layout()
    t = tr.t
    e = tr["plant.x"] - tr["ref.x"]
    fig_e = plot_signals(t, {s["name"]: e[:, i].norm(dim=-1).clamp_min(1e-12)
                             for i, s in enumerate(scen)}, ylabel="|e|", logy=True,
                         title="tracking error per scenario")
    return ExperimentResult(
        trajectory={"t": t, "x": tr["plant.x"], "u": tr["ctrl.u"], "x_ref": tr["ref.x"],
                    "x_hat": tr["rhonn.x_hat"], "W": tr["law.W"]},
        metrics=metrics, figures={"sweep": fig, "errors": fig_e},
        notes=NOTES | {"scenarios": [s["name"] for s in scen],
                       "batched": "all scenarios in one batch: per-sample chi, phi, umax (B,)"},
        status=tr.status, message=tr.message)


@batched_sweep("ricalde-tracking", keys=("chi", "phi", "umax"))
def ricalde_batch(cfg: dict, variants: list[dict], ctx: RunContext):
    """``ricalde-tracking``'s variants over ``chi``, ``phi``, ``umax`` (per-sample parameters
    of eq. 22) as one batched run: one metrics dict and one status per variant."""
    par = {k: torch.tensor([float(v.get(k, cfg[k])) for v in variants], dtype=torch.float64)
           for k in ("chi", "phi", "umax")}
    loop = ricalde_loop(gamma=cfg["gamma"], w_max=cfg["w_max"], sigma=cfg["sigma"],
                        law_mode=cfg["law_mode"], lam=cfg["lam"], chi=par["chi"],
                        phi=par["phi"], w_b=cfg["w_b"], umax=par["umax"], eps=cfg["eps"],
                        t_on=cfg["t_on"]).to(ctx.dtype)
    tr = ctx.simulate(loop, cfg, batch=len(variants), on_divergence="freeze")
    m = tracking_metrics(loop, tr, t_on=cfg["t_on"], window=cfg["window"], w_b=cfg["w_b"])
    return per_sample(m, tr, len(variants))
