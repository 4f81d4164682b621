"""Training when only ``y = C x`` (p < n) is measured: Van der Pol with ``y = x1``.

The model is wrapped in :class:`ObservedIdentifier`: a linear encoder estimates each
window's initial state from its first samples of ``y`` and ``u``; the loss compares
``C x_hat`` with ``y``. Nothing about ``x2`` is measured, yet the encoder has to
reconstruct it for the free run to fit ``y``.
"""

from __future__ import annotations

import copy

import pytest
import torch

from torchdnn.data.generate import LoadedDataset, generate_dataset, load_dataset
from torchdnn.identifiers.multilayer import MultilayerDNN
from torchdnn.training.config import evaluate_from_config
from torchdnn.training.models import load_trained
from torchdnn.training.module import ObservedIdentifier
from torchdnn.training.trainer import train_from_config

RECIPE = {"name": "vdp_po", "plant": "van-der-pol", "params": {"a": 0.0},
          "x0": {"low": [-1.5, -1.5], "high": [1.5, 1.5]}, "horizon": 4.0, "dt": 0.02,
          "sample_period": 0.1, "noise_std": 0.0,
          "excitation": [{"kind": "sines", "amplitude": 0.5, "n_sines": 2, "freq": [0.1, 0.5]}],
          "n_trajectories": 12, "split": {"train": 0.5, "val": 0.25, "test": 0.25}, "seed": 2}
C = [[1.0, 0.0]]  # y = x1


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return load_dataset(generate_dataset(RECIPE, tmp_path_factory.mktemp("po") / "vdp"))


def _cfg(out, **train):
    return {"dataset": {"dir": "unused"}, "out": str(out),
            "model": {"kind": "multilayer", "k": 16, "A": -2.0,
                      "sigma": {"name": "sigmoid", "a": 4.0, "b": 1.0, "c": 2.0}},
            "observe": {"C": C, "samples": 4},
            "windows": {"length": 15, "stride": 5, "batch_size": 16},
            "train": {"lr": 0.02, "patience": 0, "figure_every": 0, "max_epochs": 100,
                      "accelerator": "cpu"} | train,
            "eval": {"baselines": ["linear"]}}


def test_encoder_starts_at_the_pseudo_inverse():
    obs = ObservedIdentifier(MultilayerDNN(2, 2, k=4, A=-2.0), C, samples=3)
    g = torch.Generator().manual_seed(0)
    y = torch.randn(5, 6, 1, generator=g, dtype=torch.float64)
    u = torch.randn(5, 6, 2, generator=g, dtype=torch.float64)
    x0 = obs.encode(y, u)
    # x_hat(0) = C^+ y(0): the measured x1 exactly, the unmeasured x2 at zero
    torch.testing.assert_close(x0[:, 0], y[:, 0, 0], rtol=0, atol=1e-14)
    assert torch.equal(x0[:, 1], torch.zeros(5, dtype=torch.float64))
    assert obs.observe(torch.ones(3, 7, 2, dtype=torch.float64)).shape == (3, 7, 1)


def test_bad_output_matrix_and_short_window_are_named():
    with pytest.raises(ValueError, match=r"observe.C: expected shape \(p, 2\)"):
        ObservedIdentifier(MultilayerDNN(2, 2, k=4), [[1.0, 0.0, 0.0]])
    obs = ObservedIdentifier(MultilayerDNN(2, 2, k=4), C, samples=5)
    with pytest.raises(ValueError, match="observe.samples"):
        obs.encode(torch.zeros(1, 3, 1, dtype=torch.float64),
                   torch.zeros(1, 3, 2, dtype=torch.float64))


def test_dataset_measuring_less_than_the_state_needs_C(ds, tmp_path):
    splits = {k: dict(v) | {"y": v["y"][..., :1]} for k, v in ds.splits.items()}
    part = LoadedDataset(ds.path, copy.deepcopy(ds.manifest) | {"p": 1}, splits)
    cfg = _cfg(tmp_path, max_steps=1)
    cfg["observe"] = {"C": None, "samples": 4}
    with pytest.raises(ValueError, match=r"observe.C: the dataset measures p = 1 < n = 2"):
        train_from_config(cfg, progress=False, dataset=part)
    # with C given it trains on the 1-output dataset as on the full one seen through C
    cfg["observe"]["C"] = C
    res = train_from_config(cfg, progress=False, dataset=part)
    assert isinstance(res["model"], ObservedIdentifier) and res["model"].p == 1


def test_training_on_y_equals_x1_predicts_the_measured_output(ds, tmp_path):
    res = train_from_config(_cfg(tmp_path, max_steps=150), progress=False, dataset=ds)
    model = res["model"]
    assert isinstance(model, ObservedIdentifier)
    ev = evaluate_from_config(_cfg(tmp_path), progress=False, dataset=ds)
    rep = ev["report"]["models"]
    assert set(rep["dnn"]) >= {"fit_x1", "parameters"} and "fit_x2" not in rep["dnn"]
    assert rep["dnn"]["parameters"] == 2 * 2 * 16 + (4 * (1 + 2) + 1) * 2  # W1, V1, encoder
    # the untrained model (x2(0) = 0, W1 = 0: x1 decays as e^{-2t}) as the reference
    init = train_from_config(_cfg(tmp_path / "init", max_steps=1, lr=1e-12), progress=False,
                             dataset=ds)["model"]
    ev0 = evaluate_from_config(_cfg(tmp_path / "init"), progress=False, dataset=ds,
                               models={"dnn": init})
    fit, fit0 = rep["dnn"]["fit_x1"], ev0["report"]["models"]["dnn"]["fit_x1"]
    lin = rep["linear"]["fit_x1"]
    # measured (150 steps): trained 81.6 %, untrained ~-2 %, the first-order linear model
    # of y alone -41 % (it cannot oscillate); 60 % leaves room for BLAS-level differences.
    # At 60 steps the free run over the 4 s test trajectories is still -38 %: the loss
    # sees 1.5 s windows, the free run has to keep the phase for 4 s.
    assert fit > 60 and fit > fit0 + 50 and fit > lin + 50, (fit, fit0, lin)
    # the model comes back from disk with its encoder and C, and scores the same
    back, meta = load_trained(res["dir"])
    assert isinstance(back, ObservedIdentifier) and meta["observe"]["C"] == C
    torch.testing.assert_close(back.encoder.weight, model.encoder.weight.double())


def test_partial_observation_rejects_series_parallel(ds, tmp_path):
    with pytest.raises(ValueError, match="series-parallel"):
        train_from_config(_cfg(tmp_path, mode="series-parallel", max_steps=1) | {
            "model": {"kind": "multilayer", "k": 4, "series_parallel": True}},
            progress=False, dataset=ds)
