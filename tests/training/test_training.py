"""Gradient training: loss decreases, evaluation numbers, resume, checkpoints, baselines."""

import math

import numpy as np
import pytest
import torch

from torchdnn.training.baselines import MLPODE, LinearStateSpace
from torchdnn.training.config import evaluate_from_config
from torchdnn.training.evaluate import fit_metrics
from torchdnn.training.models import load_trained
from torchdnn.training.module import IdentifierModule, integrate, interp_linear
from torchdnn.training.trainer import train_from_config


def _cfg(out, **train):
    return {"dataset": {"dir": "unused"}, "out": str(out),
            "model": {"kind": "dnn", "A": -2.0,
                      "sigma": {"name": "sigmoid", "a": 4.0, "b": 1.0, "c": 2.0}},
            "windows": {"length": 10, "stride": 5, "batch_size": 8},
            "train": {"lr": 0.05, "patience": 0, "figure_every": 1} | train,
            "eval": {"baselines": ["linear"]}}


def test_interp_linear_hand():
    v = torch.tensor([[[0.0], [2.0], [6.0]]], dtype=torch.float64)  # samples every 0.5 s
    for s, want in ((0.0, 0.0), (0.25, 1.0), (0.5, 2.0), (0.75, 4.0), (1.0, 6.0), (3.0, 6.0)):
        got = interp_linear(v, 0.5, torch.tensor(s, dtype=torch.float64))
        assert float(got) == pytest.approx(want, abs=1e-12)


def test_fit_metrics_hand_computation():
    y = torch.tensor([[1.0, 0.0], [2.0, 0.0], [3.0, 2.0]], dtype=torch.float64)
    y_hat = torch.tensor([[1.0, 1.0], [2.5, 0.0], [3.0, 2.0]], dtype=torch.float64)
    m = fit_metrics(y, y_hat)
    # x1: |e| = 0.5, |y - mean| = sqrt(1 + 0 + 1) -> fit = 100 (1 - 0.5 / sqrt 2)
    assert m["fit_x1"] == pytest.approx(100 * (1 - 0.5 / math.sqrt(2)), rel=1e-12)
    # x2: mean 2/3, |y - mean|^2 = 4/9 + 4/9 + 16/9 = 24/9, |e| = 1
    assert m["fit_x2"] == pytest.approx(100 * (1 - 1 / math.sqrt(24 / 9)), rel=1e-12)
    assert m["nrmse_x1"] == pytest.approx(1 - m["fit_x1"] / 100, rel=1e-12)
    assert m["fit_mean"] == pytest.approx((m["fit_x1"] + m["fit_x2"]) / 2)
    assert fit_metrics(y, y)["fit_x1"] == 100.0
    y_bad = y_hat.clone()
    y_bad[0, 0] = float("nan")
    assert fit_metrics(y, y_bad)["fit_x1"] == -math.inf


def test_linear_baseline_recovers_linear_system():
    g = torch.Generator().manual_seed(0)
    A = torch.tensor([[0.9, 0.1], [-0.2, 0.8]], dtype=torch.float64)
    B = torch.tensor([[0.0], [0.5]], dtype=torch.float64)
    u = torch.randn(3, 40, 1, generator=g, dtype=torch.float64)
    lin = LinearStateSpace(2, 1)
    lin.A.copy_(A)
    lin.B.copy_(B)
    lin.c.fill_(0.1)
    y = lin.simulate(torch.randn(3, 2, generator=g, dtype=torch.float64), u)
    fit = LinearStateSpace.fit(y, u, ridge=0.0)
    torch.testing.assert_close(fit.A, A, rtol=0, atol=1e-9)
    torch.testing.assert_close(fit.B, B, rtol=0, atol=1e-9)
    assert fit.c.sub(0.1).abs().max() < 1e-9


def test_integrate_exact_for_linear_field():
    """x' = -x + u with u = 1 constant: x(t) = 1 + (x0 - 1) e^{-t} (rk4, 8 substeps)."""
    class Lin(torch.nn.Module):
        def forward(self, x, u):
            return -x + u

    u = torch.ones(1, 11, 1, dtype=torch.float64)
    y0 = torch.full((1, 1), 3.0, dtype=torch.float64)
    out = integrate(Lin(), y0, u, 0.1, substeps=8)
    t = torch.arange(11, dtype=torch.float64) * 0.1
    torch.testing.assert_close(out[0, :, 0], 1 + 2 * torch.exp(-t), rtol=0, atol=1e-8)


@pytest.mark.parametrize("substeps, series_parallel", [(1, False), (3, True)])
def test_fixed_step_forward_equals_torchdiffeq_rk4(substeps, series_parallel):
    """The hand-written rk4 path (Kutta's 3/8 rule) gives torchdiffeq's rk4 values and
    gradients to round-off (1e-12: ~80 steps of O(1) values), series-parallel included."""
    import torchdiffeq

    from torchdnn.identifiers.multilayer import MultilayerDNN
    from torchdnn.training.module import WindowODE, rk4_windows

    g = torch.Generator().manual_seed(3)
    u = torch.randn(4, 21, 2, generator=g, dtype=torch.float64)
    y = torch.randn(4, 21, 2, generator=g, dtype=torch.float64)
    model = MultilayerDNN(2, 2, k=16, A=-2.0, series_parallel=series_parallel,
                          V1=torch.randn(16, 2, generator=g, dtype=torch.float64),
                          W1=0.3 * torch.randn(2, 16, generator=g, dtype=torch.float64))
    func = WindowODE(model, 0.05, series_parallel)
    func.set_window(u, y)
    s = torch.arange(21, dtype=torch.float64) * 0.05
    ref = torchdiffeq.odeint(func, y[:, 0], s, method="rk4",
                             options={"step_size": 0.05 / substeps}).transpose(0, 1)
    (gr,) = torch.autograd.grad(ref.square().sum(), model.W1)
    out = rk4_windows(model, y[:, 0], u, 0.05, y=y, series_parallel=series_parallel,
                      substeps=substeps)
    (go,) = torch.autograd.grad(out.square().sum(), model.W1)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-12)
    torch.testing.assert_close(go, gr, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kind, series_parallel", [("multilayer", False),
                                                     ("multilayer", True), ("mlp", False)])
def test_traced_windows_equal_eager_bit_for_bit(kind, series_parallel):
    """The training forward's traced rk4 (TracedWindows) gives the eager rk4_windows'
    values and gradients exactly (same operations, autograd records the same graph), also
    for a smaller last batch and after an in-place parameter update (an optimiser step);
    user subclasses stay eager; pickling drops the traces."""
    import pickle

    from torchdnn.identifiers.multilayer import MultilayerDNN
    from torchdnn.training.baselines import MLPODE
    from torchdnn.training.module import TracedWindows, rk4_windows, traceable

    g = torch.Generator().manual_seed(5)
    u = torch.randn(6, 21, 2, generator=g, dtype=torch.float64)
    y = torch.randn(6, 21, 2, generator=g, dtype=torch.float64)
    if kind == "mlp":
        model = MLPODE(2, 2, hidden=8)
        torch.nn.init.normal_(model.net[-1].weight, generator=g)
    else:
        model = MultilayerDNN(2, 2, k=16, A=-2.0, series_parallel=series_parallel,
                              V1=torch.randn(16, 2, generator=g, dtype=torch.float64),
                              W1=0.3 * torch.randn(2, 16, generator=g, dtype=torch.float64))
    mod = IdentifierModule(model, sample_period=0.05,
                           mode="series-parallel" if series_parallel else "free-run")
    assert isinstance(mod._windows, TracedWindows)
    params = list(model.parameters())
    for b in (6, 6, 4):  # trace, reuse, smaller batch
        batch = {"y": y[:b], "u": u[:b]}
        out = mod(batch)
        traced = torch.autograd.grad(out.square().sum(), params)
        ref = rk4_windows(model, y[:b, 0], u[:b], 0.05, y=y[:b],
                          series_parallel=series_parallel)
        eager = torch.autograd.grad(ref.square().sum(), params)
        assert torch.equal(out, ref)
        assert all(torch.equal(a, e) for a, e in zip(traced, eager, strict=True))
        with torch.no_grad():
            params[0].add_(0.1)
    assert len(mod._windows.cache) == 1
    assert pickle.loads(pickle.dumps(mod))._windows.cache == {}

    class Mine(MultilayerDNN):
        pass

    assert not traceable(Mine(2, 2))
    assert IdentifierModule(Mine(2, 2), sample_period=0.05)._windows is None
    assert IdentifierModule(model, sample_period=0.05, method="euler")._windows is None


def test_adjoint_gradient_matches_direct(ds):
    from torchdnn.data.windows import TrajectoryWindows
    from torchdnn.identifiers.dnn import DNNIdentifier

    w = TrajectoryWindows(ds["train"], 10, 10)
    batch = {k: torch.stack([w[i][k] for i in range(4)]) for k in ("t", "y", "u")}
    grads = []
    for adjoint in (False, True):
        torch.manual_seed(0)
        model = DNNIdentifier(2, 2, A=-2.0, W1=0.3 * torch.ones(2, 2, dtype=torch.float64))
        mod = IdentifierModule(model, sample_period=0.1, adjoint=adjoint)
        mod.loss_of(mod(batch), batch["y"]).backward()
        grads.append(model.W1.grad.clone())
    # the adjoint re-integrates backwards with its own rk4 steps: discretisation-level
    # differences (measured ~2e-4 relative at h = 0.1 s), not exact equality
    torch.testing.assert_close(grads[0], grads[1], rtol=2e-3, atol=1e-5)


def test_training_lowers_loss_and_writes_checkpoints(ds, tmp_path):
    from torchdnn.data.windows import WindowDataModule
    from torchdnn.identifiers.dnn import DNNIdentifier

    dm = WindowDataModule(ds, length=10, stride=5, batch_size=64)
    batch = next(iter(dm.val_dataloader()))
    init = IdentifierModule(DNNIdentifier(2, 2, A=-2.0, sigma={"name": "sigmoid", "a": 4.0,
                                                              "b": 1.0, "c": 2.0}),
                            sample_period=0.1, y_scale=dm.norm.y_std)
    with torch.no_grad():
        before = float(init.loss_of(init(batch), batch["y"]))
    res = train_from_config(_cfg(tmp_path, max_steps=12, max_epochs=100), progress=False,
                            dataset=ds)
    with torch.no_grad():
        after = float(res["module"].loss_of(res["module"](batch), batch["y"]))
    assert after < 0.7 * before, (before, after)
    mdir = res["dir"]
    sd = torch.load(mdir / "model.pt", weights_only=True)
    assert set(sd) >= {"W1", "A"}
    ck = torch.load(mdir / "checkpoints" / "last.ckpt", weights_only=True)
    assert "state_dict" in ck and ck["global_step"] == 12
    model, meta = load_trained(mdir / "checkpoints" / "last.ckpt")
    torch.testing.assert_close(model.W1, ck["state_dict"]["model.W1"])
    assert any(p.name.startswith("events") for p in (tmp_path / "tb" / "dnn").iterdir())


def test_resume_continues_from_saved_step(ds, tmp_path):
    first = train_from_config(_cfg(tmp_path, max_steps=4, max_epochs=100, figure_every=0),
                              progress=False, dataset=ds)
    assert first["summary"]["global_step"] == 4
    saved = torch.load(first["dir"] / "checkpoints" / "last.ckpt", weights_only=True)
    second = train_from_config(_cfg(tmp_path, max_steps=7, max_epochs=100, figure_every=0,
                                    resume="last"), progress=False, dataset=ds)
    assert saved["global_step"] == 4
    assert second["trainer"].global_step == 7
    assert second["summary"]["steps_this_run"] == 3  # continued from step 4, not from 0
    w_first = first["model"].W1.detach()
    assert not torch.equal(w_first, second["model"].W1.detach())


def test_series_parallel_and_evaluation_report(ds, tmp_path):
    cfg = _cfg(tmp_path, mode="series-parallel", max_steps=6, max_epochs=100, figure_every=0)
    res = train_from_config(cfg, progress=False, dataset=ds)
    assert res["model"].series_parallel
    ev = evaluate_from_config(cfg, progress=False, dataset=ds)
    rep = ev["report"]["models"]
    assert set(rep) == {"dnn", "linear"}
    # the report's numbers are fit_metrics of the free-run predictions on the test split
    y = torch.as_tensor(ds["test"]["y"])
    want = fit_metrics(y[:, 1:], ev["predictions"]["dnn"][:, 1:])
    assert rep["dnn"]["fit_x1"] == pytest.approx(want["fit_x1"], rel=1e-12)
    assert (tmp_path / "eval_report.json").exists() and (tmp_path / "eval_test.png").exists()
    assert not ev["models"]["dnn"].series_parallel  # evaluated as its parallel twin


def test_mlp_field_and_free_run_matches_dataset_grid(ds):
    from torchdnn.data.windows import Normalization

    norm = Normalization.from_split(ds["train"])
    mlp = MLPODE(2, 2, hidden=8, norm=norm)
    x = torch.zeros(3, 2, dtype=torch.float64)
    assert torch.equal(mlp.vector_field(x, torch.zeros(3, 2, dtype=torch.float64)),
                       torch.zeros(3, 2, dtype=torch.float64))  # zero last layer
    from torchdnn.training.evaluate import free_run

    y_hat = free_run(mlp, ds["test"], ds.sample_period)
    # x' = 0: the free run stays at y(0)
    np.testing.assert_allclose(y_hat.numpy(), np.repeat(ds["test"]["y"][:, :1], 31, 1))
