"""DNN observers with partial measurement (book 6.2, 6.2.5, ch. 7 Fig. 7.13).

* ``observer-estimation``: the modified Van der Pol oscillator (Ricalde eq. 32) driven by a
  sum of sines, measured through ``y = x1`` only, all observers in one simulation (one
  plant), without and with bounded measurement noise:
  ``dnn_observer`` (ours: the DNN observer 6.36 in chain form, :mod:`torchdnn.observers.
  chain`, bandwidth from the measured RMS frequency of ``y``, a fixed random hidden layer
  and law 6.45 with the quasi-static error map), ``high_gain`` (book 8.12 on ``y`` at the
  same bandwidth, with the known input; no model), ``ekf`` (extended Kalman filter with
  the *true* plant model: an upper reference, not a model-free observer) and the book's
  printed design ``luenberger`` / ``delay_term`` (6.36 with ``A``, ``L1``, ``L2`` as
  printed, law 6.45).
* ``observer-tracking``: the same plant made to track a reference with only ``y``
  measured: the tracker of 6.2.5 (direct linearisation + local optimal ``u*``) driven by
  ``x_hat``, with the weight-dependent differential Riccati equation 6.75.
"""

from __future__ import annotations

import time

import torch

from torchdnn.laws.monitoring import rise_fraction
from torchdnn.metrics import rms_after
from torchdnn.observers.dnn_observer import MeasurementNoise, observer_wiring
from torchdnn.observers.ekf import ExtendedKalmanFilter
from torchdnn.observers.high_gain import HighGainObserver
from torchdnn.observers.law import ObserverLaw
from torchdnn.plants.chaotic import ModifiedVanDerPol
from torchdnn.plotting import compare_states, plot_signals
from torchdnn.runner.base import ExperimentResult, RunContext, experiment
from torchdnn.runner.schema_rules import Cross, Rule
from torchdnn.runner.schema_tables import GT0
from torchdnn.sim import ClosedLoop
from torchdnn.sim.signals import RandomSteps
from torchdnn.studies.observers.design import (
    BOOK_VARIANTS,
    DESIGN_KEYS,
    ESTIMATION_DEFAULTS,
    ESTIMATION_HELP,
    OBSERVER_RULES,
    VARIANTS,
    chain_observer,
    design_riccati,
    input_signal,
    make_observer,
    measured_bandwidth,
)


def estimation_loop(cfg, bandwidth: float) -> tuple[ClosedLoop, dict[str, str]]:
    """Plant + input + noise + every variant of :data:`VARIANTS`, once noise-free and,
    when ``noise > 0``, once on the noisy output (suffix ``_noisy``). Returns the loop and
    ``name -> signal of its x_hat``. Observer blocks ``obs_<name>`` (DNN observers with a
    law ``law_<name>``, :class:`HighGainObserver`, :class:`ExtendedKalmanFilter`)."""
    comps = {"plant": ModifiedVanDerPol(),
             "u": input_signal(cfg["u_amplitude"], cfg["u_frequency"])}
    wiring = {"plant.u": "u.value"}
    noisy = [False] + ([True] if cfg["noise"] > 0 else [])
    if cfg["noise"] > 0:
        d = float(cfg["noise"])
        comps["r"] = RandomSteps(1, cfg["noise_hold"], cfg["t_end"] + 1.0, -d, d,
                                 seed=cfg["seed"])
        comps["xi"] = MeasurementNoise(1, cfg["noise_tf"])
        wiring["xi.r"] = "r.value"
    x_hat = {}
    for nz in noisy:
        sfx = "_noisy" if nz else ""
        # the DNN observer (ours) also forms y = x1 + xi for the model-free observers
        obs = chain_observer(cfg, bandwidth, noise=nz)
        design = {k: cfg[k] for k in DESIGN_KEYS}
        law = ObserverLaw(obs, design_riccati(obs, **design), K1=cfg["dnn_K1"],
                          state_term=cfg["dnn_state_term"], robust=cfg["dnn_robust"],
                          learn_hidden=False, error_map="quasi_static", t_on=cfg["dnn_t_on"])
        blocks = {f"dnn_observer{sfx}": (obs, law)}
        for variant in BOOK_VARIANTS:
            b = make_observer(cfg, delay=variant == "delay_term", noise=nz)
            b.check_step(cfg["dt"])
            blocks[variant + sfx] = (b, ObserverLaw(b, design_riccati(b, **design), K1=cfg["K1"],
                                                    state_term=cfg["state_term"],
                                                    robust=cfg["robust"]))
        for name, (o, lw) in blocks.items():
            comps[f"obs_{name}"], comps[f"law_{name}"] = o, lw
            wiring |= observer_wiring(f"obs_{name}", noise="xi" if nz else None, u="u.value",
                                      law=f"law_{name}", weights=o.weight_names)
            x_hat[name] = f"obs_{name}.x_hat"
        y = f"obs_dnn_observer{sfx}.y"
        eps = 1.0 / bandwidth  # (s + 1/eps)^2 with the book's K1 = 2, K2 = 1: same poles
        hg = HighGainObserver(1, K1=cfg["hg_K1"], K2=cfg["hg_K2"], eps=eps,
                              x1_hat0=cfg["x_hat0"][:1], x2_hat0=cfg["x_hat0"][1:],
                              input_matrix=torch.eye(2, dtype=torch.float64))
        hg.check_step(cfg["dt"], cfg["method"])
        comps[f"obs_high_gain{sfx}"] = hg
        wiring |= {f"obs_high_gain{sfx}.y": y, f"obs_high_gain{sfx}.u": "u.value"}
        x_hat[f"high_gain{sfx}"] = f"obs_high_gain{sfx}.x_hat"
        comps[f"obs_ekf{sfx}"] = ExtendedKalmanFilter(
            ModifiedVanDerPol(), [[1.0, 0.0]], Q=cfg["ekf_Q"], R=cfg["ekf_R"],
            P0=cfg["ekf_P0"], x_hat0=cfg["x_hat0"])
        wiring |= {f"obs_ekf{sfx}.y": y, f"obs_ekf{sfx}.u": "u.value"}
        x_hat[f"ekf{sfx}"] = f"obs_ekf{sfx}.x_hat"
    return ClosedLoop(comps, wiring), x_hat


def _max_abs(t, v, t0) -> float:
    sel = v[t >= t0]
    return float(sel.abs().max()) if sel.numel() else float("nan")



def _variant_figure(t, errs: dict[str, torch.Tensor], title: str):
    """x2 and |x2_hat - x2| per variant, noise-free (left) and noisy (right), one colour
    and one display name per variant (:data:`VARIANTS`)."""
    import matplotlib.pyplot as plt

    from torchdnn.plotting import legend_outside

    cols = [s for s in ("", "_noisy") if any(k.endswith("_noisy") == bool(s) for k in errs)]
    fig, axes = plt.subplots(1, len(cols), figsize=(6 * len(cols) + 3, 3.8), squeeze=False)
    for ax, sfx in zip(axes[0], cols, strict=True):
        for key, (label, colour) in VARIANTS.items():
            if key + sfx in errs:
                ax.semilogy(t, errs[key + sfx].abs().clamp_min(1e-8), lw=0.8, color=colour,
                            label=label)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("|x2_hat - x2|")
        ax.set_title(title + (" (noise |xi| <= d)" if sfx else " (noise-free)"))
    legend_outside(axes[0][-1])
    fig.tight_layout()
    return fig


ESTIMATION_RULES = {**OBSERVER_RULES, "calibration": GT0, "bandwidth_factor": GT0,
                    "hg_K1": GT0, "hg_K2": GT0, "ekf_Q": GT0, "ekf_R": GT0,
                    "ekf_P0": GT0, "u_amplitude": Rule(free_shape=True, min_length=1),
                    "u_frequency": Rule(free_shape=True, min_length=1, gt=0.0)}
ESTIMATION_CROSS = (
    Cross(("calibration", "t_end"), lambda c: c["calibration"] <= c["t_end"],
          "calibration <= t_end"),
    Cross(("u_amplitude", "u_frequency"),
          lambda c: len(c["u_amplitude"]) == len(c["u_frequency"]),
          "u_amplitude and u_frequency of the same length (one entry per sine)"))


@experiment("observer-estimation",
            rules=ESTIMATION_RULES, cross=ESTIMATION_CROSS,
            help="book 6.2 and ours: Van der Pol seen through y = x1; chain-form DNN "
                 "observer (ours), high-gain 8.12, EKF with the true model (reference) and "
                 "the book's printed DNN observer, without and with bounded noise",
            defaults=ESTIMATION_DEFAULTS, key_help=ESTIMATION_HELP)
def observer_estimation(cfg: dict, ctx: RunContext) -> ExperimentResult:
    measured = measured_bandwidth(cfg)
    bandwidth = cfg["bandwidth"] if cfg["bandwidth"] > 0 else cfg["bandwidth_factor"] * measured
    loop, x_hat_of = estimation_loop(cfg, bandwidth)
    loop = loop.to(ctx.dtype)
    t0 = time.perf_counter()
    tr = ctx.simulate(loop, cfg)
    wall = time.perf_counter() - t0
    t = tr.t
    x = tr["plant.x"][:, 0]
    t0s = cfg["transient"]
    x2_rms = rms_after(t, x[:, 1], t0s)
    metrics: dict[str, float] = {"wall_time_s": wall, "measured_bandwidth": measured,
                                 "bandwidth": bandwidth, "x2_rms": x2_rms}
    x_hats, errs, Vs = {}, {}, {}
    for name, sig in x_hat_of.items():
        xh = tr[sig][:, 0]
        err = xh - x
        x_hats[name], errs[name] = xh, err
        metrics[f"{name}_rms_x2_error"] = rms_after(t, err[:, 1], t0s)
        metrics[f"{name}_rms_x1_error"] = rms_after(t, err[:, 0], t0s)
        metrics[f"{name}_x2_error_ratio"] = metrics[f"{name}_rms_x2_error"] / x2_rms
        metrics[f"{name}_max_x2_error"] = _max_abs(t, err[:, 1], t0s)
        if f"law_{name}.V" in tr.signals:
            # mu = 0: the fraction of time V rises at all (the bound of the noise-free,
            # exactly matched case); the Van der Pol plant is not matched, so this
            # measures how far the run is from that case
            Vs[name] = tr[f"law_{name}.V"][:, 0]
            metrics[f"{name}_V_rise_fraction"] = rise_fraction(t, Vs[name],
                                                               t_min=cfg["h"])
    y = tr["obs_dnn_observer_noisy.y"][:, 0] if "dnn_observer_noisy" in x_hats else \
        tr["obs_dnn_observer.y"][:, 0]
    label = {k + s: VARIANTS[k][0] + (" (noisy)" if s else "") for k in VARIANTS
             for s in ("", "_noisy")}
    figures = {
        "states": compare_states(t, {"plant": x, **{label[k]: v for k, v in x_hats.items()
                                                    if not k.endswith("_noisy")}},
                                 names=("x1", "x2"),
                                 title="Van der Pol state and its estimates from y = x1"),
        "error_x2": _variant_figure(t, {k: e[:, 1] for k, e in errs.items()},
                                    "error of the unmeasured x2"),
        "lyapunov": plot_signals(t, {label[k]: v for k, v in Vs.items()}, ylabel="V (6.48)",
                                 logy=True, title="Lyapunov-Krasovskii function of "
                                 "Theorem 6.1 (DNN observers)"),
    }
    traj = {"t": t, "x": x, "u": tr["u.value"][:, 0], "y": y,
            "x_hat": x_hats["dnn_observer"], "V": Vs["dnn_observer"],
            **{f"x_hat_{k}": v for k, v in x_hats.items()},
            **{f"V_{k}": v for k, v in Vs.items()}}
    notes = {
        "plant": "modified Van der Pol (Ricalde eq. 32), u = sum of sines (u_amplitude, "
                 "u_frequency; the second input at 1.3 x the frequencies), |u| < 5 so sat(u) = u",
        "measurement": "y = x1 + xi, xi = MeasurementNoise state: first-order filter (noise_tf "
                       "s) of RandomSteps in [-noise, noise] held noise_hold s, |xi| <= noise",
        "dnn_observer": "ours: 6.36 in chain form (torchdnn/observers/chain.py): A = A0 - L C, "
                        "+ L y, poles at -bandwidth, bandwidth = bandwidth_factor x measured "
                        "RMS frequency of y; network w1^T sigma(V1 x_hat) in the x2 row only, "
                        "dnn_k hidden units, V1 fixed random; law 6.45 with C+ replaced by the "
                        "quasi-static error map A1^-1 B_w (C A1^-1 B_w)^-1 (law.py), "
                        "learning from t = dnn_t_on, robustness and P2 terms off "
                        "(dnn_robust, dnn_state_term)",
        "high_gain": "book 8.12 on y with K1, K2 = hg_K1, hg_K2 and eps = 1 / bandwidth (the "
                     "same poles), plus the known input u (ours; 8.10 has x1' = x2): no "
                     "model of the x2 dynamics",
        "ekf": "extended Kalman-Bucy filter with the TRUE plant equations (Q = ekf_Q, R = "
               "ekf_R, P0 = ekf_P0): an upper reference, it uses the model the others lack",
        "book": "luenberger / delay_term: the book's printed design, single layer (V = I), "
                "A, L1 (L2, h) of the config, law 6.45 as printed (robustness and P2 terms "
                "on; the P2 term drives x_hat to 0, which Theorem 6.1 assumes (A6.1) but the "
                "excited plant does not do: it costs a few per cent here); C+ e sees only "
                "the x1 error, so the x2 row of W1 learns from P21 e, and P21 < 0 for this "
                "A1 = A - L1 C: the x2 row moves the wrong way",
        "delay_access": "the DNN observers read the plant state and the noise state and form "
                        "y = C x + xi themselves, so the history buffer delivers y(t - h); "
                        "high_gain and ekf read that y",
        "metric": "RMS errors after `transient` s (the first half of the run); "
                  "<name>_x2_error_ratio = RMS x2 error / RMS x2 over the same window; "
                  "V_rise_fraction: fraction of time V rises (mu = 0) after t = h",
    }
    return ExperimentResult(trajectory=traj, metrics=metrics, figures=figures, notes=notes,
                            status=tr.status, message=tr.message)

