"""The full default-budget fit on the two input-output fixtures (slow: ~2 min each on
2 cores): the DNN's free-run RMS on the validation record at most half the linear
model's of the same order, and below the MLP's. Training stops on wall time, so a
heavily loaded machine trains fewer steps; measured at load 5-6.5 on 2 cores: dnn /
linear 0.39 (tanks) and 0.32 (oscillator), the MLP's RMS 1.4x and 2.0x the DNN's."""

from __future__ import annotations

import json

import pytest

from tests import io_fixtures as fx
from torchdnn.cli import main  # noqa: E402


def _argv(d: dict) -> list[str]:
    return ["--time", d["time"], "--inputs", d["inputs"], "--outputs", d["outputs"],
            "--order", str(d["order"])]


@pytest.mark.slow
@pytest.mark.parametrize("fixture", ["tanks", "oscillator"])
def test_dnn_beats_linear_by_half_and_mlp(fixture, tmp_path, capsys):
    write, args = ((fx.write_tanks, fx.TANK_IMPORT) if fixture == "tanks"
                   else (fx.write_oscillator, fx.OSC_IMPORT))
    est, val = write(tmp_path / fixture)
    assert main(["dataset", "import", str(est), "--test", str(val), *_argv(args), "--out",
                 str(tmp_path / "ds")]) == 0
    assert main(["fit", str(tmp_path / "ds"), "--out", str(tmp_path / "fit"),
                 "--quiet"]) == 0, capsys.readouterr().err
    met = json.loads((tmp_path / "fit" / "metrics.json").read_text())
    assert met["scored_split"] == "test"  # the validation record, given with --test
    assert met["rms_dnn"] <= 0.5 * met["rms_linear"]
    assert met["rms_dnn"] < met["rms_mlp"]
    assert met["seconds"] <= 115
