"""The rule tables of the experiments' config schema (:mod:`torchdnn.experiments.schema`):
the rules shared by key name, the cross-key rules, and each experiment's own."""

from __future__ import annotations

from typing import Any

from torchdnn.experiments.schema_rules import (
    Cross,
    Rule,
    choices_of,
    fixed_step_methods,
    integration_methods,
)

GT0, GE0 = Rule(gt=0.0), Rule(ge=0.0)
NEG = Rule(lt=0.0)  # a Hurwitz scalar a of A = a I
INT_GE0, INT_GE1 = Rule(integer=True, ge=0), Rule(integer=True, ge=1)
SOLVERS = ("LSODA", "BDF", "Radau")  # the scipy methods of the column experiments

#: rules by key name, for every experiment that has the key (unless it has its own)
COMMON_RULES: dict[str, Rule] = {
    "t_end": GT0, "dt": GT0, "transient": GE0, "record_every": INT_GE1, "record_dt": GT0,
    "method": Rule(choices=integration_methods),
    "compile": Rule(choices=(True, False, "trace", "auto")),
    "seed": INT_GE0, "dnn_seed": INT_GE0, "adapt_seed": INT_GE0,
    "noise": Rule(ge=0.0), "noise_hold": GT0, "noise_tf": GT0,
    "rtol": GT0, "atol": GE0, "segment": GT0, "ramp": GE0, "h": GT0, "tau": GT0,
    "K1": GT0, "K2": GT0, "K": GT0, "P": GT0, "R": GT0, "Q": GT0, "gain": GT0, "Lambda": GT0,
    "Lambda3": GT0, "Lambda4": GT0, "Lambda_d": GT0, "Lambda_f": GT0, "Lambda_xi2": GT0,
    "Q0": GT0, "delta": GT0, "width": GT0, "smooth": GE0, "gamma": GT0, "sigma": GT0,
    "d0": GT0, "eps": GT0, "umax": GT0, "boundary": GE0, "law_boundary": GE0,
    "boundary_layer": GE0, "mu": GE0, "learning_gain": GT0, "A": NEG, "t_on": GE0,
    "window": GT0, "Rc": GT0,
}

_LIMIT_PAIRS = (("pi_u_min", "pi_u_max"), ("neuro_u_min", "neuro_u_max"))

def whole_steps(horizon: float, dt: float) -> bool:
    """``horizon`` is a whole number of steps ``dt``, to simulate's tolerance (a step
    longer than the horizon is the ``dt <= t_end`` rule's to report)."""
    n = round(horizon / dt)
    return dt > horizon or abs(n * dt - horizon) <= 1e-9 * max(1.0, abs(horizon))


#: rules between keys, for every experiment that has all their keys
COMMON_CROSS: tuple[Cross, ...] = (
    Cross(("t_end", "dt"), lambda c: whole_steps(c["t_end"], c["dt"]),
          "t_end a whole number of steps dt"),
    Cross(("transient", "t_end"), lambda c: c["transient"] < c["t_end"], "transient < t_end"),
    Cross(("dt", "t_end"), lambda c: c["dt"] <= c["t_end"], "dt <= t_end"),
    Cross(("dt", "record_every", "t_end"), lambda c: c["dt"] * c["record_every"] <= c["t_end"],
          "dt * record_every <= t_end"),
    Cross(("record_dt", "t_end"), lambda c: c["record_dt"] <= c["t_end"], "record_dt <= t_end"),
    Cross(("dt", "record_dt"), lambda c: c["dt"] <= c["record_dt"], "dt <= record_dt"),
    Cross(("t_on", "t_end"), lambda c: c["t_on"] is None or c["t_on"] < c["t_end"],
          "t_on < t_end"),
    *(Cross((lo, hi), lambda c, lo=lo, hi=hi: all(a < b for a, b in zip(c[lo], c[hi], strict=True)),  # type: ignore[misc]  # a bool
            f"{lo} < {hi} entry by entry") for lo, hi in _LIMIT_PAIRS),
)

_BACKSTEPPING = {"eps0": Rule(gt=0.0, le=2.0), "c_z": GE0,  # c_z = 0: no dead zone
                 "integral_gain": Rule(nullable=True, type=float, gt=0.0),
                 "partials": Rule(choices=("analytic", "jvp")),
                 "ref_amplitude": Rule(free_shape=True, min_length=1),
                 "ref_omega": Rule(free_shape=True, min_length=1, gt=0.0),
                 "method": Rule(choices=fixed_step_methods)}  # delayed signals: fixed step
_BACKSTEPPING_CROSS = (
    Cross(("ref_amplitude", "ref_omega"),
          lambda c: len(c["ref_amplitude"]) == len(c["ref_omega"]),
          "ref_amplitude and ref_omega of the same length (one entry per tone)"),)
_COLUMN = {"enthalpy": Rule(choices=("equimolar", "book", "exact")),
           "vapour_feed": Rule(choices=("same", "equilibrium"))}
_IDENTIFICATION = {"law": Rule(choices=("sliding_mode", "riccati", "dead_zone"))}
_OBSERVER = {"A": Rule(), "h": GT0, "bandwidth": GE0, "dnn_k": INT_GE1,
             "dnn_V1_scale": GT0, "dnn_K1": GT0, "dnn_t_on": GE0}
_OZONATION_PRESETS = ("9.7.1", "9.7.2")
_PIPELINE = {
    "n_trajectories": INT_GE1, "horizon": GT0, "model": Rule(choices=("multilayer", "dnn")),
    "k": INT_GE1, "V_scale": GE0, "lr": GT0, "max_epochs": INT_GE1, "patience": INT_GE0,
    "scheduler": Rule(choices=("none", "cosine", "plateau")), "mlp_lr": GT0,
    "mlp_epochs": INT_GE1, "mlp_patience": INT_GE0,
    "mlp_scheduler": Rule(choices=("none", "cosine", "plateau")), "mlp_hidden": INT_GE1,
    "mlp_batch_size": INT_GE1, "mlp_depth": INT_GE1, "window": INT_GE1, "stride": INT_GE1,
    "batch_size": INT_GE1, "sigma_b": GT0, "mode": Rule(choices=("free-run", "series-parallel")),
    "precision": Rule(choices=choices_of("torchdnn.training.config", "PRECISIONS")),
    "accelerator": Rule(choices=choices_of("torchdnn.training.config", "ACCELERATORS")),
    # [] = no baselines: an explicit, visible choice (not a silent default)
    "baselines": Rule(choices=choices_of("torchdnn.training.config", "BASELINES"), unique=True),
    "adapt_t_end": GT0, "adapt_dt": GT0, "track_t_end": GT0, "track_dt": GT0,
    "track_transient": GE0, "track_radius": GT0, "track_x0": Rule(free_shape=True),
    "track_K1": GT0, "track_R": GT0, "track_Lambda": GT0, "track_Q": GT0,
    "track_pid_Kp": GE0, "track_pid_Ki": GE0, "resume": Rule(nullable=True, type=str),
    "recipe": Rule(type=str), "parallel_baselines": Rule(choices=(True, False)),
}
_PIPELINE_CROSS = (
    Cross(("adapt_t_end", "adapt_dt"), lambda c: whole_steps(c["adapt_t_end"], c["adapt_dt"]),
          "adapt_t_end a whole number of steps adapt_dt"),
    Cross(("track_t_end", "track_dt"), lambda c: whole_steps(c["track_t_end"], c["track_dt"]),
          "track_t_end a whole number of steps track_dt"),
    Cross(("adapt_dt", "adapt_t_end"), lambda c: c["adapt_dt"] <= c["adapt_t_end"],
          "adapt_dt <= adapt_t_end"),
    Cross(("track_dt", "track_t_end"), lambda c: c["track_dt"] <= c["track_t_end"],
          "track_dt <= track_t_end"),
    Cross(("track_transient", "track_t_end"),
          lambda c: c["track_transient"] < c["track_t_end"], "track_transient < track_t_end"),
)
_RICALDE = {"eps": GE0, "chi": Rule(gt=1.0), "phi": GT0, "w_b": GE0}
_ROBOT = {"kappa0_last": GE0, "viscous": GE0}
_TRACKING = {"law": Rule(choices=("sliding", "riccati")), "law_P": GT0,
             "riccati": Rule(choices=("algebraic", "differential", "differential_stable")),
             "riccati_Lambda_w": GT0}

#: each experiment's own rules (they take precedence over :data:`COMMON_RULES`)
EXPERIMENT_RULES: dict[str, dict[str, Rule]] = {
    "delay-backstepping": _BACKSTEPPING,
    "delay-backstepping-order3": _BACKSTEPPING,
    "delay-backstepping-sweep": {
        **_BACKSTEPPING, "sweep_gamma": Rule(free_shape=True, gt=0.0),
        "sweep_sigma": Rule(free_shape=True, gt=0.0),
        "sweep_eps0": Rule(free_shape=True, gt=0.0, le=2.0),
        "sweep_c_z": Rule(free_shape=True, gt=0.0)},
    "column-openloop": {**_COLUMN, "R_L": GT0, "R_V": GT0, "L_f": GT0, "V_f": GT0,
                        "t_settle": GT0, "t_step": GT0},
    "column-identification": {**_COLUMN, "regressor": Rule(choices=("u", "phi_u"))},
    "column-control": {
        **_COLUMN, "solver": Rule(choices=SOLVERS), "pi_solver": Rule(choices=SOLVERS),
        "neuro_solver": Rule(choices=SOLVERS), "neuro_max_step": GE0, "R_L0": GT0,
        "R_V0": GT0, "eta": GE0, "P_c": GT0, "ref_smooth": GT0, "t_ref1": GT0, "t_pre": GT0,
        "pi_Kp": GE0, "pi_Ki": GE0, "pi_u_min": GE0, "neuro_u_min": GE0,
        "methods": Rule(choices=("pi", "neuro"), min_length=1, unique=True),
        "W2_init": Rule(choices=("step_gains", "book", "matrix")),
        "set_points": Rule(gt=0.0, lt=1.0),
        "set_points_mode": Rule(choices=("given", "reachable")), "recovery_band": GT0},
    "lorenz-identification": _IDENTIFICATION,
    "duffing-identification": _IDENTIFICATION,
    "chua-identification": _IDENTIFICATION,
    "observer-estimation": {**_OBSERVER, "calibration": GT0, "bandwidth_factor": GT0,
                            "hg_K1": GT0, "hg_K2": GT0, "ekf_Q": GT0, "ekf_R": GT0,
                            "ekf_P0": GT0, "u_amplitude": Rule(free_shape=True, min_length=1),
                            "u_frequency": Rule(free_shape=True, min_length=1, gt=0.0)},
    "observer-tracking": {
        **_OBSERVER,
        # L2 = [] is the explicit "no delay term"; otherwise one gain per state
        "L2": Rule(free_shape=True, numeric=True),
        "plant": Rule(choices=("matched", "van-der-pol")),
        "W_nominal_scale": GE0, "u_max": GE0, "qp_iters": INT_GE1,
        "riccati": Rule(choices=("algebraic", "differential", "differential_stable", "all")),
        "observer": Rule(choices=("book", "both")), "bandwidth": GT0},
    "ozonation-estimation": {
        "preset": Rule(choices=_OZONATION_PRESETS),
        "observer": Rule(choices=("fit", "book", "oracle")),
        "q_source": Rule(choices=("qbar", "exact")), "c_plus": Rule(choices=("pinv", "transpose")),
        "t_on": Rule(nullable=True, type=float, ge=0.0), "eta": GT0, "K0": GE0,
        "fit_every": GT0, "resolution": GT0, "max_rel_std": GT0, "k": Rule(nullable=True)},
    "pipeline": _PIPELINE,
    "gradient-identification": _PIPELINE,
    "arm-openloop": {"friction": Rule(choices=("exact", "tanh", "none")),
                     "frequency": GE0},
    "ozonation-openloop": {"preset": Rule(choices=choices_of("torchdnn.plants.ozonation",
                                                             "PRESETS")),
                           "w_gas": Rule(nullable=True, type=float, gt=0.0)},
    "delay-openloop": {"tau1": GT0, "tau2": GT0, "tau_max": GT0},
    "ricalde-tracking": {**_RICALDE, "w_max": GT0,
                         "law_mode": Rule(choices=choices_of("torchdnn.laws.projection",
                                                             "MODES")),
                         "lam": GT0},
    "ricalde-sweep": {**_RICALDE, "phis": Rule(free_shape=True, gt=0.0),
                      "chis": Rule(free_shape=True, gt=1.0),
                      "umaxs": Rule(free_shape=True, gt=0.0)},
    "robot-pd-observer-rbf": {
        **_ROBOT, "method": Rule(choices=fixed_step_methods), "Kw": GT0, "Kv": GT0,
        "dead_zone": GE0, "d": Rule(gt=0.0, lt=1.0), "rbf_input": Rule(choices=("state", "error")),
        "ref_frequency": GT0, "dead_zone_rule": Rule(choices=("fixed", "remark-8.7")),
        "w_taylor": Rule(choices=choices_of("torchdnn.control.robot", "W_TAYLOR")), "l": GE0,
        "P21": Rule(choices=("lyapunov", "book"))},
    "highgain-observer": {
        "method": Rule(choices=fixed_step_methods),
        "eps": Rule(free_shape=True, min_length=1, gt=0.0),
        "feedback": Rule(choices=("measured", "observer")), "ref_frequency": GT0},
    "robot-identification": {"sliding_P": GT0, "sliding_tau": GT0, "sliding_boundary": GE0},
    "robot-neuro-control": {
        **_ROBOT, "step_time": GT0, "warmup_steps": INT_GE0,
        "switch_steps": Rule(free_shape=True, min_length=1, integer=True, gt=0),
        "end_steps": INT_GE1,
        "variable": Rule(choices=("composite", "position")), "Lambda_s": GT0, "K_law": GT0,
        "Kp_warmup": GE0, "Kd_warmup": GE0, "k_sliding": GE0, "Q": Rule(gt=0.0, le=0.5),
        "transient_steps": INT_GE0},
    "lorenz-regulation": {**_TRACKING, "settle": GE0, "t_switch": GT0},
    "lorenz-tracking": _TRACKING,
    "duffing-tracking": {**_TRACKING, "chain_c": GT0},
    "chua-tracking": _TRACKING,
    "tracking-compensators": {**_TRACKING, "k_sliding": GT0, "u_max": GT0},
}

#: each experiment's own rules between keys (besides :data:`COMMON_CROSS`)
EXPERIMENT_CROSS: dict[str, tuple[Cross, ...]] = {
    "delay-backstepping": _BACKSTEPPING_CROSS,
    "delay-backstepping-order3": _BACKSTEPPING_CROSS,
    "delay-backstepping-sweep": _BACKSTEPPING_CROSS,
    "column-openloop": (
        Cross(("record_dt", "t_settle"), lambda c: c["record_dt"] <= c["t_settle"],
              "record_dt <= t_settle"),
        Cross(("record_dt", "t_step"), lambda c: c["record_dt"] <= c["t_step"],
              "record_dt <= t_step")),
    "column-control": (
        Cross(("t_ref1", "t_end"), lambda c: c["t_ref1"] < c["t_end"], "t_ref1 < t_end"),
        Cross(("W2_init", "W2_0"), lambda c: c["W2_init"] != "matrix" or _is_2x2(c["W2_0"]),
              "W2_0 a 2 x 2 matrix when W2_init = matrix")),
    "observer-estimation": (
        Cross(("calibration", "t_end"), lambda c: c["calibration"] <= c["t_end"],
              "calibration <= t_end"),
        Cross(("u_amplitude", "u_frequency"),
              lambda c: len(c["u_amplitude"]) == len(c["u_frequency"]),
              "u_amplitude and u_frequency of the same length (one entry per sine)")),
    "observer-tracking": (
        Cross(("L2", "L1"), lambda c: len(c["L2"]) in (0, len(c["L1"])),
              "L2 = [] (no delay term) or as long as L1"),),
    "pipeline": _PIPELINE_CROSS,
    "gradient-identification": _PIPELINE_CROSS,
    "ozonation-estimation": (
        Cross(("h", "t_end"), lambda c: c["h"] < c["t_end"], "h < t_end"),),
    "ozonation-openloop": (
        Cross(("h", "t_end"), lambda c: c["h"] < c["t_end"], "h < t_end"),),
    "delay-openloop": (
        Cross(("tau1", "tau_max"), lambda c: c["tau1"] <= c["tau_max"], "tau1 <= tau_max"),
        Cross(("tau2", "tau_max"), lambda c: c["tau2"] <= c["tau_max"], "tau2 <= tau_max")),
    "ricalde-tracking": (
        Cross(("window", "t_end"), lambda c: c["window"] <= c["t_end"], "window <= t_end"),),
    "ricalde-sweep": (
        Cross(("window", "t_end"), lambda c: c["window"] <= c["t_end"], "window <= t_end"),
        Cross(("phis", "chis", "umaxs"), lambda c: bool(c["phis"] or c["chis"] or c["umaxs"]),
              "at least one swept value in phis, chis or umaxs")),
    "robot-neuro-control": (
        Cross(("warmup_steps", "transient_steps", "end_steps"),
              lambda c: c["warmup_steps"] + c["transient_steps"] < c["end_steps"],
              "warmup_steps + transient_steps < end_steps"),
        Cross(("switch_steps", "end_steps"),
              lambda c: all(s < c["end_steps"] for s in c["switch_steps"])
              and list(c["switch_steps"]) == sorted(set(c["switch_steps"])),
              "switch_steps increasing and < end_steps"),
        Cross(("dt", "step_time", "end_steps"),
              lambda c: c["dt"] <= c["step_time"] * c["end_steps"],
              "dt <= step_time * end_steps")),
    "lorenz-regulation": (
        Cross(("t_switch", "t_end"), lambda c: c["t_switch"] < c["t_end"], "t_switch < t_end"),
        Cross(("settle", "t_switch"), lambda c: c["settle"] < c["t_switch"],
              "settle < t_switch"),
        Cross(("settle", "t_switch", "t_end"),
              lambda c: c["settle"] < c["t_end"] - c["t_switch"], "settle < t_end - t_switch")),
}


def _is_2x2(v: Any) -> bool:
    return isinstance(v, list) and len(v) == 2 and all(isinstance(r, list) and len(r) == 2
                                                       for r in v)
