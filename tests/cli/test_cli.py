"""Run contract: `torchdnn list`, `torchdnn run`, --set validation, written files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from torchdnn.cli import main
from torchdnn.io import atomic_write_json
from torchdnn.runner import load_all


def test_list_prints_every_experiment(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name in load_all():
        assert name in out
    assert "lorenz-identification" in out


def test_run_writes_contract_files(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["run", "lorenz-identification", "--out", str(out), "--quiet",
                 "--set", "t_end=2.0", "--set", "law=riccati"])
    assert code == 0
    for f in ("trajectory.npz", "metrics.json", "config.json"):
        assert (out / f).is_file()
    assert list(out.glob("*.png")) and list((out / "tb").glob("events.out.tfevents*"))
    traj = np.load(out / "trajectory.npz")
    T = traj["t"].shape[0]
    assert traj["x"].shape == (T, 3) and traj["u"].shape == (T, 3)
    assert traj["x_hat"].shape == (T, 3) and traj["W1"].shape == (T, 3, 3)
    metrics = json.loads((out / "metrics.json").read_text())
    assert all(isinstance(v, float) for v in metrics.values())
    config = json.loads((out / "config.json").read_text())
    assert config["config"]["t_end"] == 2.0 and config["config"]["law"] == "riccati"
    assert config["seed"] == 0 and config["dtype"] == "float64" and config["notes"]
    assert "wrote" in capsys.readouterr().out


def test_run_float32(tmp_path):
    assert main(["run", "lorenz-identification", "--out", str(tmp_path), "--quiet",
                 "--dtype", "float32", "--set", "t_end=1.5"]) == 0
    assert np.load(tmp_path / "trajectory.npz")["x"].dtype == np.float32


@pytest.mark.parametrize(("item", "message"), [
    ("nokey=1", "unknown key"), ("t_end=abc", "expected float"), ("t_end", "key=value"),
])
def test_bad_set_lists_valid_keys(item, message, capsys, tmp_path):
    assert main(["run", "lorenz-identification", "--out", str(tmp_path), "--set", item]) == 2
    err = capsys.readouterr().err
    assert message in err and "valid keys" in err and "t_end=" in err


def test_unknown_experiment(capsys):
    assert main(["run", "no-such-thing"]) == 2
    assert "known" in capsys.readouterr().err


def test_atomic_json_leaves_no_temporary(tmp_path):
    atomic_write_json(tmp_path / "a.json", {"x": 1.0})
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": 1.0}
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]
