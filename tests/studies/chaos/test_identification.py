"""Chaos identification experiments (book ch. 7, Exp. 1.1, 2.1, 3.1)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from torchdnn.runner import run_experiment
from torchdnn.sim import simulate
from torchdnn.studies.chaos.identification import lorenz_identification_loop


@pytest.mark.parametrize("name", ["lorenz-identification", "duffing-identification",
                                  "chua-identification"])
def test_sliding_mode_identification_below_0_2(name, tmp_path):
    """The book's claim: RMS identification error after 1 s below 0.2 with the
    sliding-mode law (shortened horizon: 3 s instead of 10 s)."""
    res, out = run_experiment(name, out=tmp_path, overrides={"t_end": 3.0}, progress=False)
    assert res.status == "ok"
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["rms_error_after_transient"] < 0.2
    assert metrics["max_error_after_transient"] < 0.5
    assert metrics["weight_max"] > metrics["weight_min"]
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["config"]["law"] == "sliding_mode"
    traj = np.load(out / "trajectory.npz")
    assert traj["x"].shape == traj["x_hat"].shape and traj["W1"].shape[0] == len(traj["t"])
    for fig in ("states", "error", "weights"):
        assert (out / f"{fig}.png").exists()


@pytest.mark.parametrize("law", ["riccati", "dead_zone"])
def test_gradient_laws_run_on_chua(law, tmp_path):
    res, _ = run_experiment("chua-identification", out=tmp_path,
                            overrides={"t_end": 2.0, "law": law}, progress=False)
    assert res.status == "ok"
    assert np.isfinite(res.metrics["rms_error_after_transient"])


def test_unknown_law_rejected(tmp_path):
    with pytest.raises(ValueError, match="law"):
        run_experiment("lorenz-identification", out=tmp_path, overrides={"law": "magic"},
                       progress=False)


def test_lorenz_identification_loop_keeps_its_riccati_default():
    loop = lorenz_identification_loop()
    assert type(loop.blocks["law"]).__name__ == "RiccatiLaw"
    tr = simulate(loop, (0.0, 0.2), 1e-3, record_every=10)
    assert tr.status == "ok" and tr["law.W1"].shape[-2:] == (3, 3)
