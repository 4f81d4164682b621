"""Neuro trajectory tracking of the chaotic plants (book ch. 6, ch. 7 Exp. 1.2, 1.3, 2.2, 3.2).

Controller (book 6.8-6.9, ch. 7): identifier ``x_hat' = A x_hat + W1 sigma(x_hat) + B u``
(A = -8 I, x_hat(0) = (1, -5, 0), B = the plant's input matrix), weights by the sliding-mode
law (ch. 7, P = 20 I, tau = 0.01 s; default, with a boundary layer ``law_boundary = 0.05``
instead of the book's sgn: with sgn the switching term P sgn(D) enters u through
W1 sigma and dominates the tracking error, e.g. Lorenz tracking RMS 0.035 vs 0.0014)
or the Riccati gradient law; ``u = B^+ (v1 + u2)`` with
``v1 = phi(x*, t) - A x* - W1 sigma(x_hat)`` and a compensator ``u2``. Baselines that do
not use the identifier: PID (model-free) and LQR on the plant's linearisation with the
model feedforward (model-based).
"""

from __future__ import annotations

import torch

from torchdnn.control.reference import (
    SetPointReference,
    circle_reference,
)
from torchdnn.metrics import rms_after
from torchdnn.plants import Chua, Duffing, Lorenz
from torchdnn.plotting import (
    compare_states,
    metric_bars,
    phase_portrait,
    plot_signals,
)
from torchdnn.runner.base import ExperimentResult, RunContext, experiment
from torchdnn.runner.schema_rules import Cross, Rule
from torchdnn.runner.schema_tables import GE0, GT0
from torchdnn.studies.tracking.loops import (
    baseline_loop,
    compensator_variants_loop,
    neuro_tracking_loop,
)


def _run(loop, cfg, ctx):
    loop = loop.to(ctx.dtype)
    return ctx.simulate(loop, cfg)


def _signals(tr):
    """Plant state, reference and the *applied* input (after saturation when present)."""
    x = tr["plant.x"][:, 0]
    try:
        u = tr["sat.u"][:, 0]
    except KeyError:
        u = tr["ctl.u"][:, 0]
    xr = tr["ref.x"][:, 0].expand_as(x)
    return x, xr, u


def _window_error(t, x, xr, t0, t1):
    sel = (t >= t0) & (t <= t1)
    return float((x - xr)[sel].norm(dim=-1).max())


def _tv(u):
    return float(u.diff(dim=0).abs().sum())


def controller_kwargs(cfg):
    """The controller keys of :func:`neuro_tracking_loop` that take effect with ``cfg``'s
    law and Riccati choice (``tau`` always: the derivative compensator's window too)."""
    keys = ["A", "law", "tau", "R", "Q", "gain", "riccati"]
    keys += ["law_P", "law_boundary"] if cfg["law"] == "sliding" else ["K1"]
    if cfg["riccati"] != "algebraic":
        keys.append("riccati_Lambda_w")
    return {k: cfg[k] for k in keys}


NEURO_DEFAULTS = {"dt": 2.5e-3, "method": "heun", "compile": "trace", "record_every": 4,
                  "A": -8.0,
                  "law": "sliding", "law_P": 20.0, "tau": 0.01, "law_boundary": 0.05,
                  "K1": 5000.0, "R": 0.3, "Q": 1.0, "gain": 1.0, "baselines": True,
                  "riccati": "algebraic", "riccati_Lambda_w": 1e4}

# --show-config: one line per key, with its unit (see ``experiment(key_help=...)``)
NEURO_HELP = {
    "A": "Hurwitz matrix A of the identifier (scalar a -> a I) (1/s)",
    "law": "identifier learning law: sliding or riccati (-)",
    "law_P": "sliding-mode learning gain P (scalar -> P I) (state units/s)",
    "tau": "delay of the backward-difference derivative estimates (s)",
    "law_boundary": "sliding-mode learning: sat(D/phi) boundary layer when > 0 (state units)",
    "K1": "learning gain of the riccati law (-)",
    "R": "input weight R of the local-optimal control Psi(u) = 2 g D*^T P u + u^T R u (-)",
    "Q": "Riccati weight Q of the controller's P (scalar -> Q I) (-)",
    "gain": "g in Psi(u); 1 = true minimiser, 2 = the book's printed law 6.28 (-)",
    "riccati": "controller P: algebraic (6.25), differential or differential_stable (6.75) (-)",
    "riccati_Lambda_w": "Lambda_w of R_t = Lambda + W1 W1^T / Lambda_w in 6.75 (-)",
    "set1": "first set point x* (plant state units)",
    "set2": "second set point x*, from t_switch on (plant state units)",
    "t_switch": "time of the switch from set1 to set2 (s)",
    "smooth": "smoothing time of the set-point step (s)",
    "settle": "settling time left out of the set-point errors (s)",
    "x3_ref": "constant reference of x3 while (x1, x2) follow the circle (plant state units)",
    "chain_c": "c of the filtered error s = e2 + c e1 for the single input (1/s)",
    "k_sliding": "gain of the sliding-mode compensator (plant input units)",
    "boundary": "boundary layer of the sliding-bl compensator (state units)",
    "u_max": "input bound |u_i| <= u_max of the constrained QP variant (plant input units)",
}


# ---------------------------------------------------------------------------- Exp. 1.2
TRACKING_RULES = {"law": Rule(choices=("sliding", "riccati")), "law_P": GT0,
                  "riccati": Rule(choices=("algebraic", "differential", "differential_stable")),
                  "riccati_Lambda_w": GT0}
REGULATION_CROSS = (
    Cross(("t_switch", "t_end"), lambda c: c["t_switch"] < c["t_end"], "t_switch < t_end"),
    Cross(("settle", "t_switch"), lambda c: c["settle"] < c["t_switch"],
          "settle < t_switch"),
    Cross(("settle", "t_switch", "t_end"),
          lambda c: c["settle"] < c["t_end"] - c["t_switch"], "settle < t_end - t_switch"))


@experiment("lorenz-regulation",
            rules={**TRACKING_RULES, "settle": GE0, "t_switch": GT0}, cross=REGULATION_CROSS,
            help="book Exp. 1.2: neuro local-optimal regulation of Lorenz to two set points",
            defaults={"t_end": 10.0, "t_switch": 4.8, "set1": [11.0, 11.0, 45.0],
                      "set2": [8.5, 8.5, 28.0], "x0": [10.0, 10.0, 10.0],
                      "x_hat0": [1.0, -5.0, 0.0], "smooth": 0.05, "settle": 1.0,
                      **NEURO_DEFAULTS}, key_help=NEURO_HELP)
def lorenz_regulation(cfg: dict, ctx: RunContext) -> ExperimentResult:
    def ref():
        return SetPointReference([0.0, cfg["t_switch"]], [cfg["set1"], cfg["set2"]],
                                 smooth=cfg["smooth"])

    runs = {"neuro": neuro_tracking_loop(Lorenz(x0=cfg["x0"]), ref(), x_hat0=cfg["x_hat0"],
                                         **controller_kwargs(cfg))}
    if cfg["baselines"]:
        runs["pid"] = baseline_loop(Lorenz(x0=cfg["x0"]), ref(), "pid")
        runs["lqr"] = baseline_loop(Lorenz(x0=cfg["x0"]), ref(), "lqr", x_op=cfg["set1"])
    ts, t_end = cfg["t_switch"], cfg["t_end"]
    metrics, curves, status, msg = {}, {}, "ok", ""
    trs = {}
    for name, loop in runs.items():
        tr = _run(loop, cfg, ctx)
        trs[name] = tr
        t = tr.t
        x, xr, u = _signals(tr)
        metrics[f"{name}_settling_error_set1"] = _window_error(t, x, xr, cfg["settle"],
                                                               ts - 0.2)
        metrics[f"{name}_settling_error_set2"] = _window_error(t, x, xr, ts + cfg["settle"],
                                                               t_end)
        metrics[f"{name}_peak_input"] = float(u.abs().max())
        metrics[f"{name}_peak_input_after_1s"] = float(u[t >= 1.0].abs().max())
        metrics[f"{name}_J_D"] = float(tr["perf.J_D"][-1, 0])
        metrics[f"{name}_J_u"] = float(tr["perf.J_u"][-1, 0])
        metrics[f"{name}_input_tv"] = _tv(u)
        curves[name] = x
        if tr.status != "ok":
            status, msg = tr.status, f"{name}: {tr.message}"
    return _neuro_result(
        trs, curves, metrics, status, msg,
        states_title="Lorenz regulation (book fig. 7.6-7.8)",
        phase=lambda x, xr: phase_portrait({"neuro": x[:, [0, 2]]}, labels=("x1", "x3"),
                                           title="phase trajectory (book fig. 7.9)"),
        error_title="regulation error",
        notes=_notes(cfg, "set points smoothed by sigmoids of time constant `smooth` s "
                     "(book 10.21); settling error = max |x - x*| over [settle, t_switch - "
                     "0.2] and [t_switch + settle, t_end]"))


def _neuro_result(trs, curves, metrics, status, msg, *, states_title, phase, error_title,
                  notes, names=None) -> ExperimentResult:
    """Figures and run-contract arrays of the neuro run, with every run's states."""
    tr = trs["neuro"]
    t = tr.t
    x, xr, u = _signals(tr)
    figures = {
        "states": compare_states(t, {"reference": xr, **curves}, names=names,
                                 title=states_title),
        "phase": phase(x, xr),
        "inputs": plot_signals(t, {"u": u}, ylabel="u", title="neuro control inputs"),
        "error": plot_signals(t, {k: (c - xr).norm(dim=-1) for k, c in curves.items()},
                              ylabel="|x - x*|", logy=True, title=error_title),
    }
    traj = {"t": t, "x": x, "u": u, "x_ref": xr, "x_hat": tr["dnn.x_hat"][:, 0],
            "W1": tr["law.W1"][:, 0], "J_D": tr["perf.J_D"][:, 0]}
    _lyapunov_and_riccati(tr, traj, metrics, figures)
    return ExperimentResult(trajectory=traj, metrics=metrics, figures=figures, status=status,
                            message=msg, notes=notes)


def _lyapunov_and_riccati(tr, traj, metrics, figures) -> None:
    """Record the law's Lyapunov function (``V``, or ``V_D`` when the true weights are
    unknown) with the fraction of time it rises (mu = 0), and ``P_c(t)`` of 6.75 when the
    differential Riccati option is on (book fig. 7.13), with its definiteness."""
    from torchdnn.control.observer_tracking import spd_report
    from torchdnn.laws.monitoring import rise_fraction

    t = tr.t
    key = "law.V" if "law.V" in tr.signals else "law.V_D" if "law.V_D" in tr.signals else None
    if key is not None:
        V = tr[key][:, 0]
        traj["V"] = V
        metrics["neuro_V_rise_fraction"] = rise_fraction(t, V)
        figures["lyapunov"] = plot_signals(t, {key.split(".")[1]: V}, ylabel="V", logy=True,
                                           title="Lyapunov function of the learning law")
    if "dre.P" in tr.signals:
        Pc = tr["dre.P"][:, 0]
        traj["P_c"] = Pc
        for k, v in spd_report(Pc).items():
            metrics[f"neuro_Pc_{k}"] = v
        diag = {f"P{i + 1}{i + 1}": Pc[:, i, i] for i in range(Pc.shape[-1])}
        figures["riccati"] = plot_signals(t, diag, ylabel="P_c(t)",
                                          title="differential Riccati solution (book fig. 7.13)")


def _notes(cfg, extra=""):
    return {
        "identifier": "x_hat' = A x_hat + W1 sigma(x_hat) + B u (ch. 7), A = -8 I, "
                      "sigma = 2/(1+exp(-2x)) - 0.5",
        "law": (f"sliding-mode law (ch. 7, P = 20 I, tau = 0.01) with boundary layer "
                f"sat(D / {cfg.get('law_boundary')}) (book: sgn, law_boundary = 0; the sgn "
                "switching of amplitude P enters u through W1 sigma and is the dominant "
                "tracking disturbance), fed the input moving average (U_t - U_{t-tau})/tau "
                "to match its derivative estimate and break the algebraic loop")
        if cfg.get("law") == "sliding" else f"Riccati gradient law, K1 = {cfg.get('K1')}, P = I",
        "input_matrix": "identifier input matrix = the plant's known B = df/du",
        "u2": "local optimal -gain R^-1 P D*, P from A^T P + P A + P Lambda P + Q = 0 with "
              "Lambda = diag(0.84, 0.74, 0.84), Q = I, R = 0.3 I; gain = 1 (true minimiser; "
              "book prints 2)",
        "baselines": "PID Kp = 20, Ki = 50 (model-free); LQR on the Jacobian at the first "
                     "set point / reference start, Q = 100 I, R = I, plus model feedforward "
                     "(model-based: knows f)",
        "extra": extra,
    }


# ---------------------------------------------------------------------------- Exp. 1.3
def _tracking_experiment(cfg, ctx, make_plant, ref_fn, title, names=None, neuro_kw=None,
                         pid_kw=None, extra_note=""):
    runs = {"neuro": neuro_tracking_loop(make_plant(), ref_fn(), x_hat0=cfg["x_hat0"],
                                         **controller_kwargs(cfg), **(neuro_kw or {}))}
    if cfg["baselines"]:
        runs["pid"] = baseline_loop(make_plant(), ref_fn(), "pid", **(pid_kw or {}))
        x_op = ref_fn().x0.tolist()
        runs["lqr"] = baseline_loop(make_plant(), ref_fn(), "lqr", x_op=x_op)
    metrics, curves, status, msg, trs = {}, {}, "ok", "", {}
    for name, loop in runs.items():
        tr = _run(loop, cfg, ctx)
        trs[name] = tr
        t = tr.t
        x, xr, u = _signals(tr)
        e = x - xr
        metrics[f"{name}_rms_error_after_transient"] = rms_after(t, e, cfg["transient"], norm=True)
        late = e[t >= cfg["transient"]]  # empty when the run diverged before `transient`
        metrics[f"{name}_max_error_after_transient"] = float(
            late.norm(dim=-1).max()) if len(late) else float("nan")
        metrics[f"{name}_input_rms"] = rms_after(t, u, cfg["transient"], norm=True)
        metrics[f"{name}_peak_input"] = float(u.abs().max())
        metrics[f"{name}_input_tv"] = _tv(u)
        metrics[f"{name}_J_D"] = float(tr["perf.J_D"][-1, 0])
        curves[name] = x
        if tr.status != "ok":
            status, msg = tr.status, f"{name}: {tr.message}"
    return _neuro_result(
        trs, curves, metrics, status, msg, states_title=title, names=names,
        phase=lambda x, xr: phase_portrait({"reference": xr, "neuro": x},
                                           title="phase portrait (x1, x2)"),
        error_title="tracking error",
        notes=_notes(cfg, "reference 'circle' x1*' = x2*, x2*' = -sin(x1*), x*(0) = (1, 0) "
                     "(reconstructed, docs/theory/control.md); errors after `transient` s. "
                     + extra_note))


TRACK_DEFAULTS = {"t_end": 10.0, "transient": 1.0, **NEURO_DEFAULTS}


@experiment("lorenz-tracking",
            rules=TRACKING_RULES,
            help="book Exp. 1.3: neuro tracking of the circular reference by Lorenz, x3* = 50",
            defaults={"x0": [10.0, 10.0, 10.0], "x_hat0": [1.0, -5.0, 0.0], "x3_ref": 50.0,
                      **TRACK_DEFAULTS}, key_help=NEURO_HELP)
def lorenz_tracking(cfg: dict, ctx: RunContext) -> ExperimentResult:
    return _tracking_experiment(
        cfg, ctx, lambda: Lorenz(x0=cfg["x0"]),
        lambda: circle_reference(3, held=(cfg["x3_ref"],)),
        "Lorenz tracking of the circle (book fig. 7.10-7.13)")


@experiment("duffing-tracking",
            rules={**TRACKING_RULES, "chain_c": GT0},
            help="book Exp. 2.2: neuro tracking of the circle by the Duffing oscillator",
            defaults={"x0": [1.0, 1.0], "x_hat0": [1.0, -5.0], "chain_c": 2.0,
                      **TRACK_DEFAULTS}, key_help=NEURO_HELP)
def duffing_tracking(cfg: dict, ctx: RunContext) -> ExperimentResult:
    c = cfg["chain_c"]
    return _tracking_experiment(
        cfg, ctx, lambda: Duffing(x0=cfg["x0"]), lambda: circle_reference(2, held=()),
        "Duffing tracking (book fig. 7.17-7.18)", names=("x1", "x2"),
        neuro_kw={"chain": ([(0, 1)], c)}, pid_kw={"chain_c": c},
        extra_note=f"one input on x2: the x2 channel tracks x2* - c (x1 - x1*), c = {c} 1/s "
                   "(FilteredErrorReference; s = D2 + c D1 -> 0 gives D1' = -c D1); the PID "
                   "baseline acts on the same s")


@experiment("chua-tracking",
            rules=TRACKING_RULES,
            help="book Exp. 3.2: neuro tracking of the circle by Chua's circuit, x3* = 0",
            defaults={"x0": [0.1, 0.1, 0.1], "x_hat0": [1.0, -5.0, 0.0], "x3_ref": 0.0,
                      **TRACK_DEFAULTS}, key_help=NEURO_HELP)
def chua_tracking(cfg: dict, ctx: RunContext) -> ExperimentResult:
    return _tracking_experiment(cfg, ctx, lambda: Chua(x0=cfg["x0"]),
                                lambda: circle_reference(3, held=(cfg["x3_ref"],)),
                                "Chua tracking (book fig. 7.22-7.23)")


# ---------------------------------------------------------------------------- compensators
@experiment("tracking-compensators",
            rules={**TRACKING_RULES, "k_sliding": GT0, "u_max": GT0},
            help="book 6.1: the four compensators u2 (+ input-constrained local optimal) "
                 "on Lorenz tracking the circle, same identifier",
            defaults={"x0": [10.0, 10.0, 10.0], "x_hat0": [1.0, -5.0, 0.0], "x3_ref": 50.0,
                      "k_sliding": 2.0, "boundary": 0.05, "u_max": 250.0,
                      **{**TRACK_DEFAULTS, "t_end": 3.0, "record_every": 1}},
            key_help=NEURO_HELP)
def tracking_compensators(cfg: dict, ctx: RunContext) -> ExperimentResult:
    variants = {"none": {"compensator": "none"}, "exact": {"compensator": "exact"},
                "sliding": {"compensator": "sliding", "k_sliding": cfg["k_sliding"]},
                "sliding-bl": {"compensator": "sliding", "k_sliding": cfg["k_sliding"],
                               "boundary": cfg["boundary"]},
                "derivative": {"compensator": "derivative"},
                "local-optimal": {"compensator": "local-optimal"},
                "local-optimal-constrained": {"compensator": "local-optimal",
                                              "u_bounds": (-cfg["u_max"], cfg["u_max"])}}
    metrics, curves, inputs, errors, status, msg = {}, {}, {}, {}, "ok", ""
    names = list(variants) + (["pid", "lqr"] if cfg["baselines"] else [])
    runs = _compensator_runs(cfg, ctx, variants)
    if cfg["baselines"]:
        runs |= _baseline_runs(cfg, ctx)
    for name in names:
        run = runs[name]
        t, x, xr, u = run["t"], run["x"], run["x_ref"], run["u"]
        e = x - xr
        metrics[f"{name}_rms_error_after_transient"] = rms_after(t, e, cfg["transient"], norm=True)
        metrics[f"{name}_input_energy"] = float(run["int_u"][-1] / 0.3)  # int |u|^2
        metrics[f"{name}_chattering_tv"] = _tv(u[t >= cfg["transient"]])
        metrics[f"{name}_peak_input"] = float(u.abs().max())
        curves[name], inputs[name], errors[name] = x, u, e.norm(dim=-1)
        if "u_bounds" in variants.get(name, {}):
            u_req = run["u_req"]  # controller output before the saturation block
            metrics[f"{name}_bound_active_fraction"] = float(
                (u_req.abs().amax(-1) >= cfg["u_max"] * (1 - 1e-6)).double().mean())
            metrics[f"{name}_qp_max_violation"] = float(run["violation"].max())
            metrics[f"{name}_requested_peak_input"] = float(u_req.abs().max())
        if run["status"] != "ok":
            status, msg = run["status"], f"{name}: {run['message']}"
    t, xr = runs[names[-1]]["t"], runs[names[-1]]["x_ref"]  # the last run's, as before
    figures = {
        "errors": plot_signals(t, errors, ylabel="|x - x*|", logy=True,
                               title="tracking error per compensator"),
        "inputs_u2": plot_signals(t, {k: inputs[k][:, 1] for k in variants}, ylabel="u_2",
                                  title="second input per compensator"),
        "states": compare_states(t, {"reference": xr, **{k: curves[k] for k in
                                                         ("exact", "sliding", "local-optimal")}},
                                 title="states (reference vs compensators)"),
        "table": _bar_table(metrics, names),
    }
    fig = plot_signals(t, {"unconstrained": inputs["local-optimal"],
                           "constrained": inputs["local-optimal-constrained"]}, ylabel="u",
                       title=f"local optimal: inputs without / with |u_i| <= {cfg['u_max']:g}")
    for sgn in (-1, 1):
        fig.axes[0].axhline(sgn * cfg["u_max"], color="k", ls=":", lw=0.8)
    fig.axes[0].set_xlim(0.0, min(1.0, float(t[-1])))
    figures["constrained_inputs"] = fig
    return ExperimentResult(
        trajectory={"t": t, "x": curves["local-optimal"], "u": inputs["local-optimal"],
                    "x_ref": xr, **{f"u_{k}": v for k, v in inputs.items()}},
        metrics=metrics, figures=figures, status=status, message=msg,
        notes=_notes(cfg, "compensators: exact (6.11) with the drift f(x, 0) measured; "
                     "sliding -k P^-1 sign(D*) (6.16), A^T P + P A = -I; derivative estimate "
                     "(6.18) over tau = 0.01 s, x_hat differenced like x; local optimal (6.28), "
                     "gain R^-1 P = 0.21 I (P = 0.0627 I: small next to A = -8 I, so its "
                     "effect on the error is small); sliding-bl: boundary layer `boundary`; "
                     "constrained: |u_i| <= u_max by the projected-gradient QP plus a "
                     "saturation block; input energy = int |u|^2 dt; "
                     "chattering = total variation of u after the transient"),
    )


#: the variant simulated as the batch's last sample. The batched loop computes per sample
#: what that variant's own loop computes, operation for operation, but torch's SIMD and
#: scalar kernels of ``sigmoid`` (the identifier's sigma) may differ in the last bit, and
#: which one a sample gets depends on where its entries lie in the (B, n) tensor: the
#: last sample's 3 entries lie in the scalar tail, as in its own (1, 3) run, so it is
#: bit-identical. The boundary-layer sliding compensator amplifies such 1-ulp
#: differences most (1.6e-12 relative in its metrics when it is not last, <= 2.4e-13
#: for every metric with it last; measured against the separate runs).
_BATCH_LAST = "sliding-bl"


def _compensator_runs(cfg, ctx, variants) -> dict[str, dict]:
    """All compensator variants in one batched simulation (sample b = the b-th variant,
    :func:`compensator_variants_loop`); per variant the signals of its own loop."""
    # batch order: the most sensitive variant last (see _BATCH_LAST)
    variants = {k: v for k, v in variants.items() if k != _BATCH_LAST} | (
        {_BATCH_LAST: variants[_BATCH_LAST]} if _BATCH_LAST in variants else {})
    tags = {name: name.replace("-", "_") for name in variants}
    loop = compensator_variants_loop(
        Lorenz(x0=cfg["x0"]), circle_reference(3, held=(cfg["x3_ref"],)),
        {tags[k]: v for k, v in variants.items()}, x_hat0=cfg["x_hat0"],
        **controller_kwargs(cfg))
    # a diverging sample stops alone ("freeze"; the loop's delays need a fixed step anyway)
    tr = ctx.simulate(loop.to(ctx.dtype), cfg, batch=len(variants), on_divergence="freeze")
    applied = "u.value" if "u" in loop.blocks else "ctl.u"  # u.value: a saturated variant's
    runs = {}
    for b, (name, kw) in enumerate(variants.items()):
        run = sample_run(tr, b, {"x": "plant.x", "u": applied, "int_u": "perf.int_u"})
        if "u_bounds" in kw:
            run |= sample_run(tr, b, {"u_req": "ctl.u",
                                       "violation": f"comp_{tags[name]}.violation"})
        runs[name] = run
    return runs


def _baseline_runs(cfg, ctx) -> dict[str, dict]:
    """The PID and LQR baselines as one batch (sample 0 PID, 1 LQR; :func:`baseline_loop`)."""
    kinds = ("pid", "lqr")
    ref = circle_reference(3, held=(cfg["x3_ref"],))
    loop = baseline_loop(Lorenz(x0=cfg["x0"]), ref, kinds, x_op=ref.x0.tolist())
    tr = ctx.simulate(loop.to(ctx.dtype), cfg, batch=len(kinds), on_divergence="freeze")
    return {k: sample_run(tr, b, {"x": "plant.x", "u": "u.value", "int_u": "perf.int_u"})
            for b, k in enumerate(kinds)}


def sample_run(tr, b, keys) -> dict:
    """Sample ``b`` of ``tr``: ``t``, ``x_ref``, ``status``, ``message`` and the signals
    ``keys`` (name -> loop signal); a sample frozen by ``on_divergence="freeze"`` keeps
    its records before its divergence time, as its own run would have stopped there."""
    t = tr.t
    keep = torch.ones_like(t, dtype=torch.bool)
    status, message = "ok", ""
    if tr.diverged_at is not None and bool(torch.isfinite(tr.diverged_at[b])):
        keep = t < tr.diverged_at[b]
        status, message = "diverged", f"diverged at t = {float(tr.diverged_at[b]):.6g} s"
    elif tr.diverged_at is None and tr.status != "ok":
        status, message = tr.status, tr.message
    run = {"t": t[keep], "x_ref": tr["ref.x"][:, 0][keep], "status": status,
           "message": message}
    for k, sig in keys.items():
        run[k] = tr[sig][:, b][keep]
    return run


def _bar_table(metrics, names):
    """One bar chart per metric (linear from zero unless the spread needs a log axis)."""
    import matplotlib.pyplot as plt

    panels = (("rms_error_after_transient", "RMS |x - x*| after the transient",
               "state units"),
              ("input_energy", "input energy int |u|^2 dt", "input units^2 s"),
              ("chattering_tv", "chattering: total variation of u", "input units"))
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8))
    for ax, (k, title, unit) in zip(axes, panels, strict=True):
        metric_bars({n: metrics[f"{n}_{k}"] for n in names}, ylabel=f"{k} [{unit}]",
                    title=title, ax=ax)
    fig.tight_layout()
    return fig
