"""The experiments' configuration schema (torchdnn.runner.schema): every
config is checked as a whole before any work, the messages name the key as typed."""

from __future__ import annotations

import pytest

from torchdnn.runner import load_all
from torchdnn.runner.base import EXPERIMENTS, experiment, format_config, run_experiment
from torchdnn.runner.schema import (
    COMMON_RULES,
    EXPERIMENT_CROSS,
    EXPERIMENT_RULES,
    ConfigError,
    Cross,
    Rule,
    check_config,
    problems,
    rules_for,
)

REGISTRY = load_all()
NAMES = sorted(n for n in REGISTRY if not n.startswith("_"))  # not the tests' toys
#: string keys that are paths (free text), not choices
PATH_KEYS = {"recipe", "resume"}


@pytest.mark.parametrize("name", NAMES)
def test_defaults_pass_the_schema(name):
    exp = REGISTRY[name]
    assert problems(name, exp.defaults, exp.defaults) == []


@pytest.mark.parametrize("name", NAMES)
def test_schema_names_only_keys_the_experiment_has(name):
    exp = REGISTRY[name]
    assert name in EXPERIMENT_RULES, f"{name}: no rule table in schema.EXPERIMENT_RULES"
    assert set(EXPERIMENT_RULES[name]) <= set(exp.defaults), \
        set(EXPERIMENT_RULES[name]) - set(exp.defaults)
    for cross in EXPERIMENT_CROSS.get(name, ()):
        assert set(cross.keys) <= set(exp.defaults), (cross.text, name)


@pytest.mark.parametrize("name", NAMES)
def test_every_text_key_has_choices_and_defaults_are_among_them(name):
    exp = REGISTRY[name]
    rules = rules_for(name, exp.defaults)
    for key, default in exp.defaults.items():
        rule = rules.get(key)
        if isinstance(default, str) and key not in PATH_KEYS:
            assert rule is not None and rule.allowed() is not None, (name, key)
        if rule is not None and rule.allowed() is not None:
            values = default if isinstance(default, list) else [default]
            assert all(v in rule.allowed() for v in values), (name, key)


def test_no_experiment_table_outside_the_registry():
    assert set(EXPERIMENT_RULES) <= set(NAMES) and set(EXPERIMENT_CROSS) <= set(NAMES)


# ------------------------------------------------------------------------ each rule kind
DEFAULTS = {"t_end": 10.0, "transient": 1.0, "dt": 0.01, "gain": 1.0, "mode": "a",
            "n": 3, "x0": [1.0, 2.0], "W": [[1.0, 0.0], [0.0, 1.0]], "tones": [1.0],
            "names": ["p"], "off": None, "flag": True}
RULES = {"gain": Rule(gt=0.0, le=5.0), "mode": Rule(choices=("a", "b")),
         "n": Rule(integer=True, ge=1, lt=10), "tones": Rule(free_shape=True, min_length=1),
         "names": Rule(choices=("p", "q"), unique=True, min_length=1),
         "off": Rule(nullable=True, type=float, ge=0.0)}


@pytest.fixture
def toy_schema(monkeypatch):
    monkeypatch.setitem(EXPERIMENT_RULES, "_toy", RULES)
    monkeypatch.setitem(EXPERIMENT_CROSS, "_toy", (
        Cross(("gain", "n"), lambda c: c["gain"] * c["n"] < 20, "gain * n < 20"),))


def _problems(**changes):
    return problems("_toy", DEFAULTS, {**DEFAULTS, **changes})


@pytest.mark.parametrize(("changes", "line"), [
    ({"gain": 0.0}, "gain: expected > 0, <= 5, got 0.0"),
    ({"gain": 5.5}, "gain: expected > 0, <= 5, got 5.5"),
    ({"n": 10}, "n: expected integer >= 1, < 10, got 10"),
    ({"n": 0}, "n: expected integer >= 1, < 10, got 0"),
    ({"mode": "c"}, "mode: expected one of a, b, got c"),
    ({"gain": float("nan")}, "gain: expected finite entries, got nan"),
    ({"x0": [1.0, float("inf")]}, "x0: expected finite entries, got [1.0, inf]"),
    ({"x0": [1.0, 2.0, 3.0]}, "x0: expected a list of shape 2 like the default"),
    ({"W": [[1.0, 0.0]]}, "W: expected a list of shape 2 x 2 like the default"),
    ({"tones": []}, "tones: expected at least 1 entry, got []"),
    ({"names": []}, "names: expected one of p, q, at least 1 entry"),
    ({"names": ["p", "p"]}, "names: expected one of p, q, at least 1 entry, no repeats, got "
                            "[p, p]"),
    ({"x0": [1.0, "a"]}, "x0: expected numbers, got [1.0, a]"),
    ({"names": ["p", "x"]}, "names: expected one of p, q"),
    ({"off": -1.0}, "off: expected >= 0, or null, got -1.0"),
    ({"off": "zero"}, "off: expected a number, >= 0, or null, got zero"),
    ({"transient": 10.0}, "transient, t_end: expected transient < t_end, got transient=10.0, "
                          "t_end=10.0"),
    ({"dt": 20.0}, "dt, t_end: expected dt <= t_end"),
    ({"dt": 0.3}, "t_end, dt: expected t_end a whole number of steps dt, got t_end=10.0, "
                  "dt=0.3"),
    ({"gain": 4.0, "n": 5}, "gain, n: expected gain * n < 20, got gain=4.0, n=5"),
])
def test_each_rule_kind_names_the_key_value_and_range(toy_schema, changes, line):
    found = _problems(**changes)
    assert len(found) == 1 and found[0].startswith(line), found


def test_allowed_values_pass(toy_schema):
    assert _problems(off=None) == [] and _problems(off=2.0) == []
    assert _problems(tones=[1.0, 2.0, 3.0], names=["q", "p"], n=9, gain=2.0) == []


def test_every_violation_is_listed_in_one_error(toy_schema):
    with pytest.raises(ConfigError) as err:
        check_config("_toy", DEFAULTS, {**DEFAULTS, "gain": -1.0, "mode": "z", "t_end": 0.5})
    lines = str(err.value).splitlines()
    assert lines[0] == "_toy: 3 invalid config values:"
    assert [ln.split(":")[0].strip() for ln in lines[1:]] == ["gain", "mode", "transient, t_end"]
    assert isinstance(err.value, ValueError)


def test_a_cross_rule_waits_for_its_keys_own_rules(toy_schema):
    # gain fails its own rule: the gain * n rule is not reported on top
    assert _problems(gain=10.0, n=5) == ["gain: expected > 0, <= 5, got 10.0"]


def test_common_rules_apply_by_key_name():
    @experiment("_toy-common", help="toy", defaults={"t_end": 1.0, "record_every": 2,
                                                     "method": "rk4", "noise": 0.1})
    def _toy(cfg, ctx):
        raise AssertionError("not run")

    try:
        d = EXPERIMENTS["_toy-common"].defaults
        assert problems("_toy-common", d, d) == []
        found = problems("_toy-common", d, {**d, "record_every": 0, "method": "rk5",
                                             "noise": -0.1})
        assert [f.split(":")[0] for f in found] == ["record_every", "method", "noise"]
        assert "rk4" in found[1] and "dopri5" in found[1]
    finally:
        EXPERIMENTS.pop("_toy-common")
    assert COMMON_RULES["t_end"].gt == 0.0


# ---------------------------------------------------------- hostile-input probes
@pytest.fixture
def no_work(monkeypatch):
    """Replace every experiment's function: a config that reaches it fails the test."""
    calls = []
    for name, exp in REGISTRY.items():
        monkeypatch.setattr(exp, "fn", lambda cfg, ctx, name=name: calls.append(name))
    return calls


@pytest.mark.parametrize(("name", "overrides", "message"), [
    # negative values used to mean "off"; off is 0 (noise, u_max) or a chosen method
    ("observer-estimation", ["noise=-0.05"], "noise: expected >= 0, got -0.05"),
    ("observer-tracking", ["u_max=-3"], "u_max: expected >= 0, got -3.0"),
    ("column-control", ["methods=[]"], "methods: expected one of pi, neuro, at least 1 entry"),
    # messages named another key (K1, solver)
    ("robot-neuro-control", ["K_law=0"], "K_law: expected > 0, got 0.0"),
    ("column-control", ["pi_solver=rk45"], "pi_solver: expected one of LSODA, BDF, Radau"),
    # anything but "van-der-pol" ran the matched plant
    ("observer-tracking", ["plant=van_der_pol"], "plant: expected one of matched, van-der-pol"),
    ("observer-tracking", ["plant=lorenz"], "plant: expected one of matched, van-der-pol"),
    # horizons shorter than the transient
    ("lorenz-tracking", ["t_end=0.5"], "transient, t_end: expected transient < t_end"),
    ("highgain-observer", ["t_end=0.5"], "transient, t_end: expected transient < t_end"),
    ("robot-neuro-control", ["transient_steps=3000"],
     "warmup_steps, transient_steps, end_steps: expected warmup_steps + transient_steps < "
     "end_steps"),
    ("pipeline", ["track_t_end=2"], "track_transient, track_t_end: expected"),
    # checked only after expensive work (or simulating, for the method)
    ("pipeline", ["model=mlpx"], "model: expected one of multilayer, dnn, got mlpx"),
    ("pipeline", ["lr=-1"], "lr: expected > 0, got -1.0"),
    ("pipeline", ["baselines=[foo]"], "baselines: expected one of linear, mlp"),
    ("highgain-observer", ["method=dopri5"], "method: expected one of euler, heun, rk4"),
    ("observer-estimation", ["L2=[0.0, .nan]"], "L2: expected finite entries, got [0.0, nan]"),
    ("column-control", ["methods=[pi, mpc]"], "methods: expected one of pi, neuro"),
    ("column-control", ["W2_0=[[1, 0]]"], "W2_0: expected a list of shape 2 x 2"),
    ("column-control", ["neuro_u_min=[40, 0.5]"], "neuro_u_min, neuro_u_max: expected "
                                                  "neuro_u_min < neuro_u_max entry by entry"),
    # null is not "the default" nor "off" (an empty `--set dt=` is refused when parsed)
    ("lorenz-identification", ["dt=null"], "dt: expected > 0 (not null), got null"),
    ("column-control", ["methods=null"], "methods: expected one of pi, neuro, at least 1 entry, "
                                     "no repeats (not null), got null"),
])
def test_bad_values_are_refused_before_any_work(no_work, tmp_path, name, overrides,
                                                  message):
    out = tmp_path / "run"
    with pytest.raises(ValueError) as err:
        run_experiment(name, out=out, overrides=overrides, progress=False)
    assert str(err.value) == f"{name}: {message}" or str(err.value).startswith(
        f"{name}: {message}"), str(err.value)
    assert "\n" not in str(err.value)  # one line
    assert no_work == [] and not out.exists()


def test_a_non_finite_output_matrix_is_named_C():
    from torchdnn.observers.dnn_observer import DNNObserver

    with pytest.raises(ValueError, match=r"^C: expected finite entries, got nan"):
        DNNObserver(2, [[float("nan"), 0.0]], A=[[-1.0, 1.0], [-1.0, -1.0]], input_mode="none")


def test_sweep_checks_every_variant_before_the_first_runs(no_work, tmp_path):
    from torchdnn.runner.sweep import run_sweep

    out = tmp_path / "sweep"
    with pytest.raises(ConfigError) as err:
        run_sweep("lorenz-tracking", ["t_end=2,0.5,0.8"], out=out)
    text = str(err.value)
    assert "variant 1 (t_end=0.5): transient, t_end: expected transient < t_end" in text
    assert "variant 2 (t_end=0.8)" in text and "variant 0" not in text
    assert no_work == [] and not out.exists()


def test_training_baselines_and_model_kind_checked_before_training():
    from torchdnn.training.settings import merge_config, validate_config

    with pytest.raises(ValueError, match=r"^eval.baselines: unknown baseline 'foo'"):
        validate_config(merge_config({"eval": {"baselines": ["linear", "foo"]}}))
    with pytest.raises(ValueError, match=r"^model.kind: expected one of dnn, multilayer"):
        validate_config(merge_config({"model": {"kind": "rnn"}}))
    validate_config(merge_config({}))  # the defaults pass


def test_show_config_shows_each_keys_range():
    text = format_config(REGISTRY["observer-tracking"])
    line = next(ln for ln in text.splitlines() if ln.startswith("plant = "))
    assert "[one of matched, van-der-pol]" in line and line.rstrip().endswith("(-)")
    line = next(ln for ln in text.splitlines() if ln.startswith("u_max = "))
    assert "[>= 0]" in line and "0: no constrained run" in line
