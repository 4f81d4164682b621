"""The rule tables of the experiments' config schema (:mod:`torchdnn.runner.schema`):
the rules shared by key name and the shared cross-key rules, the rule shorthands the
experiments use (``GT0``...), and the registries of each experiment's own rules, which
every experiment declares beside itself (``experiment(..., rules=..., cross=...)``)."""

from __future__ import annotations

from torchdnn.runner.schema_rules import (
    Cross,
    Rule,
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

LIMIT_PAIRS = (("pi_u_min", "pi_u_max"), ("neuro_u_min", "neuro_u_max"))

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
            f"{lo} < {hi} entry by entry") for lo, hi in LIMIT_PAIRS),
)

#: each experiment's own rules (they take precedence over :data:`COMMON_RULES`), filled
#: by :func:`~torchdnn.runner.base.experiment` from the ``rules`` beside each experiment
EXPERIMENT_RULES: dict[str, dict[str, Rule]] = {}

#: each experiment's own rules between keys (besides :data:`COMMON_CROSS`), filled by
#: :func:`~torchdnn.runner.base.experiment` from its ``cross``
EXPERIMENT_CROSS: dict[str, tuple[Cross, ...]] = {}
