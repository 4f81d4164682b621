"""Shared parts of the distillation column experiments (book ch. 10): the loop with its
monitor, the recorded arrays, segmented stiff runs, the balance checks and the common
configuration keys. See :mod:`torchdnn.studies.column.experiments` for what is recorded."""

from __future__ import annotations

import math

import torch

from torchdnn.plants.column_data import RECONSTRUCTION, BubblePointError, InfeasibleOperation
from torchdnn.plants.distillation import DistillationColumn
from torchdnn.runner.schema_rules import Rule
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.sim.segments import simulate_segments
from torchdnn.sim.signals import Constant, Piecewise
from torchdnn.studies.column.control import (
    CONTROLLER_RECONSTRUCTION,
)
from torchdnn.studies.column.monitor import ColumnMonitor

#: the config rules every column experiment shares (beside the runner's by key name)
COLUMN_RULES = {"enthalpy": Rule(choices=("equimolar", "book", "exact")),
                "vapour_feed": Rule(choices=("same", "equilibrium"))}


Y_NAMES = ["x_15,5 (bottom, heavy)", "x_1,1 (top, light)"]
#: options of every column simulation (:mod:`torchdnn.sim.stiff`): forward-difference
#: Jacobians (76 rows instead of 150 per call; same solver call counts within a few %,
#: results within the solver tolerance of the central ones, README Distillation column)
STIFF_OPTIONS = {"inference_mode": True, "jacobian": "fd-forward"}


def column_loop(col: DistillationColumn, blocks: dict, wiring: dict, *, feed, z) -> ClosedLoop:
    """Plant + monitor + feed signals + ``blocks``; ``wiring`` must feed ``plant.u``."""
    comps = {"plant": col, "mon": ColumnMonitor(col), "feed": feed, "z": z, **blocks}
    w = {"plant.feed": "feed.value", "plant.z_feed": "z.value", "mon.x": "plant.x",
         "mon.feed": "feed.value", "mon.z_feed": "z.value", **wiring}
    w["mon.u"] = w["plant.u"]
    return ClosedLoop(comps, w)


def column_arrays(tr, u_signal: str, y_hat: str | None = None) -> dict[str, torch.Tensor]:
    """The contract arrays of a column run (sample 0) from a trajectory."""
    s = lambda k: tr[k][:, 0]  # noqa: E731
    feed = s("feed.value")
    out = {"t": tr.t, "x_stage": s("plant.x").reshape(len(tr.t), -1, 5), "T_stage": s("mon.T"),
           "L": s("mon.L"), "V": s("mon.V"), "M": s("mon.M"), "D": s("mon.D")[:, 0],
           "B_flow": s("mon.B")[:, 0], "L_f": feed[:, 0], "V_f": feed[:, 1],
           "z_feed": s("z.value"), "y_feed": s("mon.y_feed"), "u": s(u_signal),
           "y": s("plant.y"), "bubble_residual": s("mon.bubble_residual"),
           "inventory": s("mon.inventory")}
    if y_hat is not None:
        out["y_hat"] = s(y_hat)
    return out


def run_segments(loop, t_end, record_dt, cfg, ctx, x0=None, overrides=None):
    """simulate with the stiff solver in segments of ``segment`` s
    (:func:`~torchdnn.sim.segments.simulate_segments`: each continues from the last
    state; the schedules use absolute time). An infeasible operating point or a failed
    bubble point stops the run (status "diverged", with the message, which names the
    balance and the time); the segments before it are kept. The fixed-step simulator keys
    (``method``, ``dt``, ``compile``) do not apply: ``solver`` (scipy's stiff methods),
    ``rtol``, ``atol`` and ``record_dt`` take their place. ``cfg`` is schema-checked
    (:mod:`torchdnn.runner.schema`: ``solver`` one of LSODA, BDF, Radau; ``max_step``
    >= 0 s, 0 = no limit, from column-control's ``neuro_max_step``). No component of a
    column loop differentiates inside, so the right-hand sides run under
    ``torch.inference_mode`` (:data:`STIFF_OPTIONS`)."""
    seg = float(cfg.get("segment", t_end))
    max_step = float(cfg.get("max_step", 0.0))
    opts = STIFF_OPTIONS | ({"max_step": max_step} if max_step > 0 else {})
    solver = cfg.get("solver", "LSODA")
    return simulate_segments(loop, (0.0, t_end), record_dt, segment=seg,
                             stop=(InfeasibleOperation, BubblePointError), x0=x0,
                             overrides=overrides, method=solver.lower(), rtol=cfg["rtol"],
                             atol=cfg["atol"], progress=ctx.progress, dtype=ctx.dtype,
                             device=ctx.device, options=opts, convert=True)


def balance_metrics(a: dict, prefix: str = "") -> dict[str, float]:
    """Checks computable from the file alone: fractions, residual, inventory balance
    (trapezoidal integral of the product flows over the records)."""
    X = a["x_stage"]
    t = a["t"]
    flow = (a["L_f"][:, None] * a["z_feed"] + a["V_f"][:, None] * a["y_feed"]
            - a["D"][:, None] * X[:, 0] - a["B_flow"][:, None] * X[:, -1])
    integ = torch.cat([torch.zeros(1, 5, dtype=X.dtype),
                       torch.cumulative_trapezoid(flow, t, dim=0)])
    inv = a["inventory"]
    through = float(torch.trapezoid(a["L_f"] + a["V_f"], t))
    return {f"{prefix}fraction_sum_error": float((X.sum(-1) - 1).abs().max()),
            f"{prefix}fraction_min": float(X.min()), f"{prefix}fraction_max": float(X.max()),
            f"{prefix}bubble_residual_max": float(a["bubble_residual"].abs().max()),
            f"{prefix}inventory_balance_rel": float((inv - inv[0] - integ).abs().max())
            / max(through, 1e-300)}


def ramp(times, values, ramp):
    """Piecewise-constant schedule with its steps smoothed by sigmoids of ``ramp`` s."""
    return Piecewise(times, values, smooth=ramp)


COMMON = {"rtol": 1e-6, "atol": 1e-10, "ramp": 5.0, "record_dt": 50.0, "segment": 10000.0,
          "enthalpy": "equimolar", "vapour_feed": "same"}


#: One line with its unit for every config key of the column experiments.
COLUMN_KEY_HELP = {
    "rtol": "relative tolerance of the stiff scipy solver (-)",
    "atol": "absolute tolerance of the stiff scipy solver (mole fraction)",
    "ramp": "time constant of the sigmoid smoothing every input / feed step (s)",
    "record_dt": "spacing of the recorded samples; the stiff scipy solvers (solver, rtol, "
                 "atol) choose their own steps, so the column has no dt, method or compile "
                 "key (s)",
    "segment": "integrate in segments of this length; a failure keeps the ones before (s)",
    "enthalpy": "energy balance: equimolar (constant molar overflow, default), book (10.9 "
                "as printed: infeasible from a uniform start) or exact (-)",
    "vapour_feed": "vapour feed composition: same (as the liquid feed z) or equilibrium (-)",
    "solver": "scipy method of the open-loop start-up (BDF, LSODA, Radau) (-)",
    "pi_solver": "scipy method of the PI closed loop (-)",
    "neuro_solver": "scipy method of the neuro closed loop (Radau for the reachable "
                    "schedule) (-)",
    "neuro_max_step": "largest step of the neuro loop's solver, 0 = no limit (s)",
    "R_L": "reflux flow R_L (mol/s)",
    "R_V": "boil-up flow R_V (mol/s)",
    "L_f": "liquid feed flow (mol/s)",
    "V_f": "vapour feed flow (mol/s)",
    "t_settle": "open-loop run from the uniform start to the steady state (s)",
    "step_RL": "step added to R_L after t_settle (mol/s)",
    "step_RV": "step added to R_V after t_settle (mol/s)",
    "t_step": "length of each step-response run (s)",
    "learning_gain": "learning gain b of W1' = -B D sigma^T, W2' = -B D u^T, B = b I (1/s)",
    "A": "identifier matrix A = a I (1/s)",
    "regressor": "W2's regressor: u (book 10.20) or phi_u (phi(y_hat) u) (-)",
    "R_L0": "reflux of the open-loop start-up (mol/s)",
    "R_V0": "boil-up of the open-loop start-up (mol/s)",
    "Rc": "input weight Rc = rc I of the cost 10.23 (-)",
    "eta": "eta of 10.24: 10.25 uses R = Rc / (1 + 1/eta) (book 0.1: R^-1 = 11 Rc^-1; "
           "the reachable schedule's neuro loop then turns infeasible at 20000 s); 0 "
           "(default, ours): R = Rc (-)",
    "P_c": "P_c = p I of the controller 10.25 (-)",
    "ref_smooth": "time constant of the sigmoid between set points (s)",
    "t_ref1": "time at which the reference reaches the first set point (s)",
    "t_pre": "open-loop start-up before the closed loops (s)",
    "pi_Kp": "PI proportional gains (R_L from x11, R_V from x155) (mol/s per unit)",
    "pi_Ki": "PI integral gains (mol/s^2 per unit)",
    "pi_u_min": "PI input lower limits (R_L, R_V) (mol/s)",
    "pi_u_max": "PI input upper limits (R_L, R_V) (mol/s)",
    "neuro_u_min": "neuro input lower limits (R_L, R_V) (mol/s)",
    "neuro_u_max": "neuro input upper limits (R_L, R_V) (mol/s)",
    "methods": "controllers to run: pi, neuro (-)",
    "W2_init": "W2(0): step_gains (from the open-loop step gains, default), book (I) or "
               "matrix (W2_0) (-)",
    "step_gain": "open-loop step gains dy/du (rows x155, x11; columns R_L, R_V) used by "
                 "W2_init=step_gains (per mol/s)",
    "W2_0": "W2(0) for W2_init=matrix, 2 x 2 (-)",
    "set_points": "set points [x11*, x155*] switched at t_ref1, 8000 s, 20000 s (mole "
                  "fraction)",
    "set_points_mode": "given (set_points) or reachable (their nearest attainable points) (-)",
    "recovery_band": "band around the pre-step output for the feed-step recovery time "
                     "(mole fraction)",
}


def reconstruction() -> dict[str, str]:
    """Every choice not in the book (plant and controller), numbered, for ``config.json``."""
    return {**RECONSTRUCTION, **CONTROLLER_RECONSTRUCTION}


def column_from_config(cfg, u, feed) -> DistillationColumn:
    return DistillationColumn(u_nominal=u, feed_nominal=feed, enthalpy=cfg["enthalpy"],
                              vapour_feed=cfg["vapour_feed"])


def book_energy_failure(cfg, ctx, u, feed) -> float:
    """Time (s) at which the uniform start at ``u`` stops as infeasible with the book's
    energy balance 10.9 (NaN if it does not within 2000 s)."""
    col = DistillationColumn(u_nominal=u, feed_nominal=feed, enthalpy="book")
    loop = column_loop(col, {"u": Constant(list(u))}, {"plant.u": "u.value"},
                       feed=Constant(list(feed)), z=Constant(col.z_nominal))
    try:
        simulate(loop, (0.0, 2000.0), 100.0, method="lsoda", rtol=cfg["rtol"],
                 atol=cfg["atol"], progress=False, dtype=ctx.dtype, convert=True,
                 options=STIFF_OPTIONS)
    except InfeasibleOperation as err:
        return err.time
    return math.nan


__all__ = ["Y_NAMES", "column_loop", "column_arrays", "run_segments", "balance_metrics", "ramp",
           "COMMON", "COLUMN_KEY_HELP", "reconstruction", "column_from_config",
           "book_energy_failure"]
