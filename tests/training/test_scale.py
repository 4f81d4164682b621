"""Training that scales and fails loudly: hidden width k, per-model optimiser settings,
float32, accelerator auto, DDP (2 CPU processes, gloo), loggers and callbacks from the
config, up-front validation, corrupt checkpoints, Ctrl-C, output-folder refusal, eval."""

from __future__ import annotations

import json
import signal

import lightning as L
import pytest
import torch
import yaml

from torchdnn.cli import main
from torchdnn.training.config import evaluate_from_config
from torchdnn.training.models import count_parameters, load_trained
from torchdnn.training.settings import merge_config, mlp_config
from torchdnn.training.trainer import train_from_config


def _cfg(out, model=None, **train):
    return {"dataset": {"dir": "unused"}, "out": str(out),
            "model": model or {"kind": "multilayer", "k": 6, "A": -2.0,
                               "sigma": {"name": "sigmoid", "a": 4.0, "b": 1.0, "c": 2.0}},
            "windows": {"length": 10, "stride": 5, "batch_size": 8},
            "train": {"lr": 0.05, "patience": 0, "figure_every": 0, "max_epochs": 100,
                      "accelerator": "cpu"} | train,
            "eval": {"baselines": ["linear"]}}


def _yaml(tmp_path, ds_dir, **train) -> str:
    cfg = _cfg(tmp_path / "out", **train)
    cfg["dataset"] = {"dir": str(ds_dir)}
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return str(path)


# -- hidden width k, per-model optimiser settings ---------------------------------------------
def test_hidden_width_trains_W1_and_V1(ds, tmp_path):
    res = train_from_config(_cfg(tmp_path, max_steps=6), progress=False, dataset=ds)
    model = res["model"]
    assert model.W1.shape == (2, 6) and model.V1.shape == (6, 2)
    assert count_parameters(model) == 2 * 2 * 6 == res["summary"]["parameters"]
    torch.manual_seed(0)
    # the initial W1 is zero and V1 random (seeded): both moved under gradient training
    init = train_from_config(_cfg(tmp_path / "init", max_steps=1, lr=1e-12), progress=False,
                             dataset=ds)["model"]
    assert model.W1.abs().max() > 1e-3
    assert (model.V1 - init.V1).abs().max() > 1e-3
    back, meta = load_trained(res["dir"])
    torch.testing.assert_close(back.V1, model.V1.double())
    assert meta["model"]["k"] == 6


def test_single_layer_rejects_another_width(ds, tmp_path):
    with pytest.raises(ValueError, match="model.k"):
        train_from_config(_cfg(tmp_path, model={"kind": "dnn", "k": 5}), progress=False,
                          dataset=ds)


def test_mlp_baseline_gets_its_own_optimiser(ds, tmp_path):
    cfg = _cfg(tmp_path, max_steps=2, lr=0.05)
    cfg["eval"] = {"baselines": ["linear", "mlp"],
                   "mlp": {"lr": 0.003, "max_epochs": 1, "hidden": 4, "depth": 1}}
    mc = mlp_config(merge_config(cfg))
    assert mc["train"]["lr"] == 0.003 and mc["train"]["max_epochs"] == 1
    assert mc["train"]["max_steps"] == -1  # not the DNN's max_steps either
    train_from_config(cfg, progress=False, dataset=ds)
    ev = evaluate_from_config(cfg, progress=False, dataset=ds)
    meta = json.loads((tmp_path / "mlp" / "model.json").read_text())
    assert meta["train"]["lr"] == 0.003 and meta["model"]["hidden"] == 4
    # 4 hidden, depth 1: (2 + 2) * 4 + 4 + 4 * 2 + 2 = 30 parameters
    assert ev["report"]["models"]["mlp"]["parameters"] == 30


# -- precision and hardware ----------------------------------------------------------------------
def test_float32_training_matches_float64(ds, tmp_path):
    r64 = train_from_config(_cfg(tmp_path / "a", max_steps=4), progress=False, dataset=ds)
    r32 = train_from_config(_cfg(tmp_path / "b", max_steps=4, precision="32"), progress=False,
                            dataset=ds)
    assert r32["model"].W1.dtype == torch.float32
    assert torch.load(r32["dir"] / "model.pt", weights_only=True)["W1"].dtype == torch.float32
    # same data order and steps: float32 differs from float64 by rounding only (single
    # precision eps 6e-8 amplified over 4 Adam steps; measured ~1e-6 absolute)
    torch.testing.assert_close(r32["model"].W1.double(), r64["model"].W1, rtol=1e-3, atol=1e-4)
    assert load_trained(r32["dir"])[0].W1.dtype == torch.float64  # evaluated in float64


def test_accelerator_auto_and_cuda_check(ds, tmp_path):
    res = train_from_config(_cfg(tmp_path, max_steps=1, accelerator="auto"), progress=False,
                            dataset=ds)
    want = "cuda" if torch.cuda.is_available() else "cpu"
    assert res["trainer"].strategy.root_device.type == want
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="train.accelerator=cuda: CUDA is not available"):
            train_from_config(_cfg(tmp_path / "c", accelerator="cuda"), progress=False,
                              dataset=ds)


def test_ddp_two_cpu_processes_match_one_process(ds, tmp_path):
    """(9 s on the idle machine; 59 s at load average 7, 149 s at 20: spawning two Python
    processes that import torch and Lightning dominates.)

    DDP (``ddp_spawn``, gloo) with 2 CPU processes of half the batch each equals one
    process with the whole batch: the averaged gradient is the full-batch gradient (20
    training windows, batch 20 vs 2 x 10, full batch so the sampler's split does not
    matter). Tolerance 1e-10: float64 summation order only (measured 1e-16)."""
    one = train_from_config(_cfg(tmp_path, max_steps=3) | {
        "windows": {"length": 10, "stride": 5, "batch_size": 20}, "name": "one"},
        progress=False, dataset=ds)
    two = train_from_config(_cfg(tmp_path, max_steps=3, devices=2, strategy="ddp_spawn") | {
        "windows": {"length": 10, "stride": 5, "batch_size": 10}, "name": "two"},
        progress=False, dataset=ds)
    assert two["summary"]["world_size"] == 2 and two["summary"]["global_step"] == 3
    a = torch.load(one["dir"] / "checkpoints" / "last.ckpt", weights_only=True)
    b = torch.load(two["dir"] / "checkpoints" / "last.ckpt", weights_only=True)
    assert a["global_step"] == b["global_step"] == 3
    for k in ("model.W1", "model.V1"):
        assert not torch.equal(a["state_dict"][k], torch.zeros_like(a["state_dict"][k]))
        torch.testing.assert_close(a["state_dict"][k], b["state_dict"][k], rtol=0, atol=1e-10)
    assert two["summary"]["best_val_loss"] == pytest.approx(one["summary"]["best_val_loss"],
                                                            rel=1e-10)


def test_csv_logger_and_user_callback_from_config(ds, tmp_path):
    stop = {"target": "lightning.pytorch.callbacks:EarlyStopping",
            "kwargs": {"monitor": "val/loss", "stopping_threshold": 1e9}}
    res = train_from_config(_cfg(tmp_path, loggers=["tensorboard", "csv"], callbacks=[stop]),
                            progress=False, dataset=ds)
    # the user's callback stops after the first validation (loss below the threshold)
    assert res["summary"]["epochs"] == 1
    csv = (tmp_path / "csv" / "dnn" / "metrics.csv").read_text()
    assert "train/loss" in csv.splitlines()[0] and "val/loss" in csv.splitlines()[0]
    assert any((tmp_path / "tb" / "dnn").glob("events*"))
    with pytest.raises(ValueError, match="train.loggers"):
        train_from_config(_cfg(tmp_path / "x", loggers=["wandb-please"]), progress=False,
                          dataset=ds)
    with pytest.raises(ValueError, match="train.callbacks: cannot import"):
        train_from_config(_cfg(tmp_path / "y", callbacks=[{"target": "nope:Nope"}]),
                          progress=False, dataset=ds)


# -- validation up front, hostile inputs -------------------------------------------------------
@pytest.mark.parametrize("item, key", [("train.lr=-1", "train.lr"), ("train.lr=abc", "train.lr"),
                                       ("train.max_epochs=-5", "train.max_epochs"),
                                       ("train.max_epochs=0", "train.max_epochs"),
                                       ("train.precision=16", "train.precision"),
                                       ("train.devices=0", "train.devices"),
                                       ("eval.mlp.lr=0", "eval.mlp.lr")])
def test_bad_hyperparameters_named_before_any_work(ds_dir, tmp_path, capsys, item, key):
    rc = main(["train", _yaml(tmp_path, ds_dir), "--set", item, "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and key in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "out").exists()  # nothing computed, nothing written


def test_accelerator_cuda_without_cuda_is_named(ds_dir, tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    rc = main(["train", _yaml(tmp_path, ds_dir), "--set", "train.accelerator=cuda"])
    assert rc == 2 and "train.accelerator=cuda" in capsys.readouterr().err


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04 truncated zip", b"\x80\x04garbage"])
def test_resume_from_a_bad_checkpoint_is_one_line_naming_it(ds_dir, tmp_path, capsys, content):
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(content)
    rc = main(["train", _yaml(tmp_path, ds_dir), "--resume", str(bad), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and str(bad) in err and len(err.strip().splitlines()) == 1, err
    assert "weights_only" not in err


def test_resume_last_without_a_checkpoint(ds_dir, tmp_path, capsys):
    rc = main(["train", _yaml(tmp_path, ds_dir), "--resume", "last", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "last.ckpt" in err and "no checkpoint" in err


def test_truncated_real_checkpoint(ds_dir, ds, tmp_path, capsys):
    cfg = _yaml(tmp_path, ds_dir, max_steps=2)
    assert main(["train", cfg, "--quiet"]) == 0
    last = tmp_path / "out" / "dnn" / "checkpoints" / "last.ckpt"
    last.write_bytes(last.read_bytes()[:200])
    rc = main(["train", cfg, "--resume", "last", "--quiet", "--set", "train.max_steps=4"])
    err = capsys.readouterr().err
    assert rc == 2 and str(last) in err and "weights_only" not in err


@pytest.mark.parametrize("victim, content", [("model.pt", b""), ("model.pt", b"junk"),
                                             ("model.json", b"{not json"),
                                             ("model.json", b'{"name": "dnn"}'),
                                             ("checkpoints/best.ckpt", b"junk")])
def test_eval_on_corrupt_files_is_one_line_naming_it(ds_dir, tmp_path, capsys, victim, content):
    assert main(["train", _yaml(tmp_path, ds_dir, max_steps=2), "--quiet"]) == 0
    mdir = tmp_path / "out" / "dnn"
    (mdir / victim).write_bytes(content)
    target = mdir / victim if victim.endswith(".ckpt") else mdir
    capsys.readouterr()
    rc = main(["eval", str(target), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and victim.split("/")[-1] in err and len(err.strip().splitlines()) == 1, err
    assert "weights_only" not in err


# -- Ctrl-C ------------------------------------------------------------------------------------
class CtrlCAtStep(L.Callback):
    """Simulates Ctrl-C (a KeyboardInterrupt, as SIGINT raises) after ``step`` steps."""

    def __init__(self, step: int = 2):
        self.step = step

    def on_train_batch_end(self, trainer, *args):
        if trainer.global_step >= self.step:
            raise KeyboardInterrupt


def test_ctrl_c_during_train_exits_130_and_marks_interrupted(ds_dir, tmp_path, capsys):
    cb = [{"target": f"{__name__}:CtrlCAtStep", "kwargs": {"step": 2}}]
    cfg = _yaml(tmp_path, ds_dir, max_steps=6, callbacks=cb)
    rc = main(["train", cfg, "--quiet"])
    err = capsys.readouterr().err
    assert rc == 130 and "interrupted at step 2" in err, err
    mdir = tmp_path / "out" / "dnn"
    meta = json.loads((mdir / "model.json").read_text())
    assert meta["status"] == "interrupted" and meta["summary"]["global_step"] == 2
    assert not (mdir / "model.pt").exists()  # nothing that loads as a trained model
    with pytest.raises(ValueError, match="interrupted"):
        load_trained(mdir)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # Ctrl-C works again
    ck = torch.load(mdir / "checkpoints" / "interrupted.ckpt", weights_only=True)
    assert ck["global_step"] == 2
    # resumable from the interrupted checkpoint (callbacks off this time)
    rc = main(["train", cfg, "--quiet", "--resume", str(mdir / "checkpoints" /
                                                       "interrupted.ckpt"),
               "--set", "train.callbacks=[]"])
    assert rc == 0
    meta = json.loads((mdir / "model.json").read_text())
    assert meta["status"] == "ok" and meta["summary"]["global_step"] == 6
    assert meta["summary"]["steps_this_run"] == 4


def test_max_epochs_zero_writes_nothing(ds_dir, tmp_path):
    assert main(["train", _yaml(tmp_path, ds_dir), "--set", "train.max_epochs=0"]) == 2
    assert not (tmp_path / "out" / "dnn" / "model.pt").exists()


# -- output folders, eval ----------------------------------------------------------------------
def test_train_refuses_a_non_empty_model_folder_unless_force(ds_dir, tmp_path, capsys):
    cfg = _yaml(tmp_path, ds_dir, max_steps=4)  # 3 batches an epoch: one validation
    assert main(["train", cfg, "--quiet"]) == 0
    capsys.readouterr()
    assert main(["train", cfg, "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err
    assert main(["train", cfg, "--quiet", "--force"]) == 0
    ckpts = sorted(p.name for p in (tmp_path / "out" / "dnn" / "checkpoints").iterdir())
    assert ckpts == ["best.ckpt", "last.ckpt"]  # no best-v1.ckpt mixed in from run one
    assert len(list((tmp_path / "out" / "tb" / "dnn").glob("events*"))) == 1


def test_eval_scores_best_like_train_eval_and_keeps_its_report(ds_dir, tmp_path, capsys):
    cfg = _yaml(tmp_path, ds_dir, max_steps=6)
    assert main(["train", cfg, "--quiet", "--eval"]) == 0
    out = tmp_path / "out"
    first = (out / "eval_report.json").read_bytes()
    fig = (out / "eval_test.png").read_bytes()
    capsys.readouterr()
    assert main(["eval", str(out / "dnn"), "--quiet"]) == 0
    said = capsys.readouterr().out
    assert "best validation checkpoint" in said
    assert (out / "eval_report.json").read_bytes() == first  # untouched
    assert (out / "eval_test.png").read_bytes() == fig
    rep = json.loads((out / "eval-dnn-best" / "eval_report.json").read_text())
    # the same weights as train --eval scored: the same fit
    assert rep["models"]["dnn"]["fit_x1"] == pytest.approx(
        json.loads(first)["models"]["dnn"]["fit_x1"], rel=1e-12)
    assert "best" in rep["weights"]
    # a second eval picks a fresh folder; an explicit non-empty --out needs --force
    assert main(["eval", str(out / "dnn"), "--quiet"]) == 0
    assert (out / "eval-dnn-best-2" / "eval_report.json").exists()
    assert main(["eval", str(out / "dnn"), "--quiet", "--out", str(out / "eval-dnn-best")]) == 2
    # naming a checkpoint scores that one and says so
    capsys.readouterr()
    assert main(["eval", str(out / "dnn" / "checkpoints" / "last.ckpt"), "--quiet"]) == 0
    assert "checkpoint" in capsys.readouterr().out
    assert (out / "eval-dnn-last" / "eval_report.json").exists()


def test_riccati_law_adapts_W1_of_a_hidden_width_dnn():
    """``W1' = -K1 P D sigma(V1 z)^T`` with W1 (n, k), V1 kept (the multilayer law
    :class:`MultilayerLaw` is the one that learns V1 too)."""
    from torchdnn.identifiers.multilayer import MultilayerDNN
    from torchdnn.laws.multilayer import MultilayerLaw
    from torchdnn.laws.riccati import RiccatiLaw

    g = torch.Generator().manual_seed(0)
    V1 = torch.randn(5, 2, generator=g, dtype=torch.float64)
    dnn = MultilayerDNN(2, 2, k=5, A=-2.0, V1=V1, W1=0.1 * torch.ones(2, 5,
                                                                      dtype=torch.float64))
    law = RiccatiLaw(dnn, K1=3.0)
    assert law.state_shapes == {"W1": (2, 5)}
    st = law.initial_state(4, torch.float64, "cpu")
    x_hat = torch.randn(4, 2, generator=g, dtype=torch.float64)
    x = torch.randn(4, 2, generator=g, dtype=torch.float64)
    u = torch.zeros(4, 2, dtype=torch.float64)
    dW = law.derivatives(torch.tensor(0.0), st, {"x_hat": x_hat, "x": x, "u": u})["W1"]
    want = -3.0 * ((x_hat - x) @ law.P).unsqueeze(-1) * dnn.sigma(x_hat @ V1.T).unsqueeze(-2)
    torch.testing.assert_close(dW, want, rtol=1e-12, atol=1e-14)
    ml = MultilayerLaw(dnn)
    assert ml.state_shapes == {"W1": (2, 5), "V1": (5, 2)}
