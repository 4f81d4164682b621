"""Distillation column, book 10.4 (``column-control``): neuro control (10.25) against a
decentralised PI on the book's set points and a feed step; see
:mod:`torchdnn.studies.column.experiments` for the recorded arrays and the integration."""

from __future__ import annotations

import math
import time

import torch

from torchdnn.control.linearization import DirectLinearization
from torchdnn.control.reference import SetPointReference
from torchdnn.laws.base import identifier_wiring
from torchdnn.plants.distillation import DistillationColumn
from torchdnn.plants.sharp_split import nearest_sharp_split, sharp_split_outputs
from torchdnn.plotting import compare_states, plot_signals
from torchdnn.runner.base import ExperimentResult, RunContext, experiment
from torchdnn.runner.schema_rules import Cross, Rule
from torchdnn.runner.schema_tables import GE0, GT0, SOLVERS
from torchdnn.sim import ClosedLoop
from torchdnn.sim.signals import Constant
from torchdnn.studies.column.control import (
    ColumnLearningLaw,
    ColumnLocalOptimal,
    DecentralisedPI,
    InputSum,
    equilibrium_identifier,
    step_gain_W2,
)
from torchdnn.studies.column.run import (
    COLUMN_KEY_HELP,
    COLUMN_RULES,
    COMMON,
    Y_NAMES,
    balance_metrics,
    column_arrays,
    column_from_config,
    column_loop,
    ramp,
    reconstruction,
    run_segments,
)

# ---------------------------------------------------------------------------- control
#: Book 10.4 set points, (x11*, x155*) as printed; switched at t_ref1, 8000 s, 20000 s.
BOOK_SET_POINTS = [[0.3, 0.8], [0.3, 0.9], [0.2, 0.8]]
SET_POINT_TIMES = (8000.0, 20000.0)
#: Metric windows (s): each set point's settled part (from 2500 s after its switch, 4000 s
#: for the first, to 1000 s before the next switch, where the 200 s sigmoid of the
#: reference has moved 0.7 % of the way) and the last 4000 s after the feed step.
WINDOWS = {"sp1": (4000.0, 7000.0), "sp2": (10500.0, 19000.0), "sp3": (22500.0, 31000.0),
           "feed": (36000.0, 40000.0)}
T_FEED_STEP = 32000.0
#: Open-loop step gains dy/du (mole fraction per mol/s), rows (x155, x11), columns
#: (R_L, R_V): +0.2 mol/s steps of `torchdnn run column-openloop` (R_L = 4, R_V = 3.5,
#: L_f = V_f = 2), read 4000 s after the step (note_13: dx11 = +0.0615, dx155 = -0.0531
#: for R_L; dx11 = -0.0471, dx155 = +0.0624 for R_V), divided by 0.2.
OPENLOOP_STEP_GAIN = [[-0.2655, 0.312], [0.3075, -0.2355]]


def column_set_points(cfg: dict, z) -> list[list[float]]:
    """The three set points in the output order ``y = (x155, x11)``. ``set_points`` is
    given as the book prints them, ``[x11*, x155*]``; ``set_points_mode="reachable"``
    replaces each by the nearest attainable output (:func:`nearest_sharp_split`)."""
    sp = cfg["set_points"]
    if (not isinstance(sp, list) or len(sp) != 3
            or any(not isinstance(p, (list, tuple)) or len(p) != 2 for p in sp)):
        raise ValueError(f"set_points: expected 3 pairs [x11*, x155*], got {sp!r}")
    for p in sp:
        if not all(0.0 < float(v) < 1.0 for v in p):
            raise ValueError(f"set_points: mole fractions must lie in (0, 1), got {sp!r}")
    y = [[float(p[1]), float(p[0])] for p in sp]
    mode = cfg["set_points_mode"]
    if mode == "reachable":
        y = nearest_sharp_split(z, torch.tensor(y, dtype=torch.float64))[0].tolist()
    elif mode != "given":
        raise ValueError(f"set_points_mode: expected 'given' or 'reachable', got {mode!r}")
    return y


def window_errors(t: torch.Tensor, y: torch.Tensor, r: torch.Tensor, y_reach: torch.Tensor,
                  window: tuple[float, float]) -> dict[str, float]:
    """Mean ``|y - r|`` per output and of the error norm over ``window`` (s), and the mean
    distance ``|y - y_reach|`` (Euclidean, mole fractions) to the attainable point nearest
    the window's set point. ``y``, ``r`` (T, 2) (outputs, set point) in the order
    (x155, x11); ``y_reach`` (2,). Empty dict if no record falls in the window (the run
    stopped before it)."""
    m = (t >= window[0]) & (t <= window[1])
    if not bool(m.any()):
        return {}
    e = (y[m] - r[m]).abs().mean(0)
    dist = (y[m] - y_reach).norm(dim=-1).mean()
    return {"mean_abs_err_x155": float(e[0]), "mean_abs_err_x11": float(e[1]),
            "mean_err_norm": float((y[m] - r[m]).norm(dim=-1).mean()),
            "dist_to_reachable": float(dist)}


def step_recovery(t: torch.Tensor, y: torch.Tensor, t_step: float, *, band: float,
                  pre: float = 1000.0) -> dict[str, float]:
    """Disturbance rejection per output (``y`` (T, 2) = (x155, x11)): the pre-step value
    ``y_pre`` = mean over ``[t_step - pre, t_step]``; after the step the largest deviation
    ``max |y - y_pre|``, the final deviation, and the recovery time: the time after
    ``t_step`` of the last record outside ``|y - y_pre| <= band``, 0 if it never leaves,
    NaN if it is outside at the end (``recovered`` 0). Needs records on both sides."""
    if not band > 0:
        raise ValueError(f"band: expected > 0 (mole fraction), got {band}")
    pre_m = (t >= t_step - pre) & (t <= t_step)
    post = t > t_step
    if not (bool(pre_m.any()) and bool(post.any())):
        return {}
    y_pre = y[pre_m].mean(0)
    dev = (y[post] - y_pre).abs()
    tp = t[post]
    out = {}
    for j, name in enumerate(("x155", "x11")):
        outside = dev[:, j] > band
        if not bool(outside.any()):
            rec, ok = 0.0, 1.0
        elif bool(outside[-1]):
            rec, ok = math.nan, 0.0
        else:
            rec, ok = float(tp[torch.nonzero(outside)[-1, 0]] - t_step), 1.0
        out[f"max_dev_{name}"] = float(dev[:, j].max())
        out[f"final_dev_{name}"] = float(dev[-1, j])
        out[f"recovery_s_{name}"] = rec
        out[f"recovered_{name}"] = ok
    return out


def _neuro_W2_0(cfg: dict, y0: torch.Tensor) -> torch.Tensor:
    mode = cfg["W2_init"]
    if mode == "book":
        return torch.eye(2, dtype=torch.float64)
    if mode == "step_gains":
        return step_gain_W2(cfg["step_gain"], y0, A=cfg["A"])
    if mode == "matrix":
        W = torch.as_tensor(cfg["W2_0"], dtype=torch.float64)
        if W.shape != (2, 2):
            raise ValueError(f"W2_0: expected a (2, 2) matrix, got {cfg['W2_0']!r}")
        return W
    raise ValueError(f"W2_init: expected 'step_gains', 'book' or 'matrix', got {mode!r}")


def control_loop(method: str, cfg: dict, col: DistillationColumn, y0: torch.Tensor,
                 y_sp: list[list[float]], W2_0: torch.Tensor) -> tuple[ClosedLoop, str, str | None]:
    """The closed loop of ``method`` ("pi" or "neuro") for :func:`column_control`: the
    column, the set-point reference (from ``y0`` to ``y_sp`` (3, 2), order (x155, x11)),
    the feed step and the controller. Returns (loop, input signal, y_hat signal or None)."""
    ref = SetPointReference([0.0, cfg["t_ref1"], *SET_POINT_TIMES], [y0.tolist(), *y_sp],
                            smooth=cfg["ref_smooth"])
    feed = ramp([0.0, T_FEED_STEP], [[4.0, 4.0], [6.0, 6.0]], cfg["ramp"])
    if method == "pi":
        pi = DecentralisedPI(u0=(cfg["R_L0"], cfg["R_V0"]), Kp=cfg["pi_Kp"], Ki=cfg["pi_Ki"],
                             u_min=cfg["pi_u_min"], u_max=cfg["pi_u_max"])
        blocks = {"ref": ref, "ctrl": pi}
        wiring = {"plant.u": "ctrl.u", "ctrl.y": "plant.y", "ctrl.y_ref": "ref.x"}
        u_sig, yh = "ctrl.u", None
    elif method == "neuro":
        ident = equilibrium_identifier(y0, (cfg["R_L0"], cfg["R_V0"]), A=cfg["A"], W2=W2_0)
        law = ColumnLearningLaw(ident, gain=cfg["learning_gain"])
        dl = DirectLinearization(ident)
        lo = ColumnLocalOptimal(ident, Rc=cfg["Rc"], P_c=cfg["P_c"],
                                eta=cfg["eta"] if cfg["eta"] > 0 else None)
        blocks = {"ref": ref, "dnn": ident, "law": law, "lin": dl, "lo": lo,
                  "ctrl": InputSum(u_min=cfg["neuro_u_min"], u_max=cfg["neuro_u_max"])}
        wiring = {"plant.u": "ctrl.u", **identifier_wiring(
                      ident.weight_names, x="plant.y", u="ctrl.u"),
                  "lin.x_hat": "dnn.x_hat", "lin.W1": "law.W1",
                  "lin.W2": "law.W2", "lin.x_ref": "ref.x", "lin.dx_ref": "ref.dx",
                  "lo.x_hat": "dnn.x_hat", "lo.W2": "law.W2", "lo.y": "plant.y",
                  "lo.y_ref": "ref.x", "ctrl.u1": "lin.u1", "ctrl.u_star": "lo.u_star"}
        u_sig, yh = "ctrl.u", "dnn.x_hat"
    else:
        raise ValueError(f"methods: expected 'pi' or 'neuro', got {method!r}")
    loop = column_loop(col, blocks, wiring, feed=feed, z=Constant(col.z_nominal))
    return loop, u_sig, yh


CONTROL_RULES = {
    **COLUMN_RULES, "solver": Rule(choices=SOLVERS), "pi_solver": Rule(choices=SOLVERS),
    "neuro_solver": Rule(choices=SOLVERS), "neuro_max_step": GE0, "R_L0": GT0,
    "R_V0": GT0, "eta": GE0, "P_c": GT0, "ref_smooth": GT0, "t_ref1": GT0, "t_pre": GT0,
    "pi_Kp": GE0, "pi_Ki": GE0, "pi_u_min": GE0, "neuro_u_min": GE0,
    "methods": Rule(choices=("pi", "neuro"), min_length=1, unique=True),
    "W2_init": Rule(choices=("step_gains", "book", "matrix")),
    "set_points": Rule(gt=0.0, lt=1.0),
    "set_points_mode": Rule(choices=("given", "reachable")), "recovery_band": GT0}


def _is_2x2(v) -> bool:
    return isinstance(v, list) and len(v) == 2 and all(isinstance(r, list) and len(r) == 2
                                                       for r in v)


CONTROL_CROSS = (
    Cross(("t_ref1", "t_end"), lambda c: c["t_ref1"] < c["t_end"], "t_ref1 < t_end"),
    Cross(("W2_init", "W2_0"), lambda c: c["W2_init"] != "matrix" or _is_2x2(c["W2_0"]),
          "W2_0 a 2 x 2 matrix when W2_init = matrix"))


@experiment("column-control",
            rules=CONTROL_RULES, cross=CONTROL_CROSS,
            help="neuro control (book 10.25) vs decentralised PI: set points and feed step",
            defaults={**COMMON, "solver": "BDF", "pi_solver": "LSODA", "neuro_solver": "BDF",
                      "neuro_max_step": 0.0, "t_end": 40000.0, "R_L0": 6.0, "R_V0": 6.0,
                      "learning_gain": 0.05, "A": -2.8, "Rc": 0.05, "eta": 0.0, "P_c": 0.84,
                      "ref_smooth": 200.0, "t_ref1": 1500.0, "t_pre": 6000.0, "pi_Kp": [4.5, 0.8],
                      "pi_Ki": [0.0075, 0.0013], "pi_u_min": [0.5, 0.5],
                      "pi_u_max": [30.0, 30.0], "neuro_u_min": [0.5, 0.5],
                      "neuro_u_max": [30.0, 30.0],
                      "methods": ["pi", "neuro"], "W2_init": "step_gains",
                      "step_gain": OPENLOOP_STEP_GAIN, "W2_0": [[1.0, 0.0], [0.0, 1.0]],
                      "set_points": BOOK_SET_POINTS, "set_points_mode": "given",
                      "recovery_band": 0.005},
            key_help=COLUMN_KEY_HELP)
def column_control(cfg: dict, ctx: RunContext) -> ExperimentResult:
    """Set points (x11*, x155*) = (0.3, 0.8), (0.3, 0.9) from 8000 s, (0.2, 0.8) from
    20000 s; L_f = V_f 4.0 -> 6.0 at 32000 s; horizon 40000 s (book 10.4). Both methods
    start from the same state: ``t_pre`` s of open loop at (R_L0, R_V0) from a uniform
    start; the reference starts at the outputs there and reaches the first set point
    around ``t_ref1``.

    Attainable outputs: the column makes a sharp split of comps. 1 and 5
    (:func:`~torchdnn.plants.distillation.sharp_split_outputs`), so at steady state the
    outputs satisfy ``z1 / x11 + z5 / x155 = 1``; of the book's set points only (0.3, 0.9)
    does for the default z, and none of (0.3, 0.8), (0.3, 0.9) together: no controller
    reaches all three. Metrics per window: mean |e| per output and the mean distance to
    the nearest attainable point (``dist_to_reachable``). ``set_points_mode="reachable"``
    runs the schedule of those nearest attainable points instead.

    Neuro controller: identifier 10.14 + direct linearisation + 10.25, the input
    saturated to ``neuro_u_min..neuro_u_max``; ``W2_init``: ``"step_gains"`` (default,
    :func:`~torchdnn.studies.column.control.step_gain_W2` of ``step_gain``), ``"book"``
    (``W2(0) = I``: wrong signs, stops at t ~ 43 s with B < 0) or ``"matrix"``
    (``W2_0``)."""
    col = column_from_config(cfg, (cfg["R_L0"], cfg["R_V0"]), (4.0, 4.0))
    y_sp = column_set_points(cfg, col.z_nominal)
    y_reach = nearest_sharp_split(col.z_nominal, torch.tensor(y_sp, dtype=torch.float64))[0]
    # start: the open-loop state after t_pre s at (R_L0, R_V0) from a uniform start
    pre = column_loop(col, {"u": Constant([cfg["R_L0"], cfg["R_V0"]])}, {"plant.u": "u.value"},
                      feed=Constant([4.0, 4.0]), z=Constant(col.z_nominal))
    start_pre = time.perf_counter()
    tr_pre, st, msg = run_segments(pre, cfg["t_pre"], 500.0, cfg, ctx)
    if st != "ok":
        return ExperimentResult({}, {}, status=st, message=f"start-up: {msg}", notes=col.notes())
    x_start = tr_pre["plant.x"][-1, 0]
    y0 = col.measure(x_start[None])[0]
    T = cfg["t_end"]
    metrics: dict[str, float] = {"startup_wall_s": time.perf_counter() - start_pre,
                                 "x11_start": float(y0[1]), "x155_start": float(y0[0])}
    for k, name in enumerate(("sp1", "sp2", "sp3")):
        metrics[f"{name}_x11"], metrics[f"{name}_x155"] = y_sp[k][1], y_sp[k][0]
        metrics[f"{name}_reach_x11"] = float(y_reach[k, 1])
        metrics[f"{name}_reach_x155"] = float(y_reach[k, 0])
        metrics[f"{name}_unreachable_by"] = float(
            (torch.tensor(y_sp[k], dtype=torch.float64) - y_reach[k]).norm())
    traj: dict[str, torch.Tensor] = {}
    curves, inputs = {}, {}
    status, message = "ok", ""
    W2_0 = _neuro_W2_0(cfg, y0)
    for method in cfg["methods"]:
        # the reference model (10.21) starts at the measured outputs y(0) and moves to the
        # first set point around t_ref1, so that no controller sees a step at t = 0
        loop, u_sig, yh = control_loop(method, cfg, col, y0, y_sp, W2_0)
        start = time.perf_counter()
        # per-method integrator (measured, note_13b): the PI drives the bottom to pure
        # comp. 5 (x155 -> 1 - 1e-11) chasing (0.2, 0.8), where BDF and Radau crawl and
        # LSODA does not; the neuro loop has lightly damped fast modes (identifier +
        # learning law, ~ -1.4 +- 1.5i 1/s), outside the stability sectors of BDF orders
        # 3-5 at large steps: where the loop tracks (reachable set points) BDF/LSODA take
        # 10^4-10^5 RHS calls per set-point change, erratically, and the L-stable Radau
        # IIA does not (36 s for the reachable schedule); where the saturation is active
        # (book set points) Radau crawls on its kinks and BDF takes 30 s: default BDF,
        # use neuro_solver=Radau for tracking schedules
        mcfg = cfg | {"solver": cfg[f"{method}_solver"],
                      "max_step": cfg["neuro_max_step"] if method == "neuro" else 0.0}
        tr, st, msg = run_segments(loop, T, cfg["record_dt"], mcfg, ctx,
                           overrides={"plant.x": x_start})
        wall = time.perf_counter() - start
        metrics[f"{method}_wall_s"] = wall
        if tr is not None:
            metrics[f"{method}_rhs_calls"] = tr.timings.get("rhs_calls", 0.0)
        metrics[f"{method}_ok"] = float(st == "ok")
        if st != "ok":
            status, message = st, f"{method}: {msg}"
        if tr is None:
            continue
        a = column_arrays(tr, u_sig, yh)
        r = tr["ref.x"][:, 0]
        e = a["y"] - r
        t = a["t"]
        sp_t = torch.tensor(y_sp, dtype=torch.float64)
        for k, name in enumerate(WINDOWS):
            kk = min(k, 2)  # the feed step happens during the third set point
            for key, v in window_errors(t, a["y"], sp_t[kk].expand_as(a["y"]), y_reach[kk],
                                        WINDOWS[name]).items():
                metrics[f"{method}_{name}_{key}"] = v
        for key, v in step_recovery(t, a["y"], T_FEED_STEP, band=cfg["recovery_band"]).items():
            metrics[f"{method}_feed_{key}"] = v
        metrics[f"{method}_J_D"] = float(torch.trapezoid((e**2).sum(-1), t) / (t[-1] - t[0]))
        metrics[f"{method}_t_reached"] = float(t[-1])
        metrics[f"{method}_u_min_reached_RL"] = float(a["u"][:, 0].min())
        metrics[f"{method}_u_min_reached_RV"] = float(a["u"][:, 1].min())
        metrics.update(balance_metrics(a, f"{method}_"))
        for k, v in a.items():
            traj[f"{method}_{k}" if k != "t" else f"{method}_t"] = v
        traj[f"{method}_y_ref"] = r
        if method == "neuro":
            traj["neuro_W1"], traj["neuro_W2"] = tr["law.W1"][:, 0], tr["law.W2"][:, 0]
        curves[method] = (t, a["y"], r)
        inputs[method] = (t, a["u"])
    traj["set_points_y"] = torch.tensor(y_sp, dtype=torch.float64)
    traj["reachable_y"] = y_reach
    figures = {}
    for method, (t, y, r) in curves.items():
        figures[f"{method}_outputs"] = compare_states(t, {"column": y, "set point": r},
                                                      names=Y_NAMES,
                                                      title=f"{method}: outputs (book 10.8-10.9)")
        figures[f"{method}_inputs"] = plot_signals(inputs[method][0], {"u": inputs[method][1]},
                                                   ylabel="mol/s",
                                                   title=f"{method}: R_L, R_V (10.10-10.11)")
    if curves:
        figures["attainable"] = _attainable_figure(col.z_nominal, curves, y_sp, y_reach)
    return ExperimentResult(traj, metrics, figures, status=status, message=message,
                            notes={**col.notes(), "reconstruction": reconstruction(),
                                   "start": f"{cfg['t_pre']} s open loop from a uniform "
                                            f"start at R_L = {cfg['R_L0']}, R_V = "
                                            f"{cfg['R_V0']}",
                                   "set_points": f"(x155*, x11*) = {y_sp} "
                                                 f"({cfg['set_points_mode']})",
                                   "attainable": "sharp split: z1/x11 + z5/x155 = 1 "
                                                 "(sharp_split_outputs); nearest points "
                                                 f"{y_reach.tolist()}",
                                   "neuro": "W1(0) diagonal with y_hat' = 0 at (y0, u0); "
                                            f"W2(0) = {W2_0.tolist()} ({cfg['W2_init']}); "
                                            f"u saturated to {cfg['neuro_u_min']}.."
                                            f"{cfg['neuro_u_max']} mol/s",
                                   "pi": "LV pairing R_L -> x11, R_V -> x155, gains "
                                         f"Kp = {cfg['pi_Kp']}, Ki = {cfg['pi_Ki']}",
                                   "integrator": f"scipy {cfg['solver']} (start-up), "
                                                 f"{cfg['pi_solver']} (pi), "
                                                 f"{cfg['neuro_solver']} (neuro, max_step "
                                                 f"{cfg['neuro_max_step']} s, 0 = none) "
                                                 "(torchdnn.sim.stiff), "
                                                 f"rtol {cfg['rtol']}, atol {cfg['atol']}, "
                                                 f"{cfg['segment']} s segments"})


def _attainable_figure(z, curves, y_sp, y_reach):
    """Output plane (x155, x11): the attainable curve, the set points, their nearest
    attainable points and the trajectories."""
    import matplotlib.pyplot as plt

    d = torch.linspace(0.16, 0.54, 400, dtype=torch.float64)
    c = sharp_split_outputs(z, d)
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.plot(c[:, 0], c[:, 1], "k-", lw=2, label="attainable (sharp split)")
    for method, (_, y, _) in curves.items():
        ax.plot(y[:, 0], y[:, 1], lw=1, label=method)
    sp = torch.tensor(y_sp)
    ax.plot(sp[:, 0], sp[:, 1], "rx", ms=10, mew=2, label="set points")
    ax.plot(y_reach[:, 0], y_reach[:, 1], "go", mfc="none", ms=9, label="nearest attainable")
    ax.set_xlabel("x_15,5 (bottom, heavy) [mol/mol]")
    ax.set_ylabel("x_1,1 (top, light) [mol/mol]")
    ax.set_title("attainable outputs and trajectories")
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    fig.tight_layout()
    return fig


__all__ = ["column_set_points", "window_errors", "step_recovery", "control_loop",
           "BOOK_SET_POINTS", "OPENLOOP_STEP_GAIN", "SET_POINT_TIMES", "WINDOWS", "T_FEED_STEP"]
