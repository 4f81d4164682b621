"""Ozonation: the rate constants of the compounds from the measured outlet gas (book 9.5-9.7,
experiments 9.7.1 and 9.7.2).

``observer="fit"`` (default, ours): the exponential fit of
:mod:`torchdnn.studies.ozonation.rate_estimation` on the regressors that
``OzoneBalanceIntegrals`` integrates in the loop from the measured c_gas; a growing-window
estimate every ``fit_every`` s, reported only where the data identify the constants.

The book's design (``observer="book"`` or ``"oracle"``). Loop: reactor (9.3, 9.4, 9.13) ->
reconstruction of Qbar and y from the measured c_gas (9.7, 9.11; optional noise on c_gas)
-> observer -> regressor ``phi_i = x_i Qbar / v_liq``, ``z_i = -x_i'`` -> continuous least
squares with projection (9.31, 9.32).

``observer="book"``: the neuro-observer (9.18)-(9.21) with the printed 9.7.1 design.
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
import sys

import torch

from torchdnn.laws.least_squares import LeastSquaresLaw
from torchdnn.plants.ozonation import OzonationMeasurement, OzonationReactor
from torchdnn.plotting import compare_states, plot_signals
from torchdnn.runner.base import ExperimentResult, RunContext, experiment
from torchdnn.runner.schema_rules import Cross, Rule
from torchdnn.runner.schema_tables import GE0, GT0
from torchdnn.sim import ClosedLoop
from torchdnn.sim.signals import RandomSteps
from torchdnn.studies.ozonation.observer import (
    OracleConcentrations,
    OzonationNeuroObserver,
    RateRegressor,
    check_observability,
    settling_time,
)
from torchdnn.studies.ozonation.rate_estimation import (
    OzoneBalanceIntegrals,
    fit_rate_constants,
    rate_order,
)
from torchdnn.validation import positive

PRESETS = ("9.7.1", "9.7.2")
OBSERVERS = ("fit", "book", "oracle")


def _check_preset(preset: str) -> None:
    if preset not in PRESETS:
        raise ValueError(f"preset: expected one of {PRESETS}, got {preset!r}")


def sensor_noise(r: OzonationReactor, noise: float, hold: float, horizon: float,
                 seed: int) -> RandomSteps | None:
    """c_gas measurement noise (cgas_scale units): uniform random levels of std
    ``noise * c_gas_in`` held ``hold`` s over ``horizon`` s; None when ``noise = 0``."""
    if not noise >= 0:
        raise ValueError(f"noise: expected >= 0 (relative std of c_gas), got {noise}")
    if noise == 0:
        return None
    a = math.sqrt(3.0) * noise * r.c_gas_in / r.cgas_scale  # uniform: std = a / sqrt(3)
    return RandomSteps(1, hold, horizon + hold, -a, a, seed=seed)


def rate_fit_loop(preset: str = "9.7.1", *, noise: float = 0.0, noise_hold: float = 0.5,
                  t_end: float = 150.0, seed: int = 0, **reactor_overrides
                  ) -> tuple[ClosedLoop, OzonationReactor, OzoneBalanceIntegrals]:
    """Reactor and the regressors of the rate fit from the measured (noisy) c_gas.
    ``reactor_overrides`` replace preset parameters (e.g. ``k=(1e5, 1e5)``)."""
    _check_preset(preset)
    r = OzonationReactor.preset(preset, **reactor_overrides)
    bal = OzoneBalanceIntegrals(r, noise=sensor_noise(r, noise, noise_hold, t_end, seed))
    return ClosedLoop({"plant": r, "balance": bal}, {"balance.x": "plant.x"}), r, bal


def estimation_loop(preset: str = "9.7.1", *, observer: str = "book", eta: float = 1e-3,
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
    _check_preset(preset)
    if observer not in ("book", "oracle"):
        raise ValueError(f"observer: expected 'book' or 'oracle' (the LS loop of book 9.31), "
                         f"got {observer!r}")
    r = OzonationReactor.preset(preset)
    gen = sensor_noise(r, noise, noise_hold, t_end + h, seed)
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
    if observer == "book":
        blocks["obs"] = OzonationNeuroObserver(c_plus=c_plus,
                                               x0=(r.c0 / r.c_scale).tolist())
        wiring.update({"obs.y": "meas.y", "reg.x_hat": "obs.x", "reg.x_dot": "obs.x_dot"})
    else:
        wiring.update({"reg.x_hat": "truth.c", "reg.x_dot": "truth.c_dot"})
    return ClosedLoop(blocks, wiring), r, reg


ESTIMATION_RULES = {
    "preset": Rule(choices=("9.7.1", "9.7.2")),
    "observer": Rule(choices=("fit", "book", "oracle")),
    "q_source": Rule(choices=("qbar", "exact")), "c_plus": Rule(choices=("pinv", "transpose")),
    "t_on": Rule(nullable=True, type=float, ge=0.0), "eta": GT0, "K0": GE0,
    "fit_every": GT0, "resolution": GT0, "max_rel_std": GT0, "k": Rule(nullable=True)}
ESTIMATION_CROSS = (Cross(("h", "t_end"), lambda c: c["h"] < c["t_end"], "h < t_end"),)


@experiment("ozonation-estimation",
            rules=ESTIMATION_RULES, cross=ESTIMATION_CROSS,
            help="rate constants of the ozonation compounds from the measured c_gas: our "
                 "exponential fit (default) or the book's neuro-observer + LS (9.5-9.7; "
                 "preset 9.7.1 or 9.7.2)",
            defaults={"preset": "9.7.1", "observer": "fit", "k": None, "q_source": "qbar",
                      "t_end": 150.0, "dt": 0.1, "method": "rk4", "compile": "trace",
                      "record_every": 1, "h": 1.0, "t_on": None,
                      "eta": 1e-3, "K0": [0.1, 0.1], "noise": 0.0, "noise_hold": 0.5,
                      "c_plus": "pinv", "transient": 5.0, "fit_every": 1.0,
                      "resolution": 1e-3, "max_rel_std": 0.1},
            key_help={
                "preset": "book experiment: 9.7.1 or 9.7.2 (-)",
                "observer": "'fit' (ours: exponential fit in the integrated ozone), 'book' "
                            "(neuro-observer 9.18-9.21 + LS 9.31) or 'oracle' (LS on the true "
                            "c and c', a reference) (-)",
                "k": "true rate constants of the reactor; null: the preset's "
                     "(l mol^-1 s^-1; fit only)",
                "q_source": "'qbar' (Qbar reconstructed by 9.7) or 'exact' (true Q, a "
                            "reference; book/oracle only) (-)",
                "h": "backward-difference step of c_gas in the reconstruction 9.6-9.7 (s)",
                "t_on": "start of the least squares; null: h (s)",
                "eta": "prior weight of the least squares, Gamma(0) = 1/eta "
                       "([1e-5 mol/l x 1e-8 mol]^2 s)",
                "K0": "initial rate constants k(0) of the LS, one per compound "
                      "(l mol^-1 s^-1)",
                "noise": "std of the c_gas measurement noise relative to c_gas_in (-)",
                "noise_hold": "hold time of the uniform random noise levels (s)",
                "c_plus": "observer C+: 'pinv' (C^T / |C|^2) or 'transpose' (printed N) (-)",
                "transient": "initial interval left out of the Qbar error metric (s)",
                "fit_every": "interval between the growing-window fits (s; fit only)",
                "resolution": "c_gas sensor resolution relative to c_gas_in, the noise std "
                              "the fit assumes when noise = 0 (-; fit only)",
                "max_rel_std": "a k estimate is reported when every relative standard error "
                               "is at most this (-; fit only)",
            })
def ozonation_estimation(cfg: dict, ctx: RunContext) -> ExperimentResult:
    if cfg["observer"] not in OBSERVERS:
        raise ValueError(f"observer: expected one of {OBSERVERS}, got {cfg['observer']!r}")
    if cfg["observer"] == "fit":
        return _fit_run(cfg, ctx)
    if cfg["k"] is not None:
        raise ValueError("k: only the 'fit' observer takes other rate constants; the book's "
                         "design is for the presets")
    return _book_run(cfg, ctx)


def _fit_run(cfg: dict, ctx: RunContext) -> ExperimentResult:
    """Our estimator: the rate fit of :mod:`torchdnn.studies.ozonation.rate_estimation`."""
    over = {}
    if cfg["k"] is not None:
        try:  # YAML 1.1 reads 1e5 as a string
            over["k"] = [float(v) for v in cfg["k"]]
        except (TypeError, ValueError):
            raise ValueError(f"k: expected a list of rate constants (l mol^-1 s^-1), got "
                             f"{cfg['k']!r}") from None
    loop, r, bal = rate_fit_loop(cfg["preset"], noise=cfg["noise"],
                                 noise_hold=cfg["noise_hold"], t_end=cfg["t_end"],
                                 seed=ctx.seed, **over)
    loop = loop.to(ctx.dtype)
    tr = ctx.simulate(loop, cfg)
    t, x = tr.t.to(torch.float64), tr["plant.x"][:, 0].to(torch.float64)
    if len(t) < r.N + 2:
        raise ValueError(f"t_end: the fit needs at least {r.N + 2} recorded samples, got "
                         f"{len(t)} (t_end = {cfg['t_end']} s, dt x record_every = "
                         f"{cfg['dt'] * cfg['record_every']} s)")
    tau = tr["balance.tau"][:, 0, 0].to(torch.float64)
    Y = tr["balance.Y"][:, 0, 0].to(torch.float64)
    step = max(1, round(positive("fit_every", cfg["fit_every"]) / float(t[1] - t[0])))
    ends = torch.arange(step, len(t), step)
    ends = ends[ends >= r.N + 1]
    if ends.numel() == 0 or int(ends[-1]) != len(t) - 1:
        ends = torch.cat([ends, torch.tensor([len(t) - 1])])
    std = max(cfg["noise"], positive("resolution", cfg["resolution"])) * r.c_gas_in
    fit = fit_rate_constants(t, tau, Y, bal, ends=ends, c_gas_std=std,
                             corr_time=cfg["noise_hold"] if cfg["noise"] > 0 else 0.0,
                             max_rel_std=cfg["max_rel_std"])
    k = rate_order(r.k, r.c0)  # the truth labelled as the estimator labels
    k_hat = fit.theta * r.v_liq / r.Q_scale
    rel = (k_hat - k).abs() / k
    tw = fit.t
    tau_w = tau[ends]
    c0 = r.c0.to(torch.float64)
    c_hat = c0 * torch.exp(-k_hat * tau_w[:, None] * r.Q_scale / r.v_liq)
    c_w = r.physical(x)["c"][ends]
    ok = fit.identifiable
    metrics = {
        **{f"k{i + 1}_rel_error": float(rel[-1, i]) for i in range(r.N)},
        **{f"k{i + 1}_final": float(k_hat[-1, i]) for i in range(r.N)},
        **{f"k{i + 1}_rel_std": float(fit.rel_std[-1, i]) for i in range(r.N)},
        "identifiable": float(ok[-1]),
        "time_to_5pct": settling_time(tw, rel, 0.05),
        **{f"time_to_5pct_k{i + 1}": settling_time(tw, rel[:, i:i + 1], 0.05)
           for i in range(r.N)},
        "time_to_10pct": settling_time(tw, rel, 0.10),
        "time_identifiable": settling_time(tw, (~ok).to(torch.float64)[:, None], 0.5),
        "c_gas_rms_misfit": float(fit.rms_misfit[-1]),
        **{f"c{i + 1}_rel_rms_error": float((c_hat - c_w)[ok, i].pow(2).mean().sqrt() / c0[i])
           if bool(ok.any()) else math.nan for i in range(r.N)},
    }
    notes = {"parameters": r.params(), "preset": cfg["preset"],
             "observer": "fit (ours): Y(t) = sum_i c_i(0) int_0^t exp(-k_i tau) ds with "
                         "tau = int Q dt / v_liq and Y = int y dt from the ozone balance "
                         "(9.2) of the measured c_gas (no differentiation); nonlinear LS in "
                         "log k on every window [0, t], grid start + Levenberg-Marquardt, "
                         "then generalised LS on the whitened residual (first-order output "
                         "error of c_gas); compounds of equal c(0) labelled k1 >= k2",
             "noise": "uniform random levels on c_gas, std = noise * c_gas_in, held "
                      "noise_hold s; the fit assumes std max(noise, resolution) * c_gas_in",
             "identifiability": fit.reason or "identifiable at t_end",
             "c_gas_rms_misfit": "RMS of the c_gas error (mol/l) that explains the fit's "
                                 "misfit (the whitened residual); compare with the noise",
             "time_to_5pct": "first time after which every |k_hat - k| / k <= 5 % (inf: "
                             "not at the end; a window without an estimate counts as "
                             "outside); time_to_10pct likewise with 10 %"}
    if not bool(ok[-1]):
        print(f"ozonation-estimation: no rate constants reported: {fit.reason}",
              file=sys.stderr)
    figures = {
        "rate_constants": _rate_figure(tw, k_hat, fit.rel_std, k, cfg["preset"]),
        "concentrations": compare_states(tw, {"true c": c_w, "fit": c_hat},
                                         names=[f"c{i + 1} [mol/l]" for i in range(r.N)],
                                         title="compounds: truth and c_i(0) exp(-k_hat_i "
                                               "tau)"),
    }
    traj = {"t": t, "x": x, "u": torch.zeros(len(t), 0, dtype=x.dtype),
            "c_gas": tr["balance.c_gas"][:, 0, 0] * r.cgas_scale, "tau": tau, "Y": Y,
            "t_fit": tw, "k_hat": k_hat, "k_rel_std": fit.rel_std,
            "identifiable": ok.to(torch.float64), "c_hat": c_hat}
    return ExperimentResult(trajectory=traj, metrics=metrics, figures=figures,
                            status=tr.status, message=tr.message, notes=notes)


def _rate_figure(t, k_hat, rel_std, k, preset: str):
    """``k_hat_i(t)`` with its 2-sigma band (gaps: not identifiable) and the true k_i."""
    import matplotlib.pyplot as plt

    from torchdnn.plotting import legend_outside

    fig, ax = plt.subplots(figsize=(8, 3.4))
    tn = t.numpy()
    for i in range(k.numel()):
        line, = ax.plot(tn, k_hat[:, i].numpy(), lw=1.2, label=f"k{i + 1}_hat")
        band = (2 * rel_std[:, i]).clamp(max=5.0).numpy()
        est = k_hat[:, i].numpy()
        ax.fill_between(tn, est * (1 - band), est * (1 + band), color=line.get_color(),
                        alpha=0.2, lw=0)
        ax.axhline(float(k[i]), color=line.get_color(), ls="--", lw=0.9,
                   label=f"k{i + 1} (true)")
    ax.set_ylim(float(k.min()) / 3, float(k.max()) * 3)
    ax.set_yscale("log")
    ax.set_xlim(0.0, float(tn[-1]))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("l mol^-1 s^-1")
    ax.set_title(f"rate constants fitted on [0, t], 2-sigma band; gaps: not identifiable "
                 f"({preset})", fontsize=10)
    ax.grid(alpha=0.3)
    legend_outside(ax)
    return fig


def _book_run(cfg: dict, ctx: RunContext) -> ExperimentResult:
    """The book's design: neuro-observer (or the oracle) and the LS 9.31."""
    loop, r, reg = estimation_loop(cfg["preset"], observer=cfg["observer"], eta=cfg["eta"],
                                   K0=cfg["K0"], h=cfg["h"], noise=cfg["noise"],
                                   noise_hold=cfg["noise_hold"], t_end=cfg["t_end"],
                                   seed=ctx.seed, c_plus=cfg["c_plus"], t_on=cfg["t_on"],
                                   q_source=cfg["q_source"])
    loop = loop.to(ctx.dtype)
    tr = ctx.simulate(loop, cfg)
    t, x = tr.t, tr["plant.x"][:, 0]
    p = r.physical(x)
    c, Q = p["c"], p["Q"]
    xh = tr["obs.x"][:, 0] if cfg["observer"] == "book" else tr["truth.c"][:, 0]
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
        **{f"k{i + 1}_rel_error": float(rel[-1, i]) for i in range(r.N)},
        **{f"k{i + 1}_final": float(k_hat[-1, i]) for i in range(r.N)},
        "time_to_5pct": settling_time(t, rel, 0.05),
        **{f"time_to_5pct_k{i + 1}": settling_time(t, rel[:, i:i + 1], 0.05)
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
                                           "1 + 0.05": 1.05 + 0 * t, "1 - 0.05": 0.95 + 0 * t},
                                       ylabel="k_hat / k [-]",
                                       title="rate-constant estimates relative to the true k "
                                             "(LS 9.31)"),
        "reconstruction": plot_signals(t, {"Q [mol]": Q, "Qbar [mol]": Qbar},
                                       ylabel="mol", title="dissolved ozone and Qbar (9.7)"),
    }
    traj = {"t": t, "x": x, "u": torch.zeros(len(t), 0, dtype=x.dtype), "c": c,
            "c_hat": c_hat, "k_hat": k_hat, "y": y, "y_true": c.sum(-1), "Qbar": Qbar,
            "Q": Q, "dQ": dQ, "c_gas": p["c_gas"], "Gamma": tr["ls.Gamma"][:, 0]}
    if cfg["observer"] == "book":
        traj["W"] = tr["obs.W"][:, 0]
        traj["e"] = tr["obs.e"][:, 0, 0]
    return ExperimentResult(
        trajectory=traj, metrics=metrics, figures=figures, status=tr.status,
        message=tr.message,
        notes={"parameters": r.params(), "preset": cfg["preset"],
               "observer": "book: book 9.18-9.21 with A = -1.5 I, K = (3, 3), delta = 0.1, "
                           "D = 5 I, printed P and W* (entry (2,1) exponent taken -6), "
                           "x(0) = c(0), on concentrations scaled by 1e-5 mol/l; oracle: "
                           "true c and c' (reference)",
               "least_squares": "book 9.31 per compound, phi_i = x_i Qbar (1e-5 mol/l x "
                                "1e-8 mol), theta_i = k_i 1e-8 / v_liq; Gamma(0) = 1/eta; "
                                "projection k >= 0 (9.32)",
               "noise": "uniform random levels on c_gas, std = noise * c_gas_in, held "
                        "noise_hold s",
               "time_to_5pct": "first time after which every |k_hat - k| / k <= 5 % (inf: "
                               "not at the end)"},
    )
