"""Hostile input to `torchdnn fit`, `train` and `eval`: SIGTERM (like Ctrl-C: resumable
state marked interrupted, exit 143), a width that cannot fit in memory, non-finite data,
--out over the dataset, configs with a bad name, NaN or altered weights."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
import yaml

from tests.hostile.signals import ROOT, cli_env, signal_when
from tests.own_data_fixture import IMPORT_ARGS, write_fixture
from torchdnn.cli import main
from torchdnn.data.generate import sha256_file
from torchdnn.data.importer import import_records


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    base = tmp_path_factory.mktemp("hostile_fit")
    files = write_fixture(base / "csv", n_runs=5, horizon=20.0)
    import_records(files, out=base / "ds", **IMPORT_ARGS)
    return base / "ds"


@pytest.fixture(scope="module")
def fitted(tmp_path_factory, dataset):
    out = tmp_path_factory.mktemp("hostile_fitted") / "out"
    assert main(["fit", str(dataset), "--out", str(out), "--model", "dnn", "--epochs", "1",
                 "--hidden", "8", "--quiet"]) == 0
    return out


def _train_config(tmp_path, dataset, **top) -> str:
    cfg = {"dataset": {"dir": str(dataset)}, "out": str(tmp_path / "runs"),
           "model": {"kind": "dnn", "A": -2.0,
                     "sigma": {"name": "sigmoid", "a": 4.0, "b": 1.0, "c": 2.0}},
           "windows": {"length": 10, "stride": 5, "batch_size": 8},
           "train": {"lr": 0.01, "patience": 0, "max_epochs": 400},
           "eval": {"baselines": ["linear"]}, "name": "dnn"} | top
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return str(path)


@pytest.mark.slow
def test_sigterm_during_fit_is_an_interruption(tmp_path, dataset):
    """SIGTERM inside Lightning's fit: exit 143 (not Lightning's exit-0 SystemExit),
    model.json says interrupted, the resumable checkpoint is there, no metrics.json,
    and the message does not send the user to a --resume that fit does not have."""
    out = tmp_path / "out"
    proc = signal_when(["fit", str(dataset), "--out", str(out), "--model", "dnn",
                        "--epochs", "400", "--hidden", "8", "--quiet"],
                       lambda: (out / "dnn" / "checkpoints" / "last.ckpt").is_file())
    assert proc.returncode == 143, proc.stderr[-3000:]
    meta = json.loads((out / "dnn" / "model.json").read_text())
    assert meta["status"] == "interrupted"
    assert (out / "dnn" / "checkpoints" / "interrupted.ckpt").is_file()
    assert not (out / "metrics.json").exists() and not (out / "dnn" / "model.pt").exists()
    err = proc.stderr.strip().splitlines()
    assert err[-1].startswith("torchdnn fit: interrupted: training of 'dnn' stopped at step")
    assert "--resume" not in proc.stderr and "Traceback" not in proc.stderr
    assert not list(tmp_path.glob(".*torchdnn-lock"))  # the folder is free again


@pytest.mark.slow
def test_sigterm_during_train_writes_the_resumable_state(tmp_path, dataset):
    cfg = _train_config(tmp_path, dataset)
    mdir = tmp_path / "runs" / "dnn"
    proc = signal_when(["train", cfg, "--quiet"],
                       lambda: (mdir / "checkpoints" / "last.ckpt").is_file())
    assert proc.returncode == 143, proc.stderr[-3000:]
    assert json.loads((mdir / "model.json").read_text())["status"] == "interrupted"
    ckpt = mdir / "checkpoints" / "interrupted.ckpt"
    assert ckpt.is_file() and f"--resume {ckpt}" in proc.stderr


def test_a_width_that_cannot_fit_is_refused_up_front(tmp_path, dataset):
    """Under `ulimit -v` 6 GB (bounded, whatever happens): --hidden 10 000 000 needs
    ~50 GB for the structured start; refused before allocating, no traceback."""
    cmd = textwrap.dedent(f"""\
        ulimit -v 6000000; exec {sys.executable} -m torchdnn.cli fit '{dataset}' \
        --out '{tmp_path / "o"}' --model dnn --hidden 10000000 --quiet""")
    proc = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=180,
                          cwd=ROOT, env=cli_env())
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "--hidden 10000000: needs about" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "o").exists()


def test_non_finite_data_reaching_fit_names_the_file(tmp_path, dataset, capsys):
    """A dataset folder whose train.npz holds an inf (checksum updated, as a hand-made
    dataset would be): refused when loaded, naming the file, array and index."""
    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    with np.load(ds / "train.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["y"][1, 4, 0] = np.inf
    np.savez(ds / "train.npz", **arrays)
    man = json.loads((ds / "manifest.json").read_text())
    man["files"]["train.npz"]["sha256"] = sha256_file(ds / "train.npz")
    (ds / "manifest.json").write_text(json.dumps(man))
    assert main(["fit", str(ds), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "train.npz: array 'y' has a non-finite value inf at index [1, 4, 0]" in err, err


def test_fit_out_holding_its_dataset_is_refused_even_with_force(dataset, capsys):
    before = sha256_file(dataset / "train.npz")
    assert main(["fit", str(dataset), "--out", str(dataset), "--force", "--quiet"]) == 2
    assert "is or holds DATA_DIR" in capsys.readouterr().err
    assert sha256_file(dataset / "train.npz") == before


@pytest.mark.parametrize("name", [5, ["a", "b"], "", "../x"])
def test_train_config_with_a_bad_name_is_a_clean_error(tmp_path, dataset, capsys, name):
    assert main(["train", _train_config(tmp_path, dataset, name=name), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("torchdnn train: error: name: expected a non-empty folder name"), err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("name", [5, ["a", "b"]])
def test_eval_config_with_a_bad_name_is_a_clean_error(tmp_path, dataset, capsys, name):
    assert main(["eval", _train_config(tmp_path, dataset, name=name), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("torchdnn eval: error: name: expected a non-empty folder name"), err


def test_eval_of_nan_weights_is_refused(tmp_path, fitted, capsys):
    mdir = tmp_path / "dnn"
    shutil.copytree(fitted / "dnn", mdir)
    state = torch.load(mdir / "model.pt", weights_only=True)
    k = next(iter(state))
    state[k] = torch.full_like(state[k], float("nan"))
    torch.save(state, mdir / "model.pt")
    assert main(["eval", str(mdir), "--out", str(tmp_path / "rep"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"weight {k!r} holds non-finite values" in err and "best" not in err


def test_eval_of_altered_weights_does_not_claim_they_are_the_best(tmp_path, fitted, capsys):
    mdir = tmp_path / "dnn"
    shutil.copytree(fitted / "dnn", mdir)
    state = torch.load(mdir / "model.pt", weights_only=True)
    k = next(iter(state))
    state[k] = state[k] + 0.01
    torch.save(state, mdir / "model.pt")
    assert main(["eval", str(mdir), "--out", str(tmp_path / "rep"), "--quiet"]) == 0
    said = capsys.readouterr().out
    assert "differ from best.ckpt" in said and "= best.ckpt" not in said


def test_eval_of_untouched_weights_still_says_best(tmp_path, fitted, capsys):
    assert main(["eval", str(fitted / "dnn"), "--out", str(tmp_path / "rep"),
                 "--quiet"]) == 0
    assert "= best.ckpt" in capsys.readouterr().out


@pytest.mark.slow
def test_disk_full_fit_is_one_line_exit_1_and_no_metrics(tmp_path, dataset):
    """`ulimit -f` 40 KB per file: a checkpoint or the event file cannot be written;
    one error line, exit 1, no traceback and no metrics.json (the finished-fit marker)."""
    out = tmp_path / "o"
    cmd = textwrap.dedent(f"""\
        ulimit -f 40; exec {sys.executable} -m torchdnn.cli fit '{dataset}' --out '{out}' \
        --epochs 1 --hidden 8 --quiet""")
    proc = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=300,
                          cwd=ROOT, env=cli_env())
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert proc.stderr.strip().splitlines()[-1].startswith("torchdnn fit: error: writing")
    assert not (out / "metrics.json").exists()
