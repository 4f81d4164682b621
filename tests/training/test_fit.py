"""`torchdnn fit` on imported records of a plant the library does not know (two tanks
integrated by scipy), `torchdnn.load_model` in a tracking loop, on-line replay."""

from __future__ import annotations

import json
import math
import time

import pytest
import torch

import torchdnn
from tests.own_data_fixture import IMPORT_ARGS, tank_plant, write_fixture
from torchdnn.cli import main
from torchdnn.data.importer import import_records
from torchdnn.training.fit import fit_dataset


@pytest.fixture(scope="module")
def csvs(tmp_path_factory):
    return write_fixture(tmp_path_factory.mktemp("csv"), n_runs=5, horizon=20.0)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, csvs):
    out = tmp_path_factory.mktemp("own") / "ds"
    import_records(csvs, out=out, **IMPORT_ARGS)
    return out


@pytest.fixture(scope="module")
def fitted(tmp_path_factory, dataset):
    """All three models at a tiny budget (1 epoch, 16 hidden units), through the CLI."""
    out = tmp_path_factory.mktemp("fit") / "out"
    assert main(["fit", str(dataset), "--out", str(out), "--epochs", "1", "--hidden", "16",
                 "--quiet"]) == 0
    return out


def test_fit_writes_metrics_plots_checkpoints_and_logs(fitted):
    met = json.loads((fitted / "metrics.json").read_text())
    for k in ("dnn", "mlp", "linear"):
        assert math.isfinite(met[f"fit_percent_{k}"])
        assert met[f"fit_percent_{k}"] == pytest.approx(json.loads(
            (fitted / "eval_report.json").read_text())["models"][k]["fit_mean"])
    # the DNN starts from the least-squares structure (fit.structured_init): one epoch
    # already beats a poor model (measured 66.5 % on this small set)
    assert met["fit_percent_dnn"] > 60
    assert met["settings"]["hidden"] == 16 and met["parameters_dnn"] == 2 * 16 * 2
    for f in ("dnn/model.pt", "dnn/checkpoints/best.ckpt", "mlp/model.pt", "test_run0.png",
              "eval_test.png"):
        assert (fitted / f).is_file(), f
    assert list((fitted / "tb" / "dnn").glob("events.out.tfevents.*"))


def test_fit_refuses_a_used_folder_and_bad_options(fitted, dataset, tmp_path, capsys):
    assert main(["fit", str(dataset), "--out", str(fitted), "--quiet"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["fit", str(tmp_path / "none"), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "no manifest.json" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--hidden: expected an integer >= 1"):
        fit_dataset(dataset, tmp_path / "o2", hidden=0)
    assert not (tmp_path / "o2").exists()


def test_load_model_tracks_a_reference_on_the_live_plant(fitted):
    """The fitted DNN (series-parallel twin) drives direct linearisation (6.9) with
    local-optimal compensation (6.28) on the two tanks: level set points (0.8, 2.0) ->
    (1.0, 2.6) m; tracking RMS after 5 s below 1 cm, and 3x below the same controller
    with the nonlinear part switched off (W1 = 0), measured 1.8e-3 vs 1.4e-2 m."""
    from torchdnn.control.reference import SetPointReference
    from torchdnn.identifiers.multilayer import MultilayerDNN
    from torchdnn.sim import simulate
    from torchdnn.studies.pipeline.tracking import tracking_loop

    dnn = torchdnn.load_model(fitted, series_parallel=True)
    assert isinstance(dnn, MultilayerDNN) and dnn.series_parallel
    linear_only = torchdnn.load_model(fitted, series_parallel=True)
    with torch.no_grad():
        linear_only.W1.zero_()
    x0 = torch.tensor([[0.7, 1.8]], dtype=torch.float64)
    rms = {}
    for name, model in (("dnn", dnn), ("linear part", linear_only)):
        ref = SetPointReference([0.0, 15.0], [[0.8, 2.0], [1.0, 2.6]], smooth=2.0)
        loop = tracking_loop(tank_plant(), ref, model, umax=3.0, K1=None, R=0.01,
                             Lambda=0.05, Q=0.05)
        tr = simulate(loop, (0.0, 30.0), 0.02, overrides={"plant.x": x0, "dnn.x_hat": x0},
                      record_every=5)
        e = (tr["plant.x"] - tr["ref.x"])[tr.t >= 5, 0].norm(dim=-1)
        rms[name] = float(e.pow(2).mean().sqrt())
    assert rms["dnn"] < 0.01 and rms["linear part"] > 3 * rms["dnn"]


def test_fit_refuses_an_empty_split(csvs, tmp_path):
    import_records(csvs, out=tmp_path / "ds", split="1,0,0", **IMPORT_ARGS)
    with pytest.raises(ValueError, match="the val split is empty"):
        fit_dataset(tmp_path / "ds", tmp_path / "fit")
    assert not (tmp_path / "fit").exists()


def test_partial_observation_and_online_refusal(csvs, tmp_path):
    """--outputs h2 only (p = 1 < n = 2): the partial-observation path (encoder + C)."""
    ds = tmp_path / "ds"
    import_records(csvs, out=ds, outputs="h2 [m]", **IMPORT_ARGS)
    met = fit_dataset(ds, tmp_path / "fit", model="dnn", epochs=1, hidden=8)
    assert math.isfinite(met["fit_percent_dnn"])
    meta = json.loads((tmp_path / "fit" / "dnn" / "model.json").read_text())
    assert meta["observe"]["C"] == [[0.0, 1.0]] and meta["p"] == 1
    with pytest.raises(ValueError, match="--online: the on-line laws need the full state"):
        fit_dataset(ds, tmp_path / "fit2", model="linear", online="riccati")
    assert not (tmp_path / "fit2").exists()


def test_online_replay_reports_rms_over_time(dataset, tmp_path, capsys):
    """`--online riccati` on the recorded test run (Playback as the plant): RMS of
    x_hat - x in 10 time bins, written and printed."""
    out = tmp_path / "fit"
    assert main(["fit", str(dataset), "--out", str(out), "--model", "linear", "--online",
                 "riccati", "--quiet"]) == 0
    on = json.loads((out / "online.json").read_text())
    assert on["status"] == "ok" and len(on["rms_over_time"]) == 10
    assert all(math.isfinite(r["rms"]) for r in on["rms_over_time"])
    assert (out / "online.png").is_file()
    assert "on-line riccati law on the recorded test runs" in capsys.readouterr().out


def test_import_light():
    """`import torchdnn` does not load Lightning (load_model imports it lazily)."""
    import subprocess
    import sys

    code = "import sys, torchdnn; print('lightning' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True).stdout.strip() == "False"


@pytest.mark.slow
def test_fit_quality_on_the_scipy_fixture_at_the_default_budget(tmp_path):
    """The acceptance case: 7 runs of 60 s (1 % noise), default `torchdnn fit`: the
    DNN's held-out fit >= 80 % and not below the MLP's by more than 2 points."""
    files = write_fixture(tmp_path / "csv")
    import_records(files, out=tmp_path / "ds", **IMPORT_ARGS)
    t0 = time.perf_counter()
    assert main(["fit", str(tmp_path / "ds"), "--out", str(tmp_path / "fit"), "--quiet"]) == 0
    seconds = time.perf_counter() - t0
    met = json.loads((tmp_path / "fit" / "metrics.json").read_text())
    print(f"fit dnn {met['fit_percent_dnn']:.2f} mlp {met['fit_percent_mlp']:.2f} linear "
          f"{met['fit_percent_linear']:.2f} in {seconds:.1f} s")
    assert met["fit_percent_dnn"] >= 80
    assert met["fit_percent_dnn"] >= met["fit_percent_mlp"] - 2


def test_continuous_linear_model_inverts_the_zero_order_hold():
    """(A, B, c) -> ZOH map by scipy's expm of the augmented matrix -> recovered."""
    import numpy as np
    from scipy.linalg import expm

    from torchdnn.training.fit import continuous_linear_model

    rng = np.random.default_rng(3)
    A = -np.eye(3) + 0.3 * rng.standard_normal((3, 3))
    B, c, T = rng.standard_normal((3, 2)), rng.standard_normal(3), 0.1
    M = np.zeros((6, 6))
    M[:3, :3], M[:3, 3:5], M[:3, 5] = A, B, c
    E = expm(M * T)
    got = continuous_linear_model(E[:3, :3], E[:3, 3:5], E[:3, 5], T)
    for g, w in zip(got, (A, B, c), strict=True):
        np.testing.assert_allclose(g, w, atol=1e-9)
    assert continuous_linear_model(-np.eye(3), B, c, T) is None  # no real logarithm
