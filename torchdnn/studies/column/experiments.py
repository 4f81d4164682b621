"""Distillation column experiments (book ch. 10): open loop, DNN identification and neuro
control against a decentralised PI baseline.

Every run records, per recorded time, everything the balances need (see
:func:`column_arrays`): ``x_stage`` (T, 15, 5), ``T_stage`` (T, 15), ``L``, ``V``, ``M``
(T, 15), ``D``, ``B_flow`` (T,), the feed ``L_f``, ``V_f`` (T,), ``z_feed`` (T, 5) and the
feed vapour ``y_feed`` (T, 5), ``u`` (T, 2), ``y`` (T, 2) and ``y_hat`` where an identifier
runs. Integration: scipy's stiff solvers through :mod:`torchdnn.sim.stiff` (LSODA, and in
``column-control`` BDF for the start-up and the neuro loop, LSODA for the PI, Radau
recommended for tracking schedules, see the comment in :func:`column_control`): the column
is stiff (see :mod:`torchdnn.plants.distillation`); steps in the schedules are logistic
ramps of ``ramp`` s (book 10.21: steps approximated by sigmoids) so that the integrator
is not fed discontinuities.
"""

from __future__ import annotations

import torch

from torchdnn.laws.base import identifier_wiring
from torchdnn.plotting import compare_states, plot_signals
from torchdnn.runner.base import ExperimentResult, RunContext, experiment
from torchdnn.runner.schema_rules import Cross, Rule
from torchdnn.runner.schema_tables import GT0
from torchdnn.sim.signals import Constant
from torchdnn.studies.column.control import (
    ColumnLearningLaw,
    equilibrium_identifier,
)
from torchdnn.studies.column.run import (
    COLUMN_KEY_HELP,
    COLUMN_RULES,
    COMMON,
    Y_NAMES,
    balance_metrics,
    book_energy_failure,
    column_arrays,
    column_from_config,
    column_loop,
    ramp,
    reconstruction,
    run_segments,
)

# ---------------------------------------------------------------------------- open loop
OPENLOOP_RULES = {**COLUMN_RULES, "R_L": GT0, "R_V": GT0, "L_f": GT0, "V_f": GT0,
                  "t_settle": GT0, "t_step": GT0}
OPENLOOP_CROSS = (
    Cross(("record_dt", "t_settle"), lambda c: c["record_dt"] <= c["t_settle"],
          "record_dt <= t_settle"),
    Cross(("record_dt", "t_step"), lambda c: c["record_dt"] <= c["t_step"],
          "record_dt <= t_step"))
IDENTIFICATION_RULES = {**COLUMN_RULES, "regressor": Rule(choices=("u", "phi_u"))}


@experiment("column-openloop",
            rules=OPENLOOP_RULES, cross=OPENLOOP_CROSS,
            help="distillation column (book ch. 10): steady state from a uniform start, then "
                 "steps in R_L and R_V",
            # constant inputs: no step to smooth, so no "ramp" key
            defaults={**{k: v for k, v in COMMON.items() if k != "ramp"}, "rtol": 1e-7,
                      "R_L": 4.0, "R_V": 3.5, "L_f": 2.0, "V_f": 2.0,
                      "t_settle": 20000.0, "step_RL": 0.2, "step_RV": 0.2, "t_step": 4000.0},
            key_help=COLUMN_KEY_HELP)
def column_openloop(cfg: dict, ctx: RunContext) -> ExperimentResult:
    """A uniform start (every stage at the feed composition) at the nominal inputs for
    ``t_settle`` s, then three continuations of ``t_step`` s from that state: nominal,
    R_L + ``step_RL`` and R_V + ``step_RV`` (mol/s). The nominal continuation measures how
    steady the state is; the step runs give the directions of the responses."""
    col = column_from_config(cfg, (cfg["R_L"], cfg["R_V"]), (cfg["L_f"], cfg["V_f"]))
    feed = Constant([cfg["L_f"], cfg["V_f"]])
    u0 = [cfg["R_L"], cfg["R_V"]]

    def loop_for(u):
        return column_loop(col, {"u": Constant(u)}, {"plant.u": "u.value"}, feed=feed,
                           z=Constant(col.z_nominal))

    res, status, message = {}, "ok", ""
    tr, status, message = run_segments(loop_for(u0), cfg["t_settle"], cfg["record_dt"], cfg, ctx)
    if tr is not None:
        res["settle"] = column_arrays(tr, "u.value")
    if status == "ok":
        x_ss = tr.final
        runs = {"nominal": u0, "R_L step": [u0[0] + cfg["step_RL"], u0[1]],
                "R_V step": [u0[0], u0[1] + cfg["step_RV"]]}
        for name, u in runs.items():
            tr2, st, msg = run_segments(loop_for(u), cfg["t_step"], cfg["record_dt"], cfg, ctx,
                                x0=x_ss)
            if st != "ok":
                status, message = st, f"{name}: {msg}"
            if tr2 is None:
                break
            b = column_arrays(tr2, "u.value")
            b["t"] = b["t"] + cfg["t_settle"]
            res[name] = b
    metrics: dict[str, float] = {}
    if cfg["enthalpy"] != "book":
        metrics["book_energy_infeasible_at_s"] = book_energy_failure(
            cfg, ctx, (cfg["R_L"], cfg["R_V"]), (cfg["L_f"], cfg["V_f"]))
    figures = {}
    traj: dict[str, torch.Tensor] = {}
    if "settle" in res:
        a = res["settle"]
        traj = dict(a)
        metrics.update(balance_metrics(a))
        xs = a["x_stage"]
        metrics.update({"x11_settle": float(a["y"][-1, 1]), "x155_settle": float(a["y"][-1, 0]),
                        "D_settle": float(a["D"][-1]), "B_settle": float(a["B_flow"][-1]),
                        "top_light_minus_max_other": float(xs[-1, 0, 0] - xs[-1, 0, 1:].max()),
                        "bottom_heavy_minus_max_other":
                            float(xs[-1, -1, 4] - xs[-1, -1, :4].max()),
                        "T_top": float(a["T_stage"][-1, 0]),
                        "T_bottom": float(a["T_stage"][-1, -1])})
        figures["settle"] = compare_states(a["t"], {"column": a["y"]}, names=Y_NAMES,
                                           title="column outputs from a uniform start")
        figures["temperatures"] = plot_signals(a["t"], {"T_i [R]": a["T_stage"]}, ylabel="R",
                                               title="stage temperatures")
        figures["products"] = plot_signals(a["t"], {"D": a["D"], "B": a["B_flow"]},
                                           ylabel="mol/s", title="product flows")
    if "nominal" in res:
        n = res["nominal"]
        metrics["steady_change_y_over_t_step"] = float((n["y"][-1] - n["y"][0]).abs().max())
        metrics["steady_change_x_over_t_step"] = float(
            (n["x_stage"][-1] - n["x_stage"][0]).abs().max())
        for name, key in (("R_L step", "RL"), ("R_V step", "RV")):
            if name in res:
                b = res[name]
                k = min(len(b["t"]), len(n["t"])) - 1
                metrics[f"{key}_step_dx11"] = float(b["y"][k, 1] - n["y"][k, 1])
                metrics[f"{key}_step_dx155"] = float(b["y"][k, 0] - n["y"][k, 0])
                traj[f"{key}_step_y"] = b["y"]
                traj[f"{key}_step_u"] = b["u"]
                traj[f"{key}_step_x_stage"] = b["x_stage"]
        traj["step_t"] = n["t"]
        k = min(len(v["t"]) for key, v in res.items() if key != "settle")
        figures["steps"] = compare_states(n["t"][:k], {key: v["y"][:k] for key, v in res.items()
                                                       if key != "settle"},
                                          names=Y_NAMES, title="step responses")
    return ExperimentResult(trajectory=traj, metrics=metrics, figures=figures, status=status,
                            message=message, notes={**col.notes(),
                                                    "integrator": "scipy LSODA "
                                                                  "(torchdnn.sim.stiff), "
                                                                  "rtol/atol of the config"})


# ---------------------------------------------------------------------------- identification
@experiment("column-identification",
            rules=IDENTIFICATION_RULES,
            help="DNN identification of the column outputs (book 10.14, Figs. 10.5-10.7)",
            defaults={**COMMON, "t_end": 10000.0, "learning_gain": 0.05, "A": -2.8,
                      "regressor": "u"},
            key_help=COLUMN_KEY_HELP)
def column_identification(cfg: dict, ctx: RunContext) -> ExperimentResult:
    """R_L 5.0 -> 3.5 at 2800 s, R_V 4.5 -> 2.5 at 5100 s, L_f = V_f 1.5 -> 2.0 at 7800 s
    (book 10.4), from a uniform start at the feed composition."""
    col = column_from_config(cfg, (5.0, 4.5), (1.5, 1.5))
    y0 = col.measure(col.x0[None])[0]
    ident = equilibrium_identifier(y0, (5.0, 4.5), A=cfg["A"])
    law = ColumnLearningLaw(ident, gain=cfg["learning_gain"], regressor=cfg["regressor"])
    u = ramp([0.0, 2800.0, 5100.0], [[5.0, 4.5], [3.5, 4.5], [3.5, 2.5]], cfg["ramp"])
    feed = ramp([0.0, 7800.0], [[1.5, 1.5], [2.0, 2.0]], cfg["ramp"])
    loop = column_loop(col, {"u": u, "dnn": ident, "law": law},
                       {"plant.u": "u.value"} | identifier_wiring(
                           ident.weight_names, x="plant.y", u="u.value"),
                       feed=feed, z=Constant(col.z_nominal))
    tr, status, message = run_segments(loop, cfg["t_end"], cfg["record_dt"], cfg, ctx)
    if tr is None:
        return ExperimentResult({}, {}, status=status, message=message, notes=col.notes())
    a = column_arrays(tr, "u.value", "dnn.x_hat")
    a["W1"], a["W2"] = tr["law.W1"][:, 0], tr["law.W2"][:, 0]
    e = a["y_hat"] - a["y"]
    late = a["t"] >= 0.1 * cfg["t_end"]
    metrics = {**balance_metrics(a),
               "rms_error_x155": float(e[late, 0].pow(2).mean().sqrt()),
               "rms_error_x11": float(e[late, 1].pow(2).mean().sqrt()),
               "max_error_after_10pct": float(e[late].abs().max()),
               "W1_max_abs": float(a["W1"].abs().max())}
    figures = {
        "identification": compare_states(a["t"], {"column": a["y"], "DNN": a["y_hat"]},
                                         names=Y_NAMES, title="identification (book 10.5-10.6)"),
        "W1": plot_signals(a["t"], {"W1": a["W1"].reshape(len(a["t"]), -1)},
                           title="W1 (book Fig. 10.7)", ylabel="-"),
        "inputs": plot_signals(a["t"], {"u": a["u"], "feed": torch.stack([a["L_f"], a["V_f"]], -1)},
                               ylabel="mol/s", title="R_L, R_V and feed"),
    }
    return ExperimentResult(a, metrics, figures, status=status, message=message,
                            notes={**col.notes(), "reconstruction": reconstruction(),
                                   "identifier": "10.14, A = -2.8 I (P = 0.84 I "
                                   "from 10.19 with R = I, Q = 4 I), sigma = phi = 2/(1+e^-2y)"
                                   " - 0.5, W1(0) = 0, W2(0) = I",
                                   "law": f"W1' = -B D sigma^T, W2' = -B D u^T (10.3), "
                                          f"B = {cfg['learning_gain']} I"})

