"""DNN observer in the loop (book 6.2.5, ch. 7 Fig. 7.13): ``observer-tracking``, the
modified Van der Pol oscillator (or a plant in the observer's class) tracks a reference
with only ``y = x1`` measured: the tracker of 6.2.5 (direct linearisation + local optimal
``u*``) driven by ``x_hat``, with the weight-dependent differential Riccati equation 6.75."""

from __future__ import annotations

import time

import torch

from torchdnn.laws.monitoring import rise_fraction
from torchdnn.observers.dnn_observer import DNNObserver, observer_wiring
from torchdnn.observers.law import ObserverLaw, observer_riccati
from torchdnn.plants.chaotic import ModifiedVanDerPol
from torchdnn.plants.matched import MatchedDNNPlant
from torchdnn.plotting import compare_states, plot_signals
from torchdnn.runner.base import ExperimentResult, RunContext, experiment
from torchdnn.runner.schema_rules import Cross, Rule
from torchdnn.runner.schema_tables import GE0, GT0, INT_GE1
from torchdnn.sim import ClosedLoop, Component
from torchdnn.studies.observers.design import (
    ESTIMATION_DEFAULTS,
    ESTIMATION_HELP,
    OBSERVER_RULES,
    chain_observer,
)

RICCATI = ("algebraic", "differential", "differential_stable")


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
        obs = chain_observer(cfg, cfg["bandwidth"], noise=False)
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
    comps: dict[str, Component]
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
                    "ekf_Q", "ekf_R", "ekf_P0", "dnn_robust", "dnn_state_term",
                    "Lambda_f", "seed")},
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
    "state_term": "include the P2 x_hat sigma^T term of law 6.45 in the book observer "
                  "(bool)",
    "observer": "'book': the printed observer design in every run; 'both': also one run "
                "(named chain) with the chain-form DNN observer of observer-estimation "
                "(ours), riccati = differential_stable (-)",
    "bandwidth": "poles of the chain-form observer, all at -bandwidth (rad/s)",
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


TRACKING_RULES = {
    **OBSERVER_RULES,
    # L2 = [] is the explicit "no delay term"; otherwise one gain per state
    "L2": Rule(free_shape=True, numeric=True),
    "plant": Rule(choices=("matched", "van-der-pol")),
    "W_nominal_scale": GE0, "u_max": GE0, "qp_iters": INT_GE1,
    "riccati": Rule(choices=("algebraic", "differential", "differential_stable", "all")),
    "observer": Rule(choices=("book", "both")), "bandwidth": GT0}
TRACKING_CROSS = (
    Cross(("L2", "L1"), lambda c: len(c["L2"]) in (0, len(c["L1"])),
          "L2 = [] (no delay term) or as long as L1"),)


@experiment("observer-tracking",
            rules=TRACKING_RULES, cross=TRACKING_CROSS,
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
        loop = observer_tracking_loop(cfg, **kw).to(ctx.dtype)  # type: ignore[arg-type]  # str options
        t0 = time.perf_counter()
        tr = ctx.simulate(loop, cfg)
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
            loop.blocks["ctl"].P.expand(len(t), 2, 2)  # type: ignore[operator]  # the tracker's P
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


__all__ = ["observer_tracking_loop", "TRACKING_DEFAULTS", "RICCATI"]
