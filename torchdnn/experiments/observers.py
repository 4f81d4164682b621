"""DNN observers with partial measurement (book 6.2, 6.2.5, ch. 7 Fig. 7.13).

* ``observer-estimation``: the modified Van der Pol oscillator (Ricalde eq. 32) driven by a
  sum of sines, measured through ``y = x1`` only, observed by the single-layer DNN observer
  (6.36) with the learning law 6.45: Luenberger (``L2 = 0``) and delay-term variants,
  without and with bounded measurement noise, all in one simulation (one plant, four
  observers).
* ``observer-tracking``: the same plant made to track a reference with only ``y``
  measured: the tracker of 6.2.5 (direct linearisation + local optimal ``u*``) driven by
  ``x_hat``, with the weight-dependent differential Riccati equation 6.75.
"""

from __future__ import annotations

import time

import torch

from torchdnn.experiments.base import ExperimentResult, RunContext, experiment
from torchdnn.experiments.plotting import compare_states, plot_signals
from torchdnn.laws.monitoring import rise_fraction
from torchdnn.observers.dnn_observer import DNNObserver, MeasurementNoise, observer_wiring
from torchdnn.observers.law import ObserverLaw, observer_riccati
from torchdnn.plants.chaotic import ModifiedVanDerPol
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.sim.signals import RandomSteps, SumOfSines

VARIANTS = ("luenberger", "delay_term")


def _input_signal(cfg) -> SumOfSines:
    a = torch.tensor(cfg["u_amplitude"], dtype=torch.float64)
    f = torch.tensor(cfg["u_frequency"], dtype=torch.float64)
    return SumOfSines(torch.stack([a, a]), torch.stack([f, 1.3 * f]))


def make_observer(cfg, *, delay: bool, noise: bool) -> DNNObserver:
    """Single-layer DNN observer of the Van der Pol state from ``y = x1`` (``C = (1, 0)``),
    input term ``B u`` with the known ``B = I``, ``W1(0) = 0``."""
    return DNNObserver(2, [[1.0, 0.0]], 2, A=cfg["A"], L1=cfg["L1"],
                       L2=cfg["L2"] if delay else None, h=cfg["h"] if delay else None,
                       input_mode="direct", x_hat0=cfg["x_hat0"], noise=noise)


def estimation_loop(cfg) -> tuple[ClosedLoop, dict[str, DNNObserver]]:
    """Plant + input + noise + one observer/law pair per variant (names ``obs_<v>``,
    ``law_<v>``; ``<v>`` = ``luenberger``/``delay_term`` with ``_noisy`` when noise > 0)."""
    comps = {"plant": ModifiedVanDerPol(), "u": _input_signal(cfg)}
    wiring = {"plant.u": "u.value"}
    noisy = [False] + ([True] if cfg["noise"] > 0 else [])
    if cfg["noise"] > 0:
        d = float(cfg["noise"])
        comps["r"] = RandomSteps(1, cfg["noise_hold"], cfg["t_end"] + 1.0, -d, d,
                                 seed=cfg["seed"])
        comps["xi"] = MeasurementNoise(1, cfg["noise_tf"])
        wiring["xi.r"] = "r.value"
    observers = {}
    for variant in VARIANTS:
        for nz in noisy:
            name = variant + ("_noisy" if nz else "")
            obs = make_observer(cfg, delay=variant == "delay_term", noise=nz)
            obs.check_step(cfg["dt"])
            design = observer_riccati(obs, delta=cfg["delta"], Q0=cfg["Q0"],
                                      Lambda4=cfg["Lambda4"], Lambda_d=cfg["Lambda_d"],
                                      Lambda_f=cfg["Lambda_f"], Lambda_xi2=cfg["Lambda_xi2"],
                                      Lambda3=cfg["Lambda3"])
            law = ObserverLaw(obs, design, K1=cfg["K1"], state_term=cfg["state_term"])
            comps[f"obs_{name}"], comps[f"law_{name}"] = obs, law
            wiring |= observer_wiring(f"obs_{name}", noise="xi" if nz else None, u="u.value",
                                      law=f"law_{name}", weights=obs.weight_names)
            observers[name] = obs
    return ClosedLoop(comps, wiring), observers


def _rms(t, v, t0):
    return float(v[t >= t0].pow(2).mean().sqrt())


ESTIMATION_DEFAULTS = {
    "t_end": 20.0, "dt": 0.02, "method": "heun", "record_every": 2, "transient": 5.0,
    "A": [[-1.0, 1.0], [-1.0, -1.0]], "L1": [4.0, 2.0], "L2": [0.0, 0.2], "h": 0.2,
    "K1": 0.3, "delta": 0.01, "Q0": 0.1, "Lambda4": 30.0, "Lambda_d": 3.0,
    "Lambda_f": 1e4, "Lambda_xi2": 1e4, "Lambda3": 0.01, "state_term": False, "x_hat0": [0.5, 0.0],
    "u_amplitude": [0.5, 0.3], "u_frequency": [0.1, 0.37],
    "noise": 0.05, "noise_hold": 0.05, "noise_tf": 0.02, "seed": 0,
}


@experiment("observer-estimation",
            help="book 6.2: DNN observer (Luenberger vs delay term, law 6.45) of the Van der "
                 "Pol oscillator from y = x1, without and with bounded noise",
            defaults=ESTIMATION_DEFAULTS)
def observer_estimation(cfg: dict, ctx: RunContext) -> ExperimentResult:
    loop, observers = estimation_loop(cfg)
    loop = loop.to(ctx.dtype)
    t0 = time.perf_counter()
    tr = simulate(loop, (0.0, cfg["t_end"]), cfg["dt"], method=cfg["method"],
                  record_every=cfg["record_every"], progress=ctx.progress, dtype=ctx.dtype,
                  device=ctx.device, on_divergence="return")
    wall = time.perf_counter() - t0
    t = tr.t
    x = tr["plant.x"][:, 0]
    metrics: dict[str, float] = {"wall_time_s": wall}
    x_hats, errs, Vs = {}, {}, {}
    h = cfg["h"]
    for name in observers:
        xh = tr[f"obs_{name}.x_hat"][:, 0]
        err = xh - x
        x_hats[name], errs[name] = xh, err
        V = tr[f"law_{name}.V"][:, 0]
        Vs[name] = V
        metrics[f"{name}_rms_x2_error"] = _rms(t, err[:, 1], cfg["transient"])
        metrics[f"{name}_rms_x1_error"] = _rms(t, err[:, 0], cfg["transient"])
        metrics[f"{name}_max_x2_error"] = float(err[t >= cfg["transient"], 1].abs().max())
        # mu = 0: the fraction of time V rises at all (the bound of the noise-free,
        # exactly matched case); the Van der Pol plant is not matched, so this measures
        # how far the run is from that case. Tolerance 1e-6 of max V: round-off level.
        metrics[f"{name}_V_rise_fraction"] = rise_fraction(t, V, t_min=h)
    for nz in ("", "_noisy"):
        if f"luenberger{nz}" in observers:
            metrics[f"delay_over_luenberger{nz}_rms_x2"] = (
                metrics[f"delay_term{nz}_rms_x2_error"]
                / metrics[f"luenberger{nz}_rms_x2_error"])
    y = tr["obs_luenberger_noisy.y"][:, 0] if "luenberger_noisy" in observers else \
        tr["obs_luenberger.y"][:, 0]
    figures = {
        "states": compare_states(t, {"plant": x, **x_hats}, names=("x1", "x2"),
                                 title="Van der Pol state and DNN observer estimates (y = x1)"),
        "error_x2": plot_signals(t, {k: e[:, 1].abs() for k, e in errs.items()},
                                 ylabel="|x2_hat - x2|", logy=True,
                                 title="estimation error of the unmeasured state"),
        "lyapunov": plot_signals(t, Vs, ylabel="V (6.48)", logy=True,
                                 title="Lyapunov-Krasovskii function of Theorem 6.1"),
    }
    main = "delay_term" if "delay_term" in observers else next(iter(observers))
    traj = {"t": t, "x": x, "u": tr["u.value"][:, 0], "y": y, "x_hat": x_hats[main],
            "V": Vs[main], **{f"x_hat_{k}": v for k, v in x_hats.items()},
            **{f"V_{k}": v for k, v in Vs.items()}}
    notes = {
        "plant": "modified Van der Pol (Ricalde eq. 32), u = sum of sines (u_amplitude, "
                 "u_frequency; the second input at 1.3 x the frequencies), |u| < 5 so sat(u) = u",
        "measurement": "y = x1 + xi, xi = MeasurementNoise state: first-order filter (noise_tf "
                       "s) of RandomSteps in [-noise, noise] held noise_hold s, |xi| <= noise",
        "observer": "single layer (V = I), x_hat' = A x_hat + W1 sigma(x_hat) + u + L1 (y - "
                    "y_hat) [+ L2/h ((y_t - y_t-h) - (y_hat_t - y_hat_t-h))], sigma = "
                    "2/(1+exp(-2x)) - 1 (sigma(0) = 0, book 6.40), W1(0) = 0",
        "delay_access": "the observer reads the plant state and the noise state and forms "
                        "y = C x + xi itself, so the history buffer delivers y(t - h)",
        "law": "6.45 single layer with backprop and robustness terms; state_term (the P2 "
               "x_hat sigma^T term) off by default: it drives x_hat to 0, which Theorem 6.1 "
               "assumes (A6.1) but the excited plant does not do",
        "riccati": "P, P2 from 6.43-6.44 as reconstructed in torchdnn/observers/law.py",
        "metric": "RMS errors after `transient` s; V_rise_fraction: fraction of time V rises "
                  "(mu = 0) after t = h",
    }
    return ExperimentResult(trajectory=traj, metrics=metrics, figures=figures, notes=notes,
                            status=tr.status, message=tr.message)
