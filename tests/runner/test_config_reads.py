"""The run contract's configuration: RunContext.simulate passes the shared simulator keys,
and run_experiment records the keys a run never read (config.json ``unread_keys``) and
warns for a --set key without effect."""

import json
import re
import warnings

import pytest
import torch

from torchdnn.plants import Duffing
from torchdnn.runner import load_all
from torchdnn.runner.base import RunContext, run_experiment
from torchdnn.runner.config_reads import RecordedConfig, UnreadConfigWarning
from torchdnn.sim import ClosedLoop

#: short settings per experiment (the horizon and, where needed, what scales with it)
SHORT = {
    "arm-openloop": {"t_end": 0.2},
    "chua-identification": {"t_end": 1.5},
    "chua-tracking": {"t_end": 1.5},
    "column-control": {"t_end": 3000.0, "t_ref1": 500.0, "t_pre": 1000.0, "segment": 1500.0},
    "column-identification": {"t_end": 1500.0, "segment": 1000.0},
    "column-openloop": {"t_settle": 1000.0, "t_step": 400.0, "segment": 700.0},
    "delay-backstepping": {"t_end": 0.5, "transient": 0.2},
    "delay-backstepping-order3": {"t_end": 0.5, "transient": 0.2},
    "delay-backstepping-sweep": {"t_end": 0.5, "transient": 0.2},
    "delay-openloop": {"t_end": 0.5},
    "duffing-identification": {"t_end": 1.5},
    "duffing-tracking": {"t_end": 1.5},
    "gradient-identification": {"n_trajectories": 12, "max_epochs": 1, "mlp_epochs": 1,
                                "adapt_t_end": 1.0, "track_t_end": 1.0,
                                "track_transient": 0.5, "horizon": 2.0},
    "highgain-observer": {"t_end": 0.2, "transient": 0.1},
    "lorenz-identification": {"t_end": 1.5},
    "lorenz-regulation": {"t_end": 1.0, "t_switch": 0.4, "settle": 0.2},
    "lorenz-tracking": {"t_end": 1.5},
    "observer-estimation": {"t_end": 2.0, "transient": 1.0, "calibration": 2.0},
    "observer-tracking": {"t_end": 0.2, "transient": 0.1},
    "ozonation-estimation": {"t_end": 10.0},
    "ozonation-openloop": {"t_end": 5.0, "transient": 2.0},
    "pipeline": {"n_trajectories": 12, "max_epochs": 1, "mlp_epochs": 1, "adapt_t_end": 1.0,
                 "track_t_end": 1.0, "track_transient": 0.5, "horizon": 2.0},
    "ricalde-sweep": {"t_end": 1.0, "t_on": 0.3, "window": 0.5},
    "ricalde-tracking": {"t_end": 1.0, "t_on": 0.3, "window": 0.5},
    "robot-identification": {"t_end": 0.2, "transient": 0.1},
    "robot-neuro-control": {"warmup_steps": 48, "switch_steps": [80, 200, 280],
                            "end_steps": 300, "transient_steps": 25},
    "robot-pd-observer-rbf": {"t_end": 0.1, "transient": 0.05},
    "tracking-compensators": {"t_end": 0.3, "transient": 0.1},
}
#: keys read only under other settings: experiment -> {key: the override that reads it}
_RICCATI_LAW = {k: "law=riccati" for k in ("K1", "R", "Q")} | {"mu": "law=dead_zone",
                                                                 "d0": "law=dead_zone"}
_TRACKING = {"K1": "law=riccati", "riccati_Lambda_w": "riccati=differential_stable"}
CONDITIONAL = {
    "column-control": {"W2_0": "W2_init=matrix"},
    **{name: _TRACKING for name in ("lorenz-regulation", "lorenz-tracking", "duffing-tracking",
                                    "chua-tracking", "tracking-compensators")},
    **{f"{p}-identification": _RICCATI_LAW for p in ("lorenz", "duffing", "chua")},
    **{name: {"compile": "step=loop"} for name in ("delay-backstepping",
                                                   "delay-backstepping-sweep")},
    "ozonation-estimation": {k: "observer=book" for k in
                             ("q_source", "h", "t_on", "eta", "K0", "c_plus", "transient")},
}
#: the default suite's share (a few seconds each); the slow test runs every experiment
FAST = ("delay-openloop", "ozonation-estimation", "robot-neuro-control", "observer-tracking",
        "lorenz-identification")
#: experiments without the fixed-step simulator keys, and the key_help entry saying why
NO_SIMULATOR_KEYS = {"column-control": "record_dt", "column-identification": "record_dt",
                     "column-openloop": "record_dt", "pipeline": "adapt_dt",
                     "gradient-identification": "adapt_dt"}


def _unread(name, tmp_path, extra=()):
    overrides = [f"{k}={json.dumps(v)}" for k, v in SHORT[name].items()] + list(extra)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, out = run_experiment(name, out=tmp_path / "-".join((name, *extra)),
                                overrides=overrides,
                                progress=False)
    return json.loads((out / "config.json").read_text())["unread_keys"]


def test_recorded_config_records_reads_and_shares_them_with_its_copies():
    cfg = RecordedConfig({"a": 1, "b": 2, "c": 3, "d": 4})
    assert cfg["a"] == 1 and cfg.get("b") == 2 and "c" in cfg
    assert cfg.unread() == ["c", "d"]  # `in` is no read
    merged = cfg | {"e": 5}
    assert isinstance(merged, RecordedConfig) and merged["c"] == 3
    assert cfg.unread() == ["d"]  # the copy's reads count for the original
    flipped = {"d": 0} | cfg  # the config's values win, the record stays shared
    assert isinstance(flipped, RecordedConfig) and flipped.reads is cfg.reads
    plain = {**cfg}  # a plain copy records nothing
    assert type(plain) is dict and plain["d"] == 4 and cfg.unread() == ["d"]
    import copy
    import pickle

    clone = pickle.loads(pickle.dumps(cfg))  # no reads by pickling, and the record travels
    assert clone == cfg and clone.unread() == ["d"] and copy.deepcopy(cfg).unread() == ["d"]
    assert cfg.unread() == ["d"]
    list(cfg.copy().items())  # handing on everything reads everything
    assert cfg.unread() == []


def test_run_context_simulate_passes_the_shared_keys_and_takes_overrides():
    loop = ClosedLoop({"plant": Duffing()}, {})
    ctx = RunContext(out=None, progress=False)
    cfg = RecordedConfig({"t_end": 0.5, "dt": 0.01, "method": "euler", "compile": False,
                          "record_every": 5, "other": 1})
    tr = ctx.simulate(loop, cfg)
    assert tr.t.shape == (11,) and float(tr.t[-1]) == pytest.approx(0.5)
    assert cfg.unread() == ["other"]
    # euler by hand: the method key arrived
    x = loop.initial_state(1)
    for k in range(50):
        x = x + 0.01 * loop.evaluate(torch.tensor(k * 0.01, dtype=torch.float64), x)[0]
    torch.testing.assert_close(tr.final, x, rtol=1e-12, atol=1e-12)
    cfg2 = RecordedConfig({"t_end": 0.5, "dt": 0.01, "method": "euler"})
    tr2 = ctx.simulate(loop, cfg2, t_span=(0.0, 0.2), dt=0.05, method="rk4", compile=False)
    assert tr2.t.shape == (5,) and cfg2.unread() == ["t_end", "dt", "method"]


def test_every_experiment_accepts_the_simulator_keys_or_says_why_not():
    for name, exp in load_all().items():
        missing = [k for k in ("method", "dt", "compile") if k not in exp.defaults]
        if name in NO_SIMULATOR_KEYS:
            assert missing, name  # the exemption is still needed
            why = exp.describe(NO_SIMULATOR_KEYS[name])
            for key in missing:  # the reason names each missing key
                assert re.search(rf"\b{key}\b", why), (name, key, why)
        else:
            assert not missing, (name, missing)
            assert exp.defaults["compile"] == "trace", name  # simulate's default: unchanged


def test_a_set_key_without_effect_warns(tmp_path):
    # the fit observer never reads the book observer's gain eta
    with pytest.warns(UnreadConfigWarning, match="--set eta had no effect"):
        run_experiment("ozonation-estimation", out=tmp_path / "o", progress=False,
                       overrides=["t_end=10.0", "eta=0.01"])
    config = json.loads((tmp_path / "o" / "config.json").read_text())
    assert "eta" in config["unread_keys"] and "t_end" not in config["unread_keys"]


def test_the_cli_prints_the_library_warnings_on_one_line(tmp_path, capsys):
    import warnings

    from torchdnn.cli import main

    before = warnings.showwarning
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        assert main(["run", "ozonation-estimation", "--out", str(tmp_path / "o"), "--quiet",
                     "--set", "t_end=10.0", "--set", "eta=0.01"]) == 0
        assert warnings.showwarning is before  # restored after the command
    err = capsys.readouterr().err
    assert "torchdnn run: warning: --set eta had no effect" in err
    assert "UnreadConfigWarning" not in err and ".py:" not in err  # no file:line prefix


def _check_unread(name, tmp_path):
    unread = set(_unread(name, tmp_path))
    allowed = CONDITIONAL.get(name, {})
    assert set(allowed) <= set(load_all()[name].defaults), name  # the allow-list is current
    assert unread <= set(allowed), f"{name}: never read at defaults: {unread - set(allowed)}"


@pytest.mark.parametrize("name", FAST)
def test_experiments_read_every_key_at_defaults(name, tmp_path):
    _check_unread(name, tmp_path)


@pytest.mark.parametrize("name", ("ozonation-estimation", "lorenz-identification",
                                  "duffing-tracking"))
def test_conditional_keys_are_read_under_their_condition(name, tmp_path):
    for condition in sorted(set(CONDITIONAL[name].values())):
        keys = {k for k, c in CONDITIONAL[name].items() if c == condition}
        unread = _unread(name, tmp_path, [condition])
        assert not keys & set(unread), (condition, unread)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(set(SHORT) - set(FAST)))
def test_every_experiment_reads_every_key_at_defaults(name, tmp_path):
    assert set(SHORT) == set(load_all())
    _check_unread(name, tmp_path)
