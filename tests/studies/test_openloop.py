"""The open-loop experiments of the arm, the ozonation reactor and the delay example."""

import json

import numpy as np

from torchdnn.runner import run_experiment


def _files(out):
    names = {p.name for p in out.iterdir()}
    assert {"trajectory.npz", "metrics.json", "config.json"} <= names
    return names, json.loads((out / "metrics.json").read_text()), \
        json.loads((out / "config.json").read_text())


def test_arm_openloop(tmp_path):
    res, out = run_experiment("arm-openloop", out=tmp_path, overrides={"t_end": 3.0},
                              progress=False)
    names, m, cfg = _files(out)
    assert {"states.png", "torque.png", "energy.png"} <= names
    assert res.status == "ok" and cfg["status"] == "ok"
    z = np.load(out / "trajectory.npz")
    assert z["x"].shape[1:] == (4,) and z["u"].shape[1:] == (2,)
    assert np.isfinite(z["x"]).all()
    assert m["rms_torque"] > 1.0 and m["rms_friction"] > 0.1 and m["max_speed"] > 0.5
    assert m["q1_min"] < -1.0  # the arm falls from the horizontal under gravity


def test_ozonation_openloop(tmp_path):
    res, out = run_experiment("ozonation-openloop", out=tmp_path,
                              overrides={"t_end": 60.0}, progress=False)
    names, m, cfg = _files(out)
    assert {"concentrations.png", "c_gas.png", "Q.png", "y.png"} <= names
    assert m["c_gas_min"] > 0
    assert m["c_max_increase"] < 0  # every c_i strictly decreasing
    assert m["balance_rel_residual"] < 1e-12
    assert m["Qbar_rel_max_error"] < 0.05 and m["y_rel_max_error"] < 5e-3
    assert cfg["notes"]["parameters"]["w_gas"] == 3.7e-3
    assert "w_gas" in cfg["notes"]


def test_delay_openloop_ok_and_reference(tmp_path):
    res, out = run_experiment("delay-openloop", out=tmp_path, progress=False)
    _, m, cfg = _files(out)
    assert res.status == "ok"
    assert m["t_reached"] == 3.0
    assert m["reference_max_error"] < 1e-6


def test_delay_openloop_longer_horizon_diverges(tmp_path):
    res, out = run_experiment("delay-openloop", out=tmp_path, overrides={"t_end": 5.0},
                              progress=False)
    _, m, cfg = _files(out)
    assert res.status == "diverged" and cfg["status"] == "diverged"
    assert "diverged at t = 4." in cfg["message"]
    assert 4.0 < m["divergence_time"] < 4.3
    assert np.load(out / "trajectory.npz")["t"][-1] > 4.0
