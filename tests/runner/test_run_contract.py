"""The run contract: it checks its destination before computing, keeps a result it could
not write, treats a documented divergence as a result, marks interrupted runs partial;
every file written follows the umask."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from torchdnn.cli import main
from torchdnn.io import atomic_save_npz, atomic_write_json
from torchdnn.runner import base as exp_base
from torchdnn.runner.base import (
    EXPERIMENTS,
    ExperimentResult,
    default_out_dir,
    experiment,
    run_experiment,
)

# ------------------------------------------------------------------------ run contract

CALLS: list[dict] = []


@pytest.fixture
def toy():
    """A tiny registered experiment (removed afterwards): counts its calls, can diverge,
    be interrupted, and draws one figure."""

    @experiment("_toy-hardening", help="toy", defaults={"t_end": 1.0, "mode": "ok"},
                key_help={"mode": "ok, diverge, interrupt or partial (-)"})
    def _toy(cfg, ctx):
        import matplotlib.pyplot as plt

        CALLS.append(cfg)
        if cfg["mode"] == "interrupt":
            raise KeyboardInterrupt
        t = np.linspace(0, cfg["t_end"], 11)
        fig, ax = plt.subplots()
        ax.plot(t, t)
        status = {"diverge": "diverged", "partial": "interrupted"}.get(cfg["mode"], "ok")
        message = {"diverged": "diverged at t = 1 s (documented)",
                   "interrupted": "interrupted at t = 0.5 s"}.get(status, "")
        return ExperimentResult({"t": t, "x": t[:, None]}, {"x_end": float(t[-1])},
                                {"line": fig}, {}, status, message)

    CALLS.clear()
    yield "_toy-hardening"
    EXPERIMENTS.pop("_toy-hardening", None)


def _run(name, out, *extra):
    return main(["run", name, "--out", str(out), "--quiet", *extra])


def test_out_is_checked_before_computing(toy, tmp_path, capsys):
    a_file = tmp_path / "file"
    a_file.write_text("keep")
    assert _run(toy, a_file) == 2
    assert "not a folder" in capsys.readouterr().err
    assert _run(toy, "/proc/nope") == 2
    assert "cannot write there" in capsys.readouterr().err
    traj_dir = tmp_path / "t"
    (traj_dir / "trajectory.npz").mkdir(parents=True)
    assert _run(toy, traj_dir, "--force") == 2
    assert "trajectory.npz exists and is not a file" in capsys.readouterr().err
    assert CALLS == []  # nothing was computed
    assert a_file.read_text() == "keep"


def test_non_empty_out_refused_unless_force(toy, tmp_path, capsys):
    out = tmp_path / "run"
    assert _run(toy, out) == 0
    old_events = sorted((out / "tb").glob("events.out.tfevents*"))
    (out / "mine.txt").write_text("keep")
    assert _run(toy, out, "--set", "t_end=2") == 2
    assert "not empty" in capsys.readouterr().err and len(CALLS) == 1
    assert json.loads((out / "metrics.json").read_text()) == {"x_end": 1.0}
    assert _run(toy, out, "--set", "t_end=2", "--force") == 0
    assert json.loads((out / "metrics.json").read_text()) == {"x_end": 2.0}
    assert (out / "mine.txt").read_text() == "keep"
    new_events = sorted((out / "tb").glob("events.out.tfevents*"))
    assert len(new_events) == 1 and not set(new_events) & set(old_events)  # no mixed logs


def test_write_failure_keeps_the_result_and_says_where(toy, tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    real = exp_base.atomic_write_json

    def full_disk(path, obj):
        if str(path).startswith(str(out)):
            raise OSError(28, "No space left on device")
        return real(path, obj)

    monkeypatch.setattr(exp_base, "atomic_write_json", full_disk)
    from torchdnn.runner.base import RunWriteError

    with pytest.raises(RunWriteError, match="No space left on device") as info:
        run_experiment(toy, out=out, progress=False)
    saved = info.value.saved_to
    assert saved is not None and str(saved) in str(info.value)
    assert json.loads((saved / "metrics.json").read_text()) == {"x_end": 1.0}
    assert np.load(saved / "trajectory.npz")["x"].shape == (11, 1)
    assert (saved / "line.png").is_file()
    assert _run(toy, tmp_path / "run2") == 1
    err = capsys.readouterr().err
    assert "the computed result was saved to" in err


def test_documented_divergence_is_a_result(toy, tmp_path, capsys):
    assert _run(toy, tmp_path / "a", "--set", "mode=diverge") == 0
    assert "status: diverged" in capsys.readouterr().err
    assert json.loads((tmp_path / "a" / "config.json").read_text())["status"] == "diverged"
    assert _run(toy, tmp_path / "b", "--set", "mode=diverge", "--fail-on-divergence") == 1


def test_delay_openloop_longer_horizon_exits_0_diverged(tmp_path, capsys):
    """The issue's probe: `run delay-openloop --set t_end=5` (documented divergence)."""
    assert _run("delay-openloop", tmp_path / "d", "--set", "t_end=5") == 0
    assert "status: diverged" in capsys.readouterr().err
    assert json.loads((tmp_path / "d" / "config.json").read_text())["status"] == "diverged"


def test_ctrl_c_in_experiment_exits_130_without_empty_folder(toy, tmp_path, capsys):
    out = tmp_path / "run"
    assert _run(toy, out, "--set", "mode=interrupt") == 130
    assert "interrupted" in capsys.readouterr().err
    assert not out.exists()


def test_interrupted_run_marks_its_metrics_partial(toy, tmp_path, capsys):
    """An experiment stopped by Ctrl-C after computing some metrics: exit 130, the status
    is said before any number, and metrics.json nests them as partial (no flat floats that
    would read as a result)."""
    out = tmp_path / "run"
    assert _run(toy, out, "--set", "mode=partial") == 130
    cap = capsys.readouterr()
    assert "status: interrupted" in cap.err
    assert "PARTIAL metrics" in cap.out and cap.out.index("PARTIAL") < cap.out.index("x_end")
    saved = json.loads((out / "metrics.json").read_text())
    assert saved == {"status": "interrupted", "partial": True,
                     "message": "interrupted at t = 0.5 s", "partial_metrics": {"x_end": 1.0}}


def test_seed_flag_is_the_seed_the_experiment_reads(tmp_path):
    """``--seed 7`` reaches the config key the experiments draw their noise from (it was
    recorded in config.json while the noise used the default seed 0)."""
    seen = []

    @experiment("_toy-seed", help="toy", defaults={"seed": 0}, key_help={"seed": "(-)"})
    def _toy(cfg, ctx):
        seen.append((cfg["seed"], ctx.seed))
        return ExperimentResult({"t": np.zeros(1)}, {"s": float(cfg["seed"])})

    try:
        run_experiment("_toy-seed", out=tmp_path / "a", seed=7, progress=False)
        run_experiment("_toy-seed", out=tmp_path / "b", overrides=["seed=3"], progress=False)
        run_experiment("_toy-seed", out=tmp_path / "c", overrides=["seed=5"], seed=5,
                       progress=False)
        assert seen == [(7, 7), (3, 3), (5, 5)]
        cfg = json.loads((tmp_path / "a" / "config.json").read_text())
        assert cfg["seed"] == 7 and cfg["config"]["seed"] == 7
        with pytest.raises(ValueError, match="--seed 7 and --set seed=3 disagree"):
            run_experiment("_toy-seed", out=tmp_path / "d", overrides=["seed=3"], seed=7)
        with pytest.raises(ValueError, match="--seed: expected an integer"):
            run_experiment("_toy-seed", out=tmp_path / "e", seed=-1)
    finally:
        EXPERIMENTS.pop("_toy-seed", None)


def test_default_out_dir_is_fresh(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    first = default_out_dir("x")
    first.mkdir(parents=True)
    second = default_out_dir("x")
    assert second != first and not second.exists()


# ------------------------------------------------------------------------------ umask

def test_every_written_file_follows_the_umask(toy, tmp_path):
    old = os.umask(0o027)
    try:
        atomic_write_json(tmp_path / "a.json", {"x": 1})
        atomic_save_npz(tmp_path / "b.npz", {"x": np.zeros(2)})
        _, out = run_experiment(toy, out=tmp_path / "run", progress=False)
    finally:
        os.umask(old)
    # before: the atomic writer's mkstemp file kept its -rw------- mode
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o640
    assert (tmp_path / "b.npz").stat().st_mode & 0o777 == 0o640
    files = [p for p in out.rglob("*") if p.is_file()]
    assert len(files) >= 5
    for p in files:
        assert p.stat().st_mode & 0o777 == 0o640, p
    for d in [out, *(p for p in out.rglob("*") if p.is_dir())]:
        assert d.stat().st_mode & 0o777 == 0o750, d
