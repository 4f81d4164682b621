"""Dataset generation never leaves a partial dataset that loads, never overwrites another
dataset, refuses a non-empty folder without --force, and simulates in bounded chunks."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

import torchdnn.data.generate as gen_mod
from torchdnn.cli import main
from torchdnn.data.generate import DatasetError, ensure_dataset, generate_dataset, load_dataset

# softening Duffing spring from x1 = 2: x1'' ~ x1^3 escapes to infinity in well under 5 s
DIVERGING = {"name": "boom", "plant": "duffing", "params": {"p2": -1.0, "q": 0.0},
             "x0": {"value": [2.0, 0.0]}, "horizon": 5.0, "dt": 0.01, "sample_period": 0.1,
             "n_trajectories": 4, "split": {"train": 0.5, "val": 0.25, "test": 0.25}}


def sha256_file(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _recipe_file(tmp_path, recipe, name="r.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(recipe))
    return path


def _interrupt_after(monkeypatch, t_stop: float):
    """Plants whose dynamics raise KeyboardInterrupt (as Ctrl-C does) once t > t_stop."""
    import torchdnn.plants

    real = torchdnn.plants.make_plant

    def make(name, **params):
        plant = real(name, **params)
        eq = plant.equations

        def equations(t, x, u):
            if float(t) > t_stop:
                raise KeyboardInterrupt
            return eq(t, x, u)

        plant.equations = equations
        return plant

    monkeypatch.setattr(torchdnn.plants, "make_plant", make)


def test_interrupted_generate_writes_nothing_and_exits_130(tmp_path, monkeypatch, capsys, tiny):
    _interrupt_after(monkeypatch, 1.0)  # the horizon is 2 s
    out = tmp_path / "ds"
    code = main(["generate", str(_recipe_file(tmp_path, tiny)), "--out", str(out), "--quiet"])
    assert code == 130
    assert "interrupted" in capsys.readouterr().err
    assert not out.exists()  # created by the run, removed again: nothing loads
    with pytest.raises(DatasetError):
        load_dataset(out)


def test_interrupted_regeneration_keeps_the_old_dataset(tmp_path, monkeypatch, tiny):
    out = generate_dataset(tiny, tmp_path / "ds")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    _interrupt_after(monkeypatch, 1.0)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(tiny | {"seed": 9}, out, force=True)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # no staging left
    load_dataset(out)


def test_real_sigint_during_generate(tmp_path, tiny):
    """Ctrl-C (SIGINT) to a running `torchdnn generate`: exit 130, nothing that loads."""
    # 1.2 million steps: far longer than the 0.5 s before the signal even on a quiet machine
    # (a 120 000-step recipe finished before it once the stepping became faster)
    big = tiny | {"horizon": 600.0, "dt": 0.0005, "n_trajectories": 64, "noise_std": 0.0}
    out = tmp_path / "ds"
    # SIGINT back to its default in the child: a test runner started in the background
    # of a non-interactive shell ignores SIGINT, the child would inherit that and run on
    proc = subprocess.Popen([sys.executable, "-m", "torchdnn.cli", "generate",
                             str(_recipe_file(tmp_path, big)), "--out", str(out), "--quiet"],
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 60  # wait until the run has begun simulating (staging exists)
    while time.time() < deadline and not (out.is_dir() and any(out.iterdir())):
        time.sleep(0.1)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err
    assert not (out / "manifest.json").exists()
    with pytest.raises(DatasetError):
        load_dataset(out)


def test_diverged_generate_exits_1_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "boom"
    code = main(["generate", str(_recipe_file(tmp_path, DIVERGING)), "--out", str(out),
                 "--quiet"])
    assert code == 1
    err = capsys.readouterr().err
    assert "diverged" in err and "nothing was written" in err
    assert not out.exists()


def test_generate_refuses_non_empty_folder_unless_force(tmp_path, capsys, tiny):
    recipe = _recipe_file(tmp_path, tiny)
    out = tmp_path / "ds"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main(["generate", str(recipe), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "not empty" in err and "--force" in err
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
    assert main(["generate", str(recipe), "--out", str(out), "--quiet", "--force"]) == 0
    assert load_dataset(out).manifest["name"] == "tiny"
    assert (out / "notes.txt").read_text() == "mine"  # other files are left alone
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "notes.txt",
                                                     "test.npz", "train.npz", "val.npz"]


def test_generate_refuses_a_file_as_out(tmp_path, capsys, tiny):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["generate", str(_recipe_file(tmp_path, tiny)), "--out", str(f),
                 "--quiet"]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert f.read_text() == "x"


def test_ensure_dataset_never_regenerates_over_another_dataset(tmp_path, tiny):
    out = generate_dataset(tiny, tmp_path / "ds")
    digests = {p.name: sha256_file(p) for p in out.iterdir()}
    with pytest.raises(DatasetError, match=r"another dataset.*seed"):
        ensure_dataset(tiny | {"seed": 4}, out)
    assert {p.name: sha256_file(p) for p in out.iterdir()} == digests
    # the same recipe loads without regenerating
    mtimes = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    assert ensure_dataset(tiny, out).manifest["recipe"]["seed"] == 3
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == mtimes
    # a corrupted copy of this recipe's dataset is repaired
    data = bytearray((out / "val.npz").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (out / "val.npz").write_bytes(bytes(data))
    with pytest.warns(RuntimeWarning, match=r"val\.npz.*regenerating"):  # said
        ensure_dataset(tiny, out)
    assert sha256_file(out / "val.npz") == digests["val.npz"]  # same recipe, same bytes
    # force=True replaces the other dataset
    assert ensure_dataset(tiny | {"seed": 4}, out, force=True).manifest["recipe"]["seed"] == 4


def test_ensure_dataset_refuses_foreign_folder(tmp_path, tiny):
    (tmp_path / "results.csv").write_text("1,2")
    with pytest.raises(DatasetError, match="not a dataset folder"):
        ensure_dataset(tiny, tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(DatasetError, match="unreadable manifest"):
        ensure_dataset(tiny, tmp_path)
    assert (tmp_path / "results.csv").read_text() == "1,2"


def test_large_recipes_are_simulated_in_bounded_chunks(tmp_path, monkeypatch, tiny):
    import torchdnn.sim

    whole = load_dataset(generate_dataset(tiny, tmp_path / "whole"))
    batches = []
    real = torchdnn.sim.simulate

    def spy(loop, t_span, dt, *, batch=1, **kw):
        batches.append(batch)
        return real(loop, t_span, dt, batch=batch, **kw)

    monkeypatch.setattr(torchdnn.sim, "simulate", spy)
    T, n, m = 21, 2, 2
    # a budget of 3 trajectories' worth of recorded signals
    monkeypatch.setattr(gen_mod, "CHUNK_BYTES", 3 * 8 * 4 * (2 * n + m + n + 1) * T)
    a = load_dataset(generate_dataset(tiny, tmp_path / "a"))
    assert batches == [3, 3, 2]
    b = generate_dataset(tiny, tmp_path / "b")
    for f in ("train.npz", "val.npz", "test.npz"):  # chunked output is reproducible
        assert (b / f).read_bytes() == (a.path / f).read_bytes()
    for split in ("train", "val", "test"):
        # the noise-free signals do not depend on the chunking: same trajectories
        # (rk4 on a batch is elementwise per trajectory; 1e-12 allows reordered sums)
        for k in ("x", "u", "x0"):
            np.testing.assert_allclose(a[split][k], whole[split][k], rtol=0, atol=1e-12)
        # measurement noise std 0.01: y - x is the noise (van-der-pol measures y = x)
        resid = a[split]["y"] - a[split]["x"]
        assert 0.005 < resid.std() < 0.02


def test_generated_files_follow_umask(tmp_path, tiny):
    old = os.umask(0o027)
    try:
        out = generate_dataset(tiny, tmp_path / "ds")
    finally:
        os.umask(old)
    assert out.stat().st_mode & 0o777 == 0o750
    for p in out.iterdir():
        assert p.stat().st_mode & 0o777 == 0o640, p.name


def test_manifest_written_last_and_matches_files(tmp_path, tiny):
    out = generate_dataset(tiny, tmp_path / "ds")
    man = json.loads((out / "manifest.json").read_text())
    for fname, info in man["files"].items():
        assert sha256_file(out / fname) == info["sha256"]
        assert (out / fname).stat().st_size == info["bytes"]
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_empty_split_is_written_and_loads(tmp_path, tiny):
    ds = load_dataset(generate_dataset(tiny | {"n_trajectories": 3}, tmp_path / "ds"))
    assert ds.manifest["splits"] == {"train": 3, "val": 0, "test": 0}
    assert ds["val"]["y"].shape == (0, 21, 2) and ds["train"]["y"].shape == (3, 21, 2)


def test_generate_out_below_a_file_is_refused_before_simulating(tmp_path, capsys, tiny):
    (tmp_path / "afile").write_text("x")
    code = main(["generate", str(_recipe_file(tmp_path, tiny)), "--out",
                 str(tmp_path / "afile" / "sub"), "--quiet"])
    assert code == 2
    assert "cannot write there" in capsys.readouterr().err


def test_data_does_not_import_experiments():
    code = ("import sys, torchdnn.data.generate, torchdnn.data.cli, torchdnn.data.recipe; "
            "bad = [m for m in sys.modules if m.startswith('torchdnn.runner')]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
