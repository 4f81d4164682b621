"""Hostile conditions for `torchdnn run` and `torchdnn sweep`: SIGTERM (stopped like
Ctrl-C, partial result marked interrupted, exit 143), two runs into one folder at once
(the second refused naming the first; stale locks taken over), a full disk."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time

import pytest

from tests.hostile.signals import ROOT, cli_env, signal_when
from torchdnn.cli import main
from torchdnn.io import lock_path

LONG = ["highgain-observer", "--set", "t_end=400", "--set", "eps=[0.012]", "--quiet"]


def test_sigterm_during_run_keeps_the_partial_trajectory(tmp_path):
    out = tmp_path / "run"
    proc = signal_when(["run", *LONG, "--out", str(out)], lambda: out.is_dir(), delay=2.0)
    assert proc.returncode == 143, proc.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "interrupted" and metrics["partial"] is True
    assert json.loads((out / "config.json").read_text())["status"] == "interrupted"
    assert (out / "trajectory.npz").is_file()
    assert not lock_path(out).exists()


@pytest.mark.slow
def test_sigterm_stops_a_sequential_sweep(tmp_path):
    out = tmp_path / "sw"
    proc = signal_when(["sweep", "highgain-observer", "--grid", "K1=2,3", "--set",
                        "t_end=400", "--set", "eps=[0.012]", "--out", str(out), "--quiet"],
                       lambda: (out / "variant-000").is_dir(), delay=2.0)
    assert proc.returncode == 143, proc.stderr[-3000:]
    rows = json.loads((out / "sweep.json").read_text())["rows"]
    assert [r["status"] for r in rows] == ["interrupted"], rows
    assert json.loads((out / "variant-000" / "metrics.json").read_text())["status"] == \
        "interrupted"


@pytest.mark.slow
def test_sigterm_during_the_pipelines_training(tmp_path):
    """`run pipeline` stopped by SIGTERM inside its Lightning training: exit 143 and
    status interrupted (was: Lightning's exit-0 SystemExit, nothing written)."""
    out = tmp_path / "run"
    sets = ["n_trajectories=8", "horizon=2.0", "max_epochs=2000", "batch_size=4",
            "baselines=[linear]", "tracking=false", "k=8"]
    proc = signal_when(["run", "pipeline", "--out", str(out), "--quiet",
                        *[x for kv in sets for x in ("--set", kv)]],
                       lambda: any(out.rglob("last.ckpt")), delay=1.0, start_timeout=240)
    assert proc.returncode == 143, proc.stderr[-3000:]
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["status"] == "interrupted", cfg
    assert "training stage" in cfg["message"]
    assert json.loads((out / "metrics.json").read_text())["partial"] is True


@pytest.mark.slow
def test_second_run_into_a_busy_folder_is_refused_naming_the_first(tmp_path):
    out = tmp_path / "run"
    first = subprocess.Popen([sys.executable, "-m", "torchdnn.cli", "run", *LONG, "--out",
                              str(out)], cwd=ROOT, env=cli_env(), stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not lock_path(out).exists():
            time.sleep(0.1)
        assert lock_path(out).exists()
        second = subprocess.run([sys.executable, "-m", "torchdnn.cli", "run", *LONG,
                                 "--out", str(out), "--force"], cwd=ROOT, env=cli_env(),
                                capture_output=True, text=True, timeout=120)
        assert second.returncode == 2, second.stderr[-2000:]
        assert f"in use by another run, pid {first.pid} (" in second.stderr
        assert "highgain-observer" in second.stderr
    finally:
        first.kill()
        first.communicate(timeout=60)


def test_stale_lock_of_a_dead_process_is_taken_over(tmp_path, capsys):
    out = tmp_path / "run"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    lock_path(out).write_text(json.dumps({"pid": int(dead.stdout), "command": "gone"}))
    assert main(["run", "highgain-observer", "--set", "t_end=2", "--set", "eps=[0.012]",
                 "--out", str(out), "--quiet"]) == 0
    assert (out / "metrics.json").is_file() and not lock_path(out).exists()


def test_in_process_reruns_into_the_own_folder_are_not_blocked(tmp_path):
    out = tmp_path / "run"
    args = ["run", "highgain-observer", "--set", "t_end=2", "--set", "eps=[0.012]",
            "--out", str(out), "--quiet"]
    assert main(args) == 0
    assert main([*args, "--force"]) == 0


@pytest.mark.slow
def test_disk_full_run_is_one_line_and_not_mistaken_for_a_finished_run(tmp_path):
    """`ulimit -f` 100 KB per file: the trajectory and figures fit, the TensorBoard event
    file does not (its writer thread fails): exit 1, one error line, no traceback, and
    the folder holds no config.json with status ok and no metrics.json."""
    out = tmp_path / "run"
    cmd = textwrap.dedent(f"""\
        ulimit -f 100; exec {sys.executable} -m torchdnn.cli run highgain-observer \
        --set t_end=2 --set 'eps=[0.012]' --out '{out}' --quiet""")
    proc = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=300,
                          cwd=ROOT, env=cli_env())
    assert proc.returncode == 1, (proc.returncode, proc.stderr[-3000:])
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    errors = [ln for ln in proc.stderr.splitlines() if "error" in ln.lower()]
    assert len(errors) == 1 and errors[0].startswith("torchdnn run: error:"), proc.stderr
    assert not (out / "metrics.json").exists()
    cfg = out / "config.json"
    assert not cfg.exists() or json.loads(cfg.read_text()).get("status") != "ok"
    assert not lock_path(out).exists()


def test_write_permission_lost_mid_run(tmp_path, monkeypatch, capsys):
    """The folder turns read-only after the check (simulated: the first contract file
    write fails with EACCES): exit 1, one line, nothing in the folder that looks
    finished."""
    import torchdnn.io as tio

    real = tio.atomic_write_bytes
    out = tmp_path / "run"

    def denied(path, data):
        if os.path.dirname(os.path.abspath(path)) == str(out):
            raise PermissionError(13, "Permission denied", str(path))
        return real(path, data)

    monkeypatch.setattr(tio, "atomic_write_bytes", denied)
    rc = main(["run", "highgain-observer", "--set", "t_end=2", "--set", "eps=[0.012]",
               "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1 and err.startswith("torchdnn run: error:"), err
    assert not (out / "metrics.json").exists()


def test_a_new_nested_folder_is_claimed_too(tmp_path):
    from torchdnn.io import OutputBusyError, claim_output_dir, release_output_dir

    out = tmp_path / "a" / "b" / "run"
    assert claim_output_dir(out)
    try:
        assert lock_path(out).is_file()
        info = json.loads(lock_path(out).read_text())
        assert info["pid"] == os.getpid()
        # another live process's lock (the parent of this test process stands in for it)
        lock_path(out).write_text(json.dumps({"pid": os.getppid(), "command": "other"}))
        from torchdnn.io import _held

        _held.pop(out.resolve())
        with pytest.raises(OutputBusyError, match=f"pid {os.getppid()} \\(other\\)"):
            claim_output_dir(out)
    finally:
        release_output_dir(out)
        lock_path(out).unlink(missing_ok=True)
