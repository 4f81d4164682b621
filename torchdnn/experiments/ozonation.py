"""Ozonation: neuro-observer of the compounds and least squares of the rate constants
(book 9.5-9.7, experiments 9.7.1 and 9.7.2).

Loop: reactor (9.3, 9.4, 9.13) -> reconstruction of Qbar and y from the measured c_gas
(9.7, 9.11; optional noise on c_gas) -> observer -> regressor ``phi_i = x_i Qbar / v_liq``,
``z_i = -x_i'`` -> continuous least squares with projection (9.31, 9.32).

``observer="neuro"``: the neuro-observer (9.18)-(9.21) with the printed 9.7.1 design.
``observer="oracle"``: the true concentrations and their true derivative (not measurable;
a reference that isolates the least squares from the observer). ``q_source="exact"`` feeds
the true Q instead of Qbar (a reference that isolates the reconstruction 9.7).

Defaults: dt = 0.1 s (RK4; the fastest time constant, 1/(Ksat + sum k c) ~ 0.09 s in 9.7.2
at t = 0, is within RK4's stability range; dt = 0.05 changes the final k by < 1e-3
relative), t_end = 150 s (the book's claim is about 100 s), eta = 1e-3 in the scaled
units of the regressor (``int phi_1^2`` over the run is 1.8 in 9.7.1 and only 0.063 in
9.7.2, so the prior's weight ``eta / (eta + int phi^2)`` ends below 2 %).
"""

from __future__ import annotations

import math

import torch

from torchdnn.experiments.base import ExperimentResult, RunContext, experiment
from torchdnn.experiments.plotting import compare_states, plot_signals
from torchdnn.laws.least_squares import LeastSquaresLaw
from torchdnn.observers.ozonation import (
    OracleConcentrations,
    OzonationNeuroObserver,
    RateRegressor,
    check_observability,
    settling_time,
)
from torchdnn.plants.ozonation import OzonationMeasurement, OzonationReactor
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.sim.signals import RandomSteps

PRESETS = ("9.7.1", "9.7.2")


def estimation_loop(preset: str = "9.7.1", *, observer: str = "neuro", eta: float = 1e-3,
                    K0=(0.1, 0.1), h: float = 1.0, noise: float = 0.0,
                    noise_hold: float = 0.5, t_end: float = 300.0, seed: int = 0,
                    c_plus: str = "pinv", t_on: float | None = None, q_source: str = "qbar"
                    ) -> tuple[ClosedLoop, OzonationReactor, RateRegressor]:
    """The estimation loop. ``K0`` (N,) l/(mol s) and ``eta`` (scaled units of
    :class:`RateRegressor`: ``phi`` in 1e-5 mol/l x 1e-8 mol, so ``eta`` in those^2 s);
    ``noise``: standard deviation of the c_gas measurement noise relative to
    ``c_gas_in`` (uniform random levels held ``noise_hold`` s). ``t_on``: the least
    squares starts at ``t_on`` s (default ``h``: Qbar needs ``c_gas(t - h)``).
    ``q_source``: ``"qbar"`` (Qbar, 9.7) or ``"exact"`` (the reactor's Q, a reference).
    Returns the loop, the reactor and the regressor (for the units of ``theta``)."""
    if preset not in PRESETS:
        raise ValueError(f"preset: expected one of {PRESETS}, got {preset!r}")
    if observer not in ("neuro", "oracle"):
        raise ValueError(f"observer: expected 'neuro' or 'oracle', got {observer!r}")
    if not noise >= 0:
        raise ValueError(f"noise: expected >= 0 (relative std of c_gas), got {noise}")
    r = OzonationReactor.preset(preset)
    gen = None
    if noise > 0:
        a = math.sqrt(3.0) * noise * r.c_gas_in / r.cgas_scale  # uniform: std = a / sqrt(3)
        gen = RandomSteps(1, noise_hold, t_end + h + noise_hold, -a, a, seed=seed)
    meas = OzonationMeasurement(r, h=h, noise=gen)
    reg = RateRegressor(r.N, Q_scale=r.Q_scale, v_liq=r.v_liq,
                        t_on=h if t_on is None else t_on)
    K0_t = torch.as_tensor(K0, dtype=torch.float64).reshape(-1)
    if K0_t.shape != (r.N,):
        raise ValueError(f"K0: expected {r.N} initial rate constants, got {K0_t.tolist()}")
    if bool((K0_t < 0).any()):
        raise ValueError(f"K0: expected >= 0 (projection k >= 0, book 9.32), got "
                         f"{K0_t.tolist()}")
    ls = LeastSquaresLaw(r.N, eta=eta, theta0=reg.to_theta(K0_t), form="information")
    if q_source not in ("qbar", "exact"):
        raise ValueError(f"q_source: expected 'qbar' (9.7) or 'exact' (the true Q), got "
                         f"{q_source!r}")
    blocks = {"plant": r, "meas": meas, "truth": OracleConcentrations(r), "reg": reg,
              "ls": ls}
    wiring = {"meas.x": "plant.x", "truth.x": "plant.x", "ls.phi": "reg.phi",
              "ls.y": "reg.z",
              "reg.Qbar": "meas.Qbar" if q_source == "qbar" else "truth.Q"}
    if observer == "neuro":
        blocks["obs"] = OzonationNeuroObserver(c_plus=c_plus,
                                               x0=(r.c0 / r.c_scale).tolist())
        wiring.update({"obs.y": "meas.y", "reg.x_hat": "obs.x", "reg.x_dot": "obs.x_dot"})
    else:
        wiring.update({"reg.x_hat": "truth.c", "reg.x_dot": "truth.c_dot"})
    return ClosedLoop(blocks, wiring), r, reg


@experiment("ozonation-estimation",
            help="neuro-observer of the compounds and LS with projection of the rate "
                 "constants (book 9.5-9.7; preset 9.7.1 or 9.7.2)",
            defaults={"preset": "9.7.1", "observer": "neuro", "q_source": "qbar",
                      "t_end": 150.0, "dt": 0.1, "record_every": 5, "h": 1.0, "t_on": None,
                      "eta": 1e-3, "K0": [0.1, 0.1], "noise": 0.0, "noise_hold": 0.5,
                      "c_plus": "pinv", "tol": 0.05, "transient": 5.0},
            key_help={
                "preset": "book experiment: 9.7.1 or 9.7.2 (-)",
                "observer": "'neuro' (9.18-9.21) or 'oracle' (true c and c', a reference) (-)",
                "q_source": "'qbar' (Qbar reconstructed by 9.7) or 'exact' (true Q, a "
                            "reference) (-)",
                "h": "backward-difference step of c_gas in the reconstruction 9.6-9.7 (s)",
                "t_on": "start of the least squares; null: h (s)",
                "eta": "prior weight of the least squares, Gamma(0) = 1/eta "
                       "([1e-5 mol/l x 1e-8 mol]^2 s)",
                "K0": "initial rate constants k(0), one per compound (l mol^-1 s^-1)",
                "noise": "std of the c_gas measurement noise relative to c_gas_in (-)",
                "noise_hold": "hold time of the uniform random noise levels (s)",
                "c_plus": "observer C+: 'pinv' (C^T / |C|^2) or 'transpose' (printed N) (-)",
                "tol": "relative tolerance |k_hat - k| / k of the t_within_tol metrics (-)",
                "transient": "initial interval left out of the Qbar error metric (s)",
            })
def ozonation_estimation(cfg: dict, ctx: RunContext) -> ExperimentResult:
    loop, r, reg = estimation_loop(cfg["preset"], observer=cfg["observer"], eta=cfg["eta"],
                                   K0=cfg["K0"], h=cfg["h"], noise=cfg["noise"],
                                   noise_hold=cfg["noise_hold"], t_end=cfg["t_end"],
                                   seed=ctx.seed, c_plus=cfg["c_plus"], t_on=cfg["t_on"],
                                   q_source=cfg["q_source"])
    loop = loop.to(ctx.dtype)
    tr = simulate(loop, (0.0, cfg["t_end"]), cfg["dt"], record_every=cfg["record_every"],
                  progress=ctx.progress, dtype=ctx.dtype, device=ctx.device,
                  on_divergence="return")
    t, x = tr.t, tr["plant.x"][:, 0]
    p = r.physical(x)
    c, Q = p["c"], p["Q"]
    xh = tr["obs.x"][:, 0] if cfg["observer"] == "neuro" else tr["truth.c"][:, 0]
    c_hat = xh * r.c_scale
    k_hat = reg.to_rate_constant(tr["ls.theta_plus"][:, 0])
    k = r.k.to(k_hat)
    rel = (k_hat - k).abs() / k
    Qbar = tr["meas.Qbar"][:, 0, 0] * r.Q_scale
    y = tr["meas.y"][:, 0, 0] * r.c_scale
    late = t >= cfg["transient"]
    dQ = r.rates(x)["Q"]
    obs = check_observability(r.k, Q, v_liq=r.v_liq, t=t)
    c0 = r.c0.to(c)
    metrics = {
        **{f"k{i + 1}_final_rel_err": float(rel[-1, i]) for i in range(r.N)},
        **{f"k{i + 1}_final": float(k_hat[-1, i]) for i in range(r.N)},
        "t_within_tol": settling_time(t, rel, cfg["tol"]),
        **{f"t_within_tol_k{i + 1}": settling_time(t, rel[:, i:i + 1], cfg["tol"])
           for i in range(r.N)},
        "c_rms_error": float((c_hat - c).pow(2).mean().sqrt()),
        **{f"c{i + 1}_rel_rms_error": float((c_hat - c)[:, i].pow(2).mean().sqrt() / c0[i])
           for i in range(r.N)},
        "sum_rel_rms_error": float((c_hat.sum(-1) - c.sum(-1)).pow(2).mean().sqrt()
                                   / c0.sum()),
        "estimate_asymmetry": float((c_hat[:, 0] - c_hat[:, 1]).abs().max() / c0.max())
        if r.N > 1 else 0.0,
        "Qbar_rel_rms_error": float((Qbar - Q)[late].pow(2).mean().sqrt() / r.Qmax),
        "observability_min_rel_det": float(obs.rel_det.min()),
    }
    names = [f"c{i + 1} [mol/l]" for i in range(r.N)]
    figures = {
        "concentrations": compare_states(t, {"true c": c, f"{cfg['observer']} estimate": c_hat},
                                         names=names,
                                         title=f"compounds and their estimates ({cfg['preset']})"),
        "rate_constants": plot_signals(t, {**{f"k{i + 1}_hat / k{i + 1}": k_hat[:, i] / k[i]
                                              for i in range(r.N)},
                                           f"1 + {cfg['tol']:g}": 1 + cfg["tol"] + 0 * t,
                                           f"1 - {cfg['tol']:g}": 1 - cfg["tol"] + 0 * t},
                                       ylabel="k_hat / k [-]",
                                       title="rate-constant estimates relative to the true k "
                                             "(LS 9.31)"),
        "reconstruction": plot_signals(t, {"Q [mol]": Q, "Qbar [mol]": Qbar},
                                       ylabel="mol", title="dissolved ozone and Qbar (9.7)"),
    }
    traj = {"t": t, "x": x, "u": torch.zeros(len(t), 0, dtype=x.dtype), "c": c,
            "c_hat": c_hat, "k_hat": k_hat, "y": y, "y_true": c.sum(-1), "Qbar": Qbar,
            "Q": Q, "dQ": dQ, "c_gas": p["c_gas"], "Gamma": tr["ls.Gamma"][:, 0]}
    if cfg["observer"] == "neuro":
        traj["W"] = tr["obs.W"][:, 0]
        traj["e"] = tr["obs.e"][:, 0, 0]
    return ExperimentResult(
        trajectory=traj, metrics=metrics, figures=figures, status=tr.status,
        message=tr.message,
        notes={"parameters": r.params(), "preset": cfg["preset"],
               "observer": "neuro: book 9.18-9.21 with A = -1.5 I, K = (3, 3), delta = 0.1, "
                           "D = 5 I, printed P and W* (entry (2,1) exponent taken -6), "
                           "x(0) = c(0), on concentrations scaled by 1e-5 mol/l; oracle: "
                           "true c and c' (reference)",
               "least_squares": "book 9.31 per compound, phi_i = x_i Qbar (1e-5 mol/l x "
                                "1e-8 mol), theta_i = k_i 1e-8 / v_liq; Gamma(0) = 1/eta; "
                                "projection k >= 0 (9.32)",
               "noise": "uniform random levels on c_gas, std = noise * c_gas_in, held "
                        "noise_hold s",
               "t_within_tol": "first time after which every |k_hat - k| / k <= tol (inf: "
                               "not at the end)"},
    )
