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

from torchdnn.experiments.base import ExperimentResult, RunContext, experiment
from torchdnn.identifiers.activations import Sigmoid
from torchdnn.laws.monitoring import rise_fraction
from torchdnn.metrics import rms_after
from torchdnn.observers.chain import chain_gains, output_bandwidth
from torchdnn.observers.dnn_observer import DNNObserver, MeasurementNoise, observer_wiring
from torchdnn.observers.ekf import ExtendedKalmanFilter
from torchdnn.observers.high_gain import HighGainObserver
from torchdnn.observers.law import ObserverLaw, observer_riccati
from torchdnn.plants.base import Plant
from torchdnn.plants.chaotic import ModifiedVanDerPol
from torchdnn.plotting import compare_states, plot_signals
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.sim.signals import RandomSteps, SumOfSines

#: observer-estimation variants: key -> (display name, colour), one colour per variant
VARIANTS = {
    "dnn_observer": ("DNN observer, chain form + 6.45 (ours)", "tab:blue"),
    "high_gain": ("high-gain observer 8.12 (no model)", "tab:orange"),
    "ekf": ("EKF with the true model (reference)", "tab:green"),
    "luenberger": ("book DNN observer 6.36, L2 = 0", "tab:red"),
    "delay_term": ("book DNN observer 6.36, delay term", "tab:purple"),
}
BOOK_VARIANTS = ("luenberger", "delay_term")


def _input_signal(cfg) -> SumOfSines:
    a = torch.tensor(cfg["u_amplitude"], dtype=torch.float64)
    f = torch.tensor(cfg["u_frequency"], dtype=torch.float64)
    return SumOfSines(torch.stack([a, a]), torch.stack([f, 1.3 * f]))


def make_observer(cfg, *, delay: bool, noise: bool) -> DNNObserver:
    """The book's printed design: single-layer DNN observer of the Van der Pol state from
    ``y = x1`` (``C = (1, 0)``), ``A``, ``L1`` (``L2``, ``h``) of the config, input term
    ``B u`` with the known ``B = I``, ``W1(0) = 0``."""
    return DNNObserver(2, [[1.0, 0.0]], 2, A=cfg["A"], L1=cfg["L1"],
                       L2=cfg["L2"] if delay else None, h=cfg["h"] if delay else None,
                       input_mode="direct", x_hat0=cfg["x_hat0"], noise=noise)


def measured_bandwidth(cfg) -> float:
    """RMS frequency (rad/s) of the noise-free ``y = x1`` recorded over the first
    ``calibration`` s of the plant under the experiment's input (a sensor record taken
    before the observer is designed; :func:`~torchdnn.observers.chain.output_bandwidth`)."""
    loop = ClosedLoop({"plant": ModifiedVanDerPol(), "u": _input_signal(cfg)},
                      {"plant.u": "u.value"})
    tr = simulate(loop, (0.0, cfg["calibration"]), cfg["dt"], method=cfg["method"],
                  progress=False)
    return output_bandwidth(tr.t, tr["plant.x"][:, 0, 0])


def chain_observer(cfg, bandwidth: float, *, noise: bool) -> DNNObserver:
    """Ours: the DNN observer 6.36 in chain form (:mod:`torchdnn.observers.chain`) with
    poles at ``-bandwidth``, the network ``w1^T sigma(V1 x_hat)`` (``dnn_k`` hidden units,
    ``V1`` fixed, Gaussian with std ``dnn_V1_scale``, seed ``dnn_seed``) in the x2 row."""
    A, L = chain_gains(bandwidth, 2)
    g = torch.Generator().manual_seed(int(cfg["dnn_seed"]))
    V1 = cfg["dnn_V1_scale"] * torch.randn(cfg["dnn_k"], 2, generator=g, dtype=torch.float64)
    return DNNObserver(2, [[1.0, 0.0]], 2, A=A, Ly=L, k=cfg["dnn_k"], V1=V1,
                       input_mode="direct", x_hat0=cfg["x_hat0"], noise=noise,
                       network_rows=[1])


def _design(cfg, obs: DNNObserver):
    return observer_riccati(obs, delta=cfg["delta"], Q0=cfg["Q0"], Lambda4=cfg["Lambda4"],
                            Lambda_d=cfg["Lambda_d"], Lambda_f=cfg["Lambda_f"],
                            Lambda_xi2=cfg["Lambda_xi2"], Lambda3=cfg["Lambda3"])


def estimation_loop(cfg, bandwidth: float) -> tuple[ClosedLoop, dict[str, str]]:
    """Plant + input + noise + every variant of :data:`VARIANTS`, once noise-free and,
    when ``noise > 0``, once on the noisy output (suffix ``_noisy``). Returns the loop and
    ``name -> signal of its x_hat``. Observer blocks ``obs_<name>`` (DNN observers with a
    law ``law_<name>``, :class:`HighGainObserver`, :class:`ExtendedKalmanFilter`)."""
    comps = {"plant": ModifiedVanDerPol(), "u": _input_signal(cfg)}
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
        law = ObserverLaw(obs, _design(cfg, obs), K1=cfg["dnn_K1"],
                          state_term=cfg["dnn_state_term"], robust=cfg["dnn_robust"],
                          learn_hidden=False, error_map="quasi_static", t_on=cfg["dnn_t_on"])
        blocks = {f"dnn_observer{sfx}": (obs, law)}
        for variant in BOOK_VARIANTS:
            b = make_observer(cfg, delay=variant == "delay_term", noise=nz)
            b.check_step(cfg["dt"])
            blocks[variant + sfx] = (b, ObserverLaw(b, _design(cfg, b), K1=cfg["K1"],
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


ESTIMATION_DEFAULTS = {
    "t_end": 20.0, "dt": 0.02, "method": "heun", "record_every": 2, "transient": 10.0,
    "calibration": 10.0, "bandwidth": 0.0, "bandwidth_factor": 12.0,
    "dnn_k": 20, "dnn_V1_scale": 0.5, "dnn_seed": 0, "dnn_K1": 2.0, "dnn_t_on": 1.0,
    "dnn_robust": False, "dnn_state_term": False,
    "hg_K1": 2.0, "hg_K2": 1.0, "ekf_Q": 1e-3, "ekf_R": 1e-2, "ekf_P0": 0.1,
    "A": [[-1.0, 1.0], [-1.0, -1.0]], "L1": [4.0, 2.0], "L2": [0.0, 0.2], "h": 0.2,
    "K1": 0.3, "delta": 0.01, "Q0": 0.1, "Lambda4": 30.0, "Lambda_d": 3.0,
    "Lambda_f": 1e4, "Lambda_xi2": 1e4, "Lambda3": 0.01, "state_term": True,
    "robust": True, "x_hat0": [0.5, 0.0],
    "u_amplitude": [0.5, 0.3], "u_frequency": [0.1, 0.37],
    "noise": 0.05, "noise_hold": 0.05, "noise_tf": 0.02, "seed": 0,
}


# --show-config: one line per key, with its unit (see ``experiment(key_help=...)``);
# the modified Van der Pol (Ricalde eq. 32) is dimensionless: "state units" for x, y.
ESTIMATION_HELP = {
    "calibration": "length of the noise-free y record whose RMS frequency sets the "
                   "bandwidth (s)",
    "bandwidth": "poles of the chain-form DNN and high-gain observers (all at -bandwidth); "
                 "0: bandwidth_factor x the measured RMS frequency of y (rad/s)",
    "bandwidth_factor": "bandwidth / measured RMS frequency of y when bandwidth = 0 (-)",
    "dnn_k": "hidden units of the chain-form DNN observer (fixed random V1) (-)",
    "dnn_V1_scale": "standard deviation of the fixed random hidden weights V1 (-)",
    "dnn_seed": "random seed of V1 (-)",
    "dnn_K1": "learning gain K1 of law 6.45 for the chain-form DNN observer (-)",
    "dnn_t_on": "the chain-form DNN observer's weights learn from t = dnn_t_on on (after "
                "the observer's own transient, ~4 / bandwidth) (s)",
    "dnn_robust": "robustness term of 6.45 in the chain-form DNN observer's law (bool)",
    "dnn_state_term": "P2 x_hat sigma^T term of 6.45 in the chain-form DNN observer's law "
                      "(bool)",
    "hg_K1": "K1 of the high-gain observer 8.12 (eps = 1 / bandwidth) (-)",
    "hg_K2": "K2 of the high-gain observer 8.12 (-)",
    "ekf_Q": "process-noise intensity Q of the EKF (reference), scalar x I (state^2 s)",
    "ekf_R": "measurement-noise intensity R of the EKF (state^2 s)",
    "ekf_P0": "initial covariance P(0) of the EKF, scalar x I (state^2)",
    "A": "Hurwitz matrix A of the book's observer 6.36, 2 x 2 (1/s)",
    "L1": "Luenberger gain of the book's observer on y - y_hat, (2,) (1/s)",
    "L2": "gain of the delay term L2/h of the delay_term variant, (2,) (-)",
    "h": "delay of the delay term y(t) - y(t - h) (s)",
    "K1": "learning gain K1 of the W1 law 6.45 of the book's design, scalar x I (-)",
    "delta": "regularisation delta of C+ = (C^T C + delta I)^-1 C^T (6.39) (-)",
    "Q0": "Q0 of the Riccati pair 6.43-6.44, scalar x I (-)",
    "Lambda4": "Lambda4 splitting the x_hat^T P2 Lh C Delta cross term, scalar x I (-)",
    "Lambda_d": "Lambda_d splitting C Delta(t - h) (Krasovskii weight), scalar x I (-)",
    "Lambda_f": "normaliser Lambda_f of the unmodelled dynamics, scalar x I (-)",
    "Lambda_xi2": "normaliser Lambda_xi2 of the output noise, scalar x I (-)",
    "Lambda3": "Lambda3 of the delta N_delta Delta part of 6.39, scalar x I (-)",
    "state_term": "include the P2 x_hat sigma^T term of law 6.45 in the book's design "
                  "(bool)",
    "robust": "include the robustness term of law 6.45 in the book's design (bool)",
    "x_hat0": "initial estimate x_hat(0) of every observer, (2,) (state units)",
    "u_amplitude": "amplitudes of the sum-of-sines input, per sine (input units)",
    "u_frequency": "frequencies of the first input's sines; the second input uses 1.3 x "
                   "(Hz)",
    "noise": "bound of the measurement noise |xi| <= noise on y = x1; 0: no noisy "
             "observers (state units)",
    "noise_hold": "hold time of the random noise levels (s)",
    "noise_tf": "time constant of the first-order noise filter (s)",
    "seed": "random seed of the noise levels (-)",
}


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


@experiment("observer-estimation",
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
    tr = simulate(loop, (0.0, cfg["t_end"]), cfg["dt"], method=cfg["method"],
                  record_every=cfg["record_every"], progress=ctx.progress, dtype=ctx.dtype,
                  device=ctx.device, on_divergence="return")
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


# ---------------------------------------------------------------------------- tracking
RICCATI = ("algebraic", "differential", "differential_stable")

class MatchedDNNPlant(Plant):
    """``x' = A x + W* sigma(x) + u`` (n = m = 2), ``sigma = 2/(1+exp(-2x)) - 1``, inputs
    saturated at ``|u_i| <= umax``: a plant in the class of the observer (same A and
    input term; ``W*`` unknown to it, ``W1(0) = 0``)."""

    n, m = 2, 2
    x0_default = (0.5, 0.5)

    def __init__(self, A, W, *, umax: float = 5.0, x0=None):
        super().__init__(x0)
        self.register_buffer("A", torch.as_tensor(A, dtype=torch.float64))
        self.register_buffer("W", torch.as_tensor(W, dtype=torch.float64))
        self.sigma = Sigmoid(2.0, 2.0, 1.0)
        self.umax = float(umax)

    def equations(self, t, x, u):
        us = u.clamp(-self.umax, self.umax)
        return x @ self.A.to(x.dtype).T + self.sigma(x) @ self.W.to(x.dtype).T + us


def observer_tracking_loop(cfg, *, riccati: str = "differential",
                           u_bounds: tuple[float, float] | None = None,
                           observer: str = "book") -> ClosedLoop:
    """Van der Pol measured through ``y = x1``, DNN observer + law 6.45, tracker of 6.2.5
    on ``x_hat`` with ``P_c`` algebraic (frozen at t = 0) or from 6.75 (``riccati``).
    ``observer``: ``"book"`` (the printed design, config ``A``, ``L1``...) or ``"chain"``
    (ours, :func:`chain_observer` with poles at ``-bandwidth``, as in observer-estimation)."""
    from torchdnn.control.observer_tracking import (
        ObserverTracker,
        WeightRiccatiTerms,
        weight_riccati,
    )
    from torchdnn.control.performance import PerformanceIndex
    from torchdnn.control.reference import circle_reference
    from torchdnn.control.saturation import Saturation

    if riccati not in RICCATI:
        raise ValueError(f"riccati: expected one of {RICCATI}, got {riccati!r}")
    if observer not in ("book", "chain"):
        raise ValueError(f"observer: expected 'book' or 'chain', got {observer!r}")
    design_kw = {"delta": cfg["delta"], "Q0": cfg["Q0"], "Lambda4": cfg["Lambda4"],
                 "Lambda_d": cfg["Lambda_d"], "Lambda_xi2": cfg["Lambda_xi2"],
                 "Lambda3": cfg["Lambda3"]}
    if observer == "chain":
        obs = chain_observer(dict(cfg, x_hat0=cfg["x_hat0"]), cfg["bandwidth"], noise=False)
        law = ObserverLaw(obs, observer_riccati(obs, **design_kw), K1=cfg["dnn_K1"],
                          state_term=False, robust=False, learn_hidden=False,
                          error_map="quasi_static", t_on=cfg["dnn_t_on"])
    else:
        W1_0 = None if cfg["plant"] == "van-der-pol" else \
            cfg["W_nominal_scale"] * torch.tensor(cfg["W_plant"], dtype=torch.float64)
        obs = DNNObserver(2, [[1.0, 0.0]], 2, A=cfg["A"], L1=cfg["L1"],
                          L2=cfg["L2"] or None, h=cfg["h"] if cfg["L2"] else None,
                          input_mode="direct", x_hat0=cfg["x_hat0"], W1=W1_0)
        obs.check_step(cfg["dt"])
        law = ObserverLaw(obs, observer_riccati(obs, **design_kw), K1=cfg["K1"],
                          state_term=cfg["state_term"], robust=cfg["robust"])
    terms = WeightRiccatiTerms(obs, Lambda=cfg["Lambda"], Q=cfg["Q"])
    # the chain form's fast, non-normal A fails the frequency condition of 6.75: the
    # tracking error keeps the config's A (ObserverTracker's A_c)
    A_c = cfg["A"] if observer == "chain" else None
    dre = weight_riccati(obs, terms, stable=riccati == "differential_stable", A_c=A_c)
    ctl = ObserverTracker(obs, Rc=cfg["Rc"], P=dre.P0, u_bounds=u_bounds,
                          qp_iters=cfg["qp_iters"], A_c=A_c)
    plant = ModifiedVanDerPol(x0=cfg["x0"]) if cfg["plant"] == "van-der-pol" else \
        MatchedDNNPlant(cfg["A"], cfg["W_plant"], x0=cfg["x0"])
    comps = {"plant": plant, "ref": circle_reference(2, held=()), "obs": obs, "law": law,
             "ctl": ctl, "sat": Saturation(-plant.umax, plant.umax),
             "perf": PerformanceIndex(2, 2, Qc=1.0, Rc=cfg["Rc"])}
    # the plant saturates |u_i| <= 5 (eq. 32): the observer must see the applied input
    wiring = observer_wiring(u="sat.u", law="law", weights=obs.weight_names)
    if obs.output_feedforward:
        wiring["ctl.y"] = "obs.y"
    wiring |= {"sat.u": "ctl.u", "plant.u": "sat.u", "ctl.x_hat": "obs.x_hat",
               "ctl.W1": "law.W1", "ctl.x_ref": "ref.x", "ctl.dx_ref": "ref.dx",
               "perf.x": "plant.x", "perf.x_ref": "ref.x", "perf.u": "sat.u"}
    if riccati != "algebraic":
        comps |= {"terms": terms, "dre": dre}
        wiring |= {"terms.W1": "law.W1", "dre.R": "terms.R", "dre.Q": "terms.Q",
                   "ctl.P": "dre.P"}
    return ClosedLoop(comps, wiring)


TRACKING_DEFAULTS = {
    **{k: v for k, v in ESTIMATION_DEFAULTS.items()
       if k not in ("noise", "noise_hold", "noise_tf", "u_amplitude", "u_frequency",
                    "calibration", "bandwidth", "bandwidth_factor", "hg_K1", "hg_K2",
                    "ekf_Q", "ekf_R", "ekf_P0", "dnn_robust", "dnn_state_term")},
    "A": [[-3.0, 1.0], [-1.0, -3.0]], "Lambda4": 3.0, "Lambda_d": 1.0, "L2": [],
    "x0": [0.5, 0.5], "x_hat0": [0.0, 0.0], "t_end": 12.0, "transient": 4.0,
    "plant": "matched", "W_plant": [[1.0, 0.5], [-0.75, 1.0]], "W_nominal_scale": 0.8,
    "Lambda": 10.0, "Q": 0.5, "Rc": 0.1, "u_max": 3.0, "qp_iters": 10,
    "riccati": "all", "state_term": False, "observer": "both", "bandwidth": 10.0,
}


TRACKING_HELP = {
    **{k: v for k, v in ESTIMATION_HELP.items() if k in TRACKING_DEFAULTS},
    "L2": "gain of the observer's delay term L2/h, (2,); [] = no delay term (-)",
    "h": "delay of the observer's delay term; used only when L2 is given (s)",
    "Lambda_f": "not used by observer-tracking (kept from observer-estimation) (-)",
    "state_term": "include the P2 x_hat sigma^T term of law 6.45 in the book observer "
                  "(bool)",
    "observer": "'book': the printed observer design in every run; 'both': also one run "
                "(named chain) with the chain-form DNN observer of observer-estimation "
                "(ours), riccati = differential_stable (-)",
    "bandwidth": "poles of the chain-form observer, all at -bandwidth (rad/s)",
    "seed": "not used by observer-tracking: no random signals (-)",
    "x0": "initial plant state, (2,) (state units)",
    "plant": "'matched' (x' = A x + W* sigma(x) + sat(u)) or 'van-der-pol' (-)",
    "W_plant": "W* of the matched plant, 2 x 2 (1/s)",
    "W_nominal_scale": "observer W1(0) = W_nominal_scale W_plant (matched plant only) (-)",
    "Lambda": "Lambda of R_t = W1 Lam^-1 W1^T + Lam^-1 + B B^T in 6.75, scalar x I (-)",
    "Q": "Q of Q_t = 2 Lam_sigma + Q in 6.75, scalar x I (-)",
    "Rc": "control weight Rc of the tracker and of the performance index (-)",
    "u_max": "input box |u_i| <= u_max of the extra constrained run (6.77-6.79); 0: no "
             "constrained run (input units)",
    "qp_iters": "iterations of the constrained gradient scheme 6.77-6.79 (iterations)",
    "riccati": "P_c choice: algebraic, differential, differential_stable or all (-)",
}


@experiment("observer-tracking",
            help="book 6.2.5: Van der Pol tracks the circle with only y = x1 measured "
                 "(DNN observer + law 6.45, local optimal control with the weight-dependent "
                 "differential Riccati 6.75; algebraic vs differential; constrained by 6.77-6.79)",
            defaults=TRACKING_DEFAULTS, key_help=TRACKING_HELP)
def observer_tracking(cfg: dict, ctx: RunContext) -> ExperimentResult:
    from torchdnn.control.observer_tracking import spd_report

    choices = RICCATI if cfg["riccati"] == "all" else (cfg["riccati"],)
    runs = {name: {"riccati": name} for name in choices}
    if cfg["u_max"] > 0:
        runs["constrained"] = {"riccati": choices[-1],
                               "u_bounds": (-cfg["u_max"], cfg["u_max"])}
    if cfg["observer"] not in ("book", "both"):
        raise ValueError(f"observer: expected 'book' or 'both', got {cfg['observer']!r}")
    if cfg["observer"] == "both":
        runs["chain"] = {"riccati": "differential_stable", "observer": "chain"}
    metrics: dict[str, float] = {}
    trs, status, msg = {}, "ok", ""
    for name, kw in runs.items():
        loop = observer_tracking_loop(cfg, **kw).to(ctx.dtype)
        t0 = time.perf_counter()
        tr = simulate(loop, (0.0, cfg["t_end"]), cfg["dt"], method=cfg["method"],
                      record_every=cfg["record_every"], progress=ctx.progress,
                      dtype=ctx.dtype, device=ctx.device, on_divergence="return")
        metrics[f"{name}_wall_time_s"] = time.perf_counter() - t0
        trs[name] = tr
        t = tr.t
        x, xr, xh = tr["plant.x"][:, 0], tr["ref.x"][:, 0], tr["obs.x_hat"][:, 0]
        u = tr["sat.u"][:, 0]
        sel = t >= cfg["transient"]
        ok = tr.status == "ok"
        metrics[f"{name}_diverged"] = float(not ok)
        metrics[f"{name}_t_reached"] = float(t[-1])
        nan = float("nan")
        metrics[f"{name}_rms_tracking_error"] = float(
            (x - xr)[sel].pow(2).sum(-1).mean().sqrt()) if ok else nan
        metrics[f"{name}_rms_estimation_error"] = float(
            (xh - x)[sel].pow(2).sum(-1).mean().sqrt()) if ok else nan
        metrics[f"{name}_J_D"] = float(tr["perf.J_D"][-1, 0])
        metrics[f"{name}_J_u"] = float(tr["perf.J_u"][-1, 0])
        metrics[f"{name}_peak_input"] = float(u.abs().max())
        metrics[f"{name}_V_rise_fraction"] = rise_fraction(t, tr["law.V"][:, 0], t_min=cfg["h"])
        Pc = tr["dre.P"][:, 0] if kw["riccati"] != "algebraic" else \
            loop.blocks["ctl"].P.expand(len(t), 2, 2)
        for k, v in spd_report(Pc).items():
            metrics[f"{name}_Pc_{k}"] = v
        if not ok:
            msg += f"{name}: {tr.message}; "
    # the book's forward 6.75 is expected to leave the positive cone (see notes): a
    # divergence of that variant is a result; the run fails only if the others fail
    if any(trs[k].status != "ok" for k in trs if k != "differential"):
        status = "diverged"
    main = "differential_stable" if "differential_stable" in trs else choices[0]
    tr = trs[main]
    t = tr.t
    xr = tr["ref.x"][:, 0]

    def padded(v):  # diverged runs are shorter: pad with NaN to the main run's length
        out = torch.full((len(t), *v.shape[1:]), float("nan"), dtype=v.dtype)
        out[: min(len(t), len(v))] = v[: len(t)]
        return out

    figures = {
        "states": compare_states(t, {"reference": xr, **{k: padded(v["plant.x"][:, 0])
                                                       for k, v in trs.items()}},
                                 names=("x1", "x2"),
                                 title="observer-based tracking (only y = x1 measured)"),
        "errors": plot_signals(t, {k: padded((v["plant.x"][:, 0] - v["ref.x"][:, 0])
                                             .norm(dim=-1)) for k, v in trs.items()},
                               ylabel="|x - x*|", logy=True, title="tracking error"),
        "inputs": plot_signals(t, {k: padded(v["sat.u"][:, 0]) for k, v in trs.items()},
                               ylabel="u", title="control inputs"),
    }
    pcs = {k: padded(torch.linalg.eigvalsh(v["dre.P"][:, 0])[:, 0]) for k, v in trs.items()
           if "dre.P" in v.signals}
    if main != "algebraic" and "dre.P" in tr.signals:
        Pc = tr["dre.P"][:, 0]
        fig = plot_signals(t, {"P11": Pc[:, 0, 0], "P12": Pc[:, 0, 1], "P22": Pc[:, 1, 1],
                               **{f"lambda_min {k}": v for k, v in pcs.items()}},
                           ylabel="P_c(t)", title=f"Riccati solution P_c(t) of 6.75, {main} "
                           "(book fig. 7.13)")
        lo = float(torch.nan_to_num(Pc, nan=0.0).min())
        hi = float(torch.nan_to_num(Pc, nan=0.0).max())
        fig.axes[0].set_ylim(min(lo, 0.0) - 0.1, hi + 0.1)
        figures["riccati"] = fig
    traj = {"t": t, "x": tr["plant.x"][:, 0], "u": tr["sat.u"][:, 0], "y": tr["obs.y"][:, 0],
            "x_hat": tr["obs.x_hat"][:, 0], "x_ref": xr, "V": tr["law.V"][:, 0],
            "W1": tr["law.W1"][:, 0]}
    if "dre.P" in tr.signals:
        traj["P_c"] = tr["dre.P"][:, 0]
    if "algebraic" in trs and "differential_stable" in trs:
        metrics["differential_stable_over_algebraic_rms"] = (
            metrics["differential_stable_rms_tracking_error"]
            / metrics["algebraic_rms_tracking_error"])
    notes = {
        "plant": f"{cfg['plant']}: 'matched' = x' = A x + W* tanh-sigmoid(x) + sat(u) with "
                 "the observer's A, W* = W_plant, observer W1(0) = W_nominal_scale W*; "
                 "'van-der-pol' = Ricalde eq. 32 (W1(0) = 0). y = x1; reference: circle "
                 "x1*' = x2*, x2*' = -sin(x1*), x*(0) = (1, 0)",
        "observer": "book runs: single-layer DNN observer, A = [[-3, 1], [-1, -3]] "
                    "(stability margin for the control Riccati equation), L2 = 0 by "
                    "default, law 6.45 (P2 term: state_term); chain run (ours): the "
                    "chain-form DNN observer of observer-estimation with poles at "
                    "-bandwidth, its + Ly y term cancelled in u1 (y is measured); both see "
                    "the saturated input",
        "control": "u = B^+ (x*' - A x* - W1 sigma(x_hat)) - Rc^-1 B^T P_c (x_hat - x*) "
                   "(6.9, 6.81 with W2 -> the known B = I)",
        "riccati": "R_t = W1 Lam^-1 W1^T + Lam^-1 + B B^T, Q_t = 2 Lam_sigma + Q (6.75), "
                   "P_c(0) the algebraic solution. algebraic: P_c(0) kept; differential: the "
                   "book's -P' = A^T P + P A + P R_t P + Q_t integrated forward (its "
                   "algebraic solution repels: P_c leaves the positive cone once W1 moves); "
                   "differential_stable: the same right-hand side with the sign reversed "
                   "(attracting; our choice, not in the book)",
        "constrained": "box |u_i| <= u_max by the gradient scheme 6.77-6.79, tau_k = "
                       "tau0 / (1 + k), qp_iters iterations from u_0 = 0, with the last "
                       "Riccati choice",
    }
    return ExperimentResult(trajectory=traj, metrics=metrics, figures=figures, notes=notes,
                            status=status, message=msg)
