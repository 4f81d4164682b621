"""The typed configuration schema of the experiments, checked as a whole before any work.

An experiment's configuration is its flat dict of defaults (``experiment(defaults=...)``)
with the ``--set`` overrides applied. The **types** come from the defaults (a float key
takes an int too; :func:`~torchdnn.experiments.base.parse_overrides` enforces them while
parsing). On top of the types, :func:`check_config` applies

* the generic rules every key gets: every float, and every number in a list, is finite;
  a list of numbers keeps the shape of its default (e.g. ``x0`` of a 3-state plant stays
  3 long) unless its :class:`Rule` says ``free_shape``;
* the :class:`Rule` of the key: ranges (``gt``/``ge``/``lt``/``le``, applied to every
  number of a list), ``choices`` (of a value or of every entry of a list), ``integer``,
  shortest list lengths, ``unique`` entries, ``nullable`` (``null`` allowed: an explicit "use the
  preset's" or "off"). A key's rule is the experiment's own (:data:`EXPERIMENT_RULES`)
  else the one of its name shared by every experiment (:data:`COMMON_RULES`);
* cross-key rules (:class:`Cross`, e.g. ``transient < t_end``): the shared ones
  (:data:`COMMON_CROSS`) for every experiment that has all their keys, and the
  experiment's own (:data:`EXPERIMENT_CROSS`).

No value silently means "off": where a key has an "off", it is one explicit value named
in the key's description (``0`` for ``noise``, ``u_max``, ``eta``, ``mu``...; ``null`` for
``integral_gain``, ``t_on``...; ``[]`` for the pipeline's ``baselines`` and
observer-tracking's ``L2``); a negative number, or an empty list where nothing would be
left to run (``methods``, ``eps``), is refused.

Every violation is collected; one :class:`ConfigError` (a ``ValueError``) lists them,
one line each, ``KEY: expected RANGE, got VALUE``, with the key as the user types it.
"""

from __future__ import annotations

import functools
import importlib
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any


class ConfigError(ValueError):
    """The configuration of experiment ``name`` breaks the schema; ``problems``: one line
    per violation (``KEY: expected ..., got ...``)."""

    def __init__(self, name: str, problems: Sequence[str]):
        self.name, self.problems = name, list(problems)
        if len(self.problems) == 1:
            text = f"{name}: {self.problems[0]}"
        else:
            text = f"{name}: {len(self.problems)} invalid config values:\n" + \
                "\n".join(f"  {p}" for p in self.problems)
        super().__init__(text)


@functools.cache
def fixed_step_methods() -> tuple[str, ...]:
    """The fixed-step methods of :func:`~torchdnn.sim.simulate` (its Butcher tableaux)."""
    from torchdnn.sim.simulate import TABLEAUX

    return tuple(TABLEAUX)


@functools.cache
def integration_methods() -> tuple[str, ...]:
    """Every non-stiff method ``simulate`` takes from an experiment: the fixed-step ones,
    then torchdiffeq's (but ``scipy_solver``, which needs solver options no experiment
    passes)."""
    from torchdiffeq._impl.odeint import SOLVERS

    return (*fixed_step_methods(),
            *sorted(set(SOLVERS) - set(fixed_step_methods()) - {"scipy_solver"}))


def choices_of(module: str, name: str) -> Callable[[], tuple]:
    """The choices a component defines (``module.name``: a tuple, or a dict's keys),
    imported when first needed, so that the schema and the component cannot drift."""

    @functools.cache
    def get() -> tuple:
        return tuple(getattr(importlib.import_module(module), name))

    return get


@dataclass(frozen=True)
class Rule:
    """What one key accepts beyond its default's type (module docstring).

    ``gt``/``ge``/``lt``/``le``: bounds of the value, or of every number of a list;
    ``choices``: allowed values (of every entry of a list), or a function giving them;
    ``integer``: whole numbers; ``min_length``: shortest list; ``free_shape``: a
    list of numbers may differ from its default's shape; ``unique``: no repeated entries;
    ``nullable``: ``null`` is allowed (and ``type``: what else, for a ``None`` default);
    ``finite``: numbers must be finite (default True); ``numeric``: a list of numbers
    (implied when the default is one)."""

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    choices: tuple | Callable[[], tuple] | None = None
    integer: bool = False
    min_length: int = 0
    free_shape: bool = False
    unique: bool = False
    nullable: bool = False
    type: type | None = None
    finite: bool = True
    numeric: bool = False

    def allowed(self) -> tuple | None:
        return self.choices() if callable(self.choices) else self.choices

    def describe(self) -> str:
        """The range in words, e.g. ``"> 0"``, ``"one of a, b"``, ``"integer >= 1"``."""
        parts = []
        bounds = [f"{op} {v:g}" for op, v in ((">", self.gt), (">=", self.ge), ("<", self.lt),
                                               ("<=", self.le)) if v is not None]
        if bounds:
            parts.append(("integer " if self.integer else "") + ", ".join(bounds))
        elif self.integer:
            parts.append("integer")
        allowed = self.allowed()
        if allowed is not None:
            parts.append("one of " + ", ".join(_text(c) for c in allowed))
        if self.min_length:
            parts.append(f"at least {self.min_length} entr{'y' if self.min_length == 1 else 'ies'}")
        if self.unique:
            parts.append("no repeats")
        if self.nullable:
            parts.append("or null")
        return ", ".join(parts)


@dataclass(frozen=True)
class Cross:
    """A rule between keys: ``test(cfg)`` must hold; ``text`` says it (``"transient <
    t_end"``). Checked when the experiment has every key of ``keys`` and each of them
    passed its own rule."""

    keys: tuple[str, ...]
    test: Callable[[Mapping[str, Any]], bool]
    text: str


def _text(v: Any) -> str:
    """``v`` as the user types it: YAML-like, ``inf``/``nan`` for non-finite numbers."""
    if isinstance(v, str):
        return v
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_text(x) for x in v) + "]"
    if isinstance(v, float):
        return repr(v)
    return json.dumps(v)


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
    *(Cross((lo, hi), lambda c, lo=lo, hi=hi: all(a < b for a, b in zip(c[lo], c[hi], strict=True)),
            f"{lo} < {hi} entry by entry") for lo, hi in _LIMIT_PAIRS),
)

_BACKSTEPPING = {"eps0": Rule(gt=0.0, le=2.0), "c_z": GE0,  # c_z = 0: no dead zone
                 "integral_gain": Rule(nullable=True, type=float, gt=0.0),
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
    "recipe": Rule(type=str),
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


def rules_for(name: str, defaults: Mapping[str, Any]) -> dict[str, Rule]:
    """The rule of every key of experiment ``name`` that has one."""
    own = EXPERIMENT_RULES.get(name, {})
    return {k: own[k] if k in own else COMMON_RULES[k] for k in defaults
            if k in own or k in COMMON_RULES}


def cross_rules_for(name: str, defaults: Mapping[str, Any]) -> list[Cross]:
    """The cross-key rules that apply to experiment ``name`` (all their keys present)."""
    return [c for c in (*COMMON_CROSS, *EXPERIMENT_CROSS.get(name, ()))
            if all(k in defaults for k in c.keys)]


def describe(name: str, defaults: Mapping[str, Any], key: str) -> str:
    """The accepted range of ``key`` in words (``--show-config``); ``""`` if only its type."""
    rule = rules_for(name, defaults).get(key)
    return rule.describe() if rule is not None else ""


def _numbers(v: Any) -> list[float]:
    """Every int/float (not bool) in ``v``, nested lists flattened."""
    if isinstance(v, bool):
        return []
    if isinstance(v, (int, float)):
        return [v]
    if isinstance(v, (list, tuple)):
        return [x for item in v for x in _numbers(item)]
    return []


def _shape(v: Any) -> tuple | None:
    """Shape of a rectangular nested list (``()`` for a scalar), None if ragged."""
    if not isinstance(v, (list, tuple)):
        return ()
    shapes = {_shape(item) for item in v}
    if len(shapes) > 1 or None in shapes:
        return None
    return (len(v), *(shapes.pop() if shapes else ()))


def _is_numeric_list(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and len(_numbers(v)) == sum(
        1 for _ in _leaves(v))


def _leaves(v: Any):
    if isinstance(v, (list, tuple)):
        for item in v:
            yield from _leaves(item)
    else:
        yield v


def _range_ok(rule: Rule, x: float) -> bool:
    return not ((rule.gt is not None and not x > rule.gt)
                or (rule.ge is not None and not x >= rule.ge)
                or (rule.lt is not None and not x < rule.lt)
                or (rule.le is not None and not x <= rule.le))


def _check_key(key: str, value: Any, default: Any, rule: Rule | None) -> str | None:
    """The violation of ``key`` (one line) or None."""
    rule = rule or Rule()
    accepted = rule.describe()

    def expected(what: str = "") -> str:
        what = ", ".join(w for w in (what, accepted) if w) or "a value"
        return f"{key}: expected {what}, got {_text(value)}"

    if value is None:
        if rule.nullable or (default is None and rule.type is None):
            return None
        kind = "a list" if isinstance(default, list) else f"a {type(default).__name__}"
        return f"{key}: expected {accepted or kind} (not null), got null"
    kind = rule.type
    if kind is not None and not (isinstance(value, kind) or (
            kind is float and isinstance(value, int) and not isinstance(value, bool))):
        return expected({float: "a number", str: "a string"}.get(kind, kind.__name__))
    nums = _numbers(value)
    if rule.finite and any(isinstance(x, float) and not math.isfinite(x) for x in nums):
        return f"{key}: expected finite entries, got {_text(value)}"
    if isinstance(value, list):
        if (rule.numeric or _is_numeric_list(default)) and len(nums) != len(list(_leaves(value))):
            return expected("numbers")
        if len(value) < rule.min_length:
            return expected()
        if not rule.free_shape and _is_numeric_list(default) and _shape(value) != _shape(default):
            shape = " x ".join(map(str, _shape(default)))
            return expected(f"a list of shape {shape} like the default {_text(default)}")
        if rule.unique and len({_text(v) for v in value}) != len(value):
            return expected()
    allowed = rule.allowed()
    if allowed is not None:
        items = value if isinstance(value, list) else [value]
        # bools are compared as bools (True == 1 in Python)
        if any(not any(v == c and isinstance(v, bool) == isinstance(c, bool) for c in allowed)
               for v in items):
            return expected()
    if rule.integer and any(float(x) != int(x) for x in nums):
        return expected()
    if any(not _range_ok(rule, x) for x in nums):
        return expected()
    return None


def problems(name: str, defaults: Mapping[str, Any], cfg: Mapping[str, Any]) -> list[str]:
    """Every violation of the schema by ``cfg`` (experiment ``name`` with ``defaults``),
    one line each; empty when it is valid."""
    rules = rules_for(name, defaults)
    out, bad = [], set()
    for key, default in defaults.items():
        msg = _check_key(key, cfg.get(key, default), default, rules.get(key))
        if msg is not None:
            out.append(msg)
            bad.add(key)
    for cross in cross_rules_for(name, defaults):
        if bad.intersection(cross.keys):
            continue
        try:
            ok = bool(cross.test(cfg))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            values = ", ".join(f"{k}={_text(cfg[k])}" for k in cross.keys)
            out.append(f"{', '.join(cross.keys)}: expected {cross.text}, got {values}")
    return out


def check_config(name: str, defaults: Mapping[str, Any], cfg: Mapping[str, Any]) -> None:
    """Raise one :class:`ConfigError` listing every violation of the schema by ``cfg``."""
    found = problems(name, defaults, cfg)
    if found:
        raise ConfigError(name, found)
