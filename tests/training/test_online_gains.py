"""``fit --online riccati``: the learning gain chosen on the training runs so that on-line
learning never leaves the identifier worse than it starts (online_gains)."""

from __future__ import annotations

import json

import pytest

import torchdnn.training.fit as fit_mod
from tests.own_data_fixture import IMPORT_ARGS, write_fixture
from torchdnn.cli import main
from torchdnn.data.importer import import_records
from torchdnn.training import online_gains


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ric")
    csvs = write_fixture(root / "csv", n_runs=5, horizon=20.0)
    import_records(csvs, out=root / "ds", **IMPORT_ARGS)
    return root / "ds"


def test_riccati_gain_from_the_training_runs(dataset, tmp_path, capsys):
    """On the scipy two-tank runs the book's K1 = 20 passes the rule on the training
    runs; on the test run the replay is then better than the model without learning
    (measured RMS 0.08 against 2.06) and its error does not grow."""
    out = tmp_path / "fit"
    assert main(["fit", str(dataset), "--out", str(out), "--model", "linear", "--online",
                 "riccati", "--quiet"]) == 0
    assert "gain K1 = 20 chosen on the training runs" in capsys.readouterr().out
    on = json.loads((out / "online.json").read_text())
    sel = on["gain_selection"]
    assert sel["learning"] and sel["chosen_K1"] == 20.0
    assert on["rms_all"] < sel["reference_test"]["rms_all"]
    assert on["rms_last_bin"] <= on["rms_over_time"][0]["rms"]


def _fake(results):
    """online_identification replaced by a table K1 -> (rms_all, first, last) on train."""
    def replay(ds, law, out, cfg, *, split, gains, write):
        a, f, last = results.get(gains["K1"], (1.0, 1.0, 1.0))
        return {"status": "ok", "rms_all": a, "rms_last_bin": last,
                "rms_over_time": [{"rms": f}, {"rms": last}], "split": split}
    return replay


@pytest.mark.parametrize("table, chosen", [
    # K1 = 20 and 2 make the error grow; 0.2 is no worse than no learning: chosen
    ({20.0: (3.0, 0.2, 4.0), 2.0: (0.9, 0.1, 1.5), 0.2: (0.5, 0.8, 0.4)}, 0.2),
    # every gain worse than the model without learning (1.0): learning off
    ({20.0: (3.0, 0.2, 4.0), 2.0: (2.0, 0.2, 2.5), 0.2: (1.2, 1.0, 1.1),
      0.02: (1.01, 1.0, 1.0)}, online_gains.NO_LEARNING),
])
def test_gain_rule(monkeypatch, tmp_path, table, chosen):
    monkeypatch.setattr(fit_mod, "online_identification", _fake(table))
    res = online_gains.online_riccati(None, tmp_path, {})
    assert res["gain_selection"]["chosen_K1"] == chosen
    assert res["gain_selection"]["learning"] == (chosen != online_gains.NO_LEARNING)
    assert (tmp_path / "online.json").exists()
