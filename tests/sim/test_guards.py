"""Simulation guards: one interrupt path (the first interrupted simulate stops the
experiment or sweep, partial files, exit 130), a step-check hook, the memory estimate,
the adaptive right-hand-side budget, sweeps that fail at variant k."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from torchdnn.cli import main
from torchdnn.observers.high_gain import HighGainObserver
from torchdnn.plants import TwoLinkArm
from torchdnn.runner.base import EXPERIMENTS, ExperimentResult, experiment
from torchdnn.sim import ClosedLoop, Component, SimulationDiverged, guards, simulate
from torchdnn.sim.guards import SimulationInterrupted, UnstableStepError


class Decay(Component):
    """x' = -x, x(0) = 1; raises KeyboardInterrupt (a stand-in for Ctrl-C) in its
    derivative once t > ``stop_at`` (s)."""

    def __init__(self, stop_at: float = float("inf")):
        super().__init__()
        self.stop_at = stop_at
        self.state_shapes = {"x": (1,)}

    def initial_state(self, batch, dtype, device):
        return {"x": torch.ones(batch, 1, dtype=dtype, device=device)}

    def derivatives(self, t, state, inputs):
        if float(t) > self.stop_at:
            raise KeyboardInterrupt
        return {"x": -state["x"]}


RUNS: list[str] = []


@pytest.fixture
def toy():
    """Registered experiment (removed afterwards) running three simulations; the one
    named by ``interrupt`` (0: none) is interrupted at t = 0.5 s; ``fail_at`` raises
    a RuntimeError (or, ``fail_kind=value``, a ValueError) instead; metric names carry
    ``mode``."""

    @experiment("_toy-guards", help="toy", defaults={"interrupt": 0, "fail_at": 0,
                                                     "fail_kind": "runtime", "mode": "a"})
    def _toy(cfg, ctx):
        ends = {}
        for k in (1, 2, 3):
            if cfg["fail_at"] == k:
                if cfg["fail_kind"] == "interrupt":  # Ctrl-C between two simulations
                    raise KeyboardInterrupt
                raise (ValueError if cfg["fail_kind"] == "value" else RuntimeError)(
                    f"variant breaks in run {k}")
            loop = ClosedLoop({"p": Decay(0.5 if cfg["interrupt"] == k else float("inf"))})
            tr = simulate(loop, (0.0, 1.0), 0.01, compile=False, progress=False)
            RUNS.append(f"{k}:{tr.status}")
            ends[f"x_end_{cfg['mode']}_{k}"] = float(tr["p.x"][-1, 0, 0])
        return ExperimentResult({"t": np.zeros(1)}, ends, status="ok")

    RUNS.clear()
    yield "_toy-guards"
    EXPERIMENTS.pop("_toy-guards", None)


# ---------------------------------------------------------------------- interrupts
def test_first_interrupted_simulate_stops_the_experiment(toy, tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["run", toy, "--out", str(out), "--quiet", "--set", "interrupt=2"])
    err = capsys.readouterr().err
    assert code == 130, err
    assert RUNS == ["1:ok"]  # run 2 raised, run 3 never started (before: exit 0, all 3 ran)
    assert "status: interrupted" in err and "simulation 2 of the run" in err
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["status"] == "interrupted" and saved["partial"] is True
    assert saved["partial_metrics"] == {}
    assert json.loads((out / "config.json").read_text())["status"] == "interrupted"
    with np.load(out / "trajectory.npz") as z:
        t, x = z["t"], z["p.x"]
    assert 0.4 < t[-1] <= 0.5 + 1e-12 and x.shape == (len(t), 1)
    np.testing.assert_allclose(x[:, 0], np.exp(-t), rtol=1e-9)  # rk4 at dt = 0.01


def test_interrupt_outside_a_simulation_saves_the_last_finished_one(toy, tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["run", toy, "--out", str(out), "--quiet", "--set", "fail_at=3",
                 "--set", "fail_kind=interrupt"])
    err = capsys.readouterr().err
    assert code == 130, err
    assert RUNS == ["1:ok", "2:ok"] and "after simulation 2 of the run" in err
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["status"] == "interrupted" and saved["partial_metrics"] == {}
    with np.load(out / "trajectory.npz") as z:
        t, x = z["t"], z["p.x"]
    assert t[-1] == pytest.approx(1.0) and x.shape == (len(t), 1)  # run 2, complete
    # Ctrl-C before any simulation finished: nothing to save, no folder
    assert main(["run", toy, "--out", str(tmp_path / "none"), "--quiet", "--set", "fail_at=1",
                 "--set", "fail_kind=interrupt"]) == 130
    assert not (tmp_path / "none").exists()


def test_library_use_keeps_returning_the_partial_trajectory():
    tr = simulate(ClosedLoop({"p": Decay(0.5)}), (0.0, 1.0), 0.01, compile=False,
                  progress=False)
    assert tr.status == "interrupted" and 0.4 < float(tr.t[-1]) <= 0.5 + 1e-12
    with guards.stop_on_interrupt(), pytest.raises(SimulationInterrupted) as info:
        simulate(ClosedLoop({"p": Decay(0.5)}), (0.0, 1.0), 0.01, compile=False,
                 progress=False)
    assert info.value.run_index == 1 and info.value.trajectory.status == "interrupted"


def test_interrupt_in_a_real_experiment_warm_up(tmp_path, monkeypatch, capsys):
    """robot-pd-observer-rbf interrupted before its transient ends (before: a raw
    traceback from the metrics of an empty window, no folder) writes the partial
    folder, exit 130."""
    from torchdnn.sim.recording import Recorder as _Recorder

    made, add = [], _Recorder.add

    def add_or_interrupt(self, t, *args, **kw):
        if self is made[0] and len(self.t) >= 3:
            raise KeyboardInterrupt
        return add(self, t, *args, **kw)

    init = _Recorder.__init__

    def counting_init(self, loop):
        init(self, loop)
        made.append(self)

    monkeypatch.setattr(_Recorder, "__init__", counting_init)
    monkeypatch.setattr(_Recorder, "add", add_or_interrupt)
    out = tmp_path / "r"
    code = main(["run", "robot-pd-observer-rbf", "--out", str(out), "--quiet",
                 "--set", "t_end=0.2", "--set", "transient=0.1"])
    err = capsys.readouterr().err
    assert code == 130, err
    assert len(made) == 1  # nothing ran after the interrupted simulation
    assert json.loads((out / "metrics.json").read_text())["status"] == "interrupted"


def test_sweep_stops_at_the_interrupted_variant(toy, tmp_path, capsys):
    out = tmp_path / "sw"
    code = main(["sweep", toy, "--grid", "interrupt=0,1,3", "--out", str(out), "--quiet"])
    assert code == 130, capsys.readouterr().err
    rows = json.loads((out / "sweep.json").read_text())["rows"]
    assert [r["status"] for r in rows] == ["ok", "interrupted"]  # variant 2 never ran
    assert "simulation 1" in rows[1]["error"]
    assert not (out / "variant-002").exists()
    assert RUNS == ["1:ok", "2:ok", "3:ok"]


def test_interrupted_batched_sweep_exits_130(toy, tmp_path, capsys):
    from torchdnn.runner.sweep import BATCHED, batched_sweep

    @batched_sweep(toy, keys=("mode",))
    def _batch(cfg, variants, ctx):  # one simulation for all variants, interrupted
        tr = simulate(ClosedLoop({"p": Decay(0.5)}), (0.0, 1.0), 0.01, batch=len(variants),
                      compile=False, progress=False)
        return [{"x_end": float(tr["p.x"][-1, i, 0])} for i in range(len(variants))], \
            ["ok"] * len(variants)  # before: metrics of the partial run, exit 0

    try:
        out = tmp_path / "sw"
        code = main(["sweep", toy, "--grid", "mode=a,b", "--out", str(out), "--quiet"])
        assert code == 130 and "interrupted in the batch" in capsys.readouterr().err
        rows = json.loads((out / "sweep.json").read_text())["rows"]
        assert [r["status"] for r in rows] == ["interrupted"] * 2
    finally:
        BATCHED.pop(toy, None)


def test_real_sigint_stops_a_sequential_sweep(tmp_path):
    """A real SIGINT during variant 0's simulation: exit 130, sweep.json with that
    variant interrupted, variant 1 never started."""
    out = tmp_path / "sw"
    proc = subprocess.Popen(
        [sys.executable, "-m", "torchdnn.cli", "sweep", "highgain-observer", "--grid",
         "K1=2,3", "--set", "t_end=400", "--set", "eps=[0.012]", "--out", str(out),
         "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 90  # the variant's folder exists once its run has begun
    while time.time() < deadline and not (out / "variant-000").is_dir():
        time.sleep(0.1)
    time.sleep(1.5)  # inside the simulation (its trace takes milliseconds)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=90)
    assert proc.returncode == 130, err
    rows = json.loads((out / "sweep.json").read_text())["rows"]
    assert [r["status"] for r in rows] == ["interrupted"], rows
    assert not (out / "variant-001").exists()
    metrics = json.loads((out / "variant-000" / "metrics.json").read_text())
    assert metrics["status"] == "interrupted"


# ---------------------------------------------------------------------- failing sweeps
@pytest.mark.parametrize("kind, code", [("runtime", 1), ("value", 2)])
def test_sweep_failing_at_variant_k_writes_what_finished(toy, tmp_path, capsys, kind, code):
    out = tmp_path / "sw"
    rc = main(["sweep", toy, "--grid", "fail_at=0,2,3", "--set", f"fail_kind={kind}",
               "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == code and "variant 1 (fail_at=2) failed" in err and "1 variant(s)" in err
    rows = json.loads((out / "sweep.json").read_text())["rows"]
    assert [r["status"] for r in rows] == ["ok", "failed"]
    assert "variant breaks in run 2" in rows[1]["error"]
    assert (out / "sweep.md").is_file()


def test_sweep_table_keeps_columns_named_after_the_swept_value(toy, tmp_path, capsys):
    out = tmp_path / "sw"
    assert main(["sweep", toy, "--grid", "mode=a,b", "--out", str(out), "--quiet"]) == 0
    table = (out / "sweep.md").read_text()
    head, _, first, second = table.splitlines()[:4]
    assert "x_end_{mode}_1" in head
    value = f"{np.exp(-1.0):.4g}"
    assert first.count(value) == 3 and second.count(value) == 3  # before: empty cells


# ---------------------------------------------------------------------- step check
def test_simulate_asks_each_component_for_its_step_check():
    loop = ClosedLoop({"plant": TwoLinkArm(),
                       "hgo": HighGainObserver(2, eps=0.003, y_index=(0, 1))},
                      {"hgo.y": "plant.x"})
    # before: status "ok" with x_hat ~ 5e7
    with pytest.raises(UnstableStepError, match=r"'hgo'.*dt = 0.01 s.*eps = 0.003.*"
                                                r"dt <= 0.00836 s"):
        simulate(loop, (0.0, 0.5), 0.01, progress=False)
    assert Component().step_check(0.01, "rk4") is None  # the default: no check
    assert loop.blocks["hgo"].step_check(0.008, "rk4") is None
    assert loop.blocks["hgo"].step_check(0.01, "dopri5") is None  # adaptive: not checked


# ---------------------------------------------------------------------- memory
def test_a_batch_that_would_not_fit_is_refused_up_front():
    loop = ClosedLoop({"plant": TwoLinkArm()})
    start = time.perf_counter()
    with pytest.raises(MemoryError, match=r"batch=1000000000: the run needs at least "
                                          r"596 GiB .* GiB are available") as info:
        simulate(loop, (0.0, 0.1), 0.01, batch=10**9, progress=False)
    assert isinstance(info.value, ValueError)  # the CLI's "bad argument": exit 2
    assert time.perf_counter() - start < 5.0  # nothing was allocated
    # 8 bytes x 1e9 x 4 states x (12 records + 4 stages + 4 temporaries)
    assert guards.run_bytes(loop, 10**9, 10, 1, 0.01, 8, 4) == 8 * 10**9 * 4 * 20
    assert guards.available_memory(torch.device("cpu")) > 0


# ---------------------------------------------------------------------- adaptive budget
def test_adaptive_solver_stops_on_its_budget_and_keeps_what_was_computed():
    loop = ClosedLoop({"plant": TwoLinkArm(friction="exact")})  # the arm at rest
    start = time.perf_counter()
    with pytest.raises(SimulationDiverged, match=r"adaptive solver 'dopri5' took \d+ "
                                                 r"right-hand sides.*fixed-step method"):
        simulate(loop, (0.0, 0.02), 1e-3, method="dopri5", progress=False)
    assert time.perf_counter() - start < 30.0  # before: > 40 s
    tr = simulate(loop, (0.0, 0.02), 1e-3, method="dopri5", progress=False,
                  on_divergence="return", options={"max_rhs_calls": 3000})
    assert tr.status == "diverged" and "max_rhs_calls=3000" in tr.message
    assert float(tr.t[0]) == 0.0 and torch.isfinite(tr["plant.x"]).all()
    with pytest.raises(ValueError, match=r"max_rhs_calls"):
        simulate(loop, (0.0, 0.02), 1e-3, method="dopri5", options={"max_rhs_calls": 0})


def test_budget_projection():
    b = guards.AdaptiveBudget("dopri5", 0.0, 1.0, max_rhs_calls=10_000)
    for k in range(guards.PROJECT_AFTER):  # 1e-3 s per call: 1000 calls for the horizon
        b.charge(1e-3 * k)
    assert b.exceeded == ""
    slow = guards.AdaptiveBudget("dopri5", 0.0, 1.0, max_rhs_calls=10_000)
    with pytest.raises(guards.StepBudgetExceeded, match=r"~1e\+06 > max_rhs_calls=10000"):
        for k in range(guards.PROJECT_AFTER):  # 1e-6 s per call: 1e6 calls
            slow.charge(1e-6 * (k + 1))


# ---------------------------------------------------------------------- bad inputs
def test_nan_gain_does_not_silently_turn_the_delay_term_off():
    from torchdnn.observers import DNNObserver

    with pytest.raises(ValueError, match=r"L2: expected finite gains"):
        DNNObserver(2, [[1.0, 0.0]], m=2, L1=[1.0, 1.0], L2=[0.0, float("nan")], h=0.2)


def test_column_fractions_and_flows_are_checked():
    from torchdnn.plants import DistillationColumn

    with pytest.raises(ValueError, match=r"x0: the 5 mole fractions of each stage must sum "
                                         r"to 1; stage 1 of sample 0 sums to 2.5"):
        DistillationColumn(x0=[0.5] * 75)
    with pytest.raises(ValueError, match=r"R_L \(u_nominal\): expected a finite flow > 0"):
        DistillationColumn(u_nominal=(-4.0, 3.5))
    with pytest.raises(ValueError, match=r"V_f \(feed_nominal\)"):
        DistillationColumn(feed_nominal=(2.0, float("nan")))


@pytest.mark.parametrize("argv, code, said", [
    # the config schema refuses it first (the plant's own check is tested above)
    (["run", "column-openloop", "--set", "R_L=-4"], 2, "R_L: expected > 0, got -4.0"),
    (["run", "highgain-observer", "--set", "method=dopri5"], 2,
     "method: expected one of euler, heun, rk4, got dopri5"),
    (["run", "highgain-observer", "--set", "dt="], 2, "--set dt=: empty value"),
    (["run", "highgain-observer", "--device", "tpu"], 2, "--device 'tpu': expected cpu"),
    (["sweep", "highgain-observer", "--grid", "K1=2,3", "--device", "tpu"], 2,
     "--device 'tpu'"),
    (["sweep", "highgain-observer", "--grid", "K1=2,3", "--out", "/proc/x"], 2,
     "--out '/proc/x': cannot write there"),
])
def test_cli_refuses_before_work_in_one_line(tmp_path, capsys, argv, code, said):
    extra = [] if "--out" in argv else ["--out", str(tmp_path / "o")]
    start = time.perf_counter()
    assert main([*argv, *extra, "--quiet"]) == code
    err = capsys.readouterr().err.strip()
    assert said in err and len(err.splitlines()) == 1, err
    assert time.perf_counter() - start < 10.0  # refused before simulating
    assert not (tmp_path / "o").exists()


TWO = {"name": "two", "plant": "van-der-pol", "params": {"a": 0.0},
       "x0": {"low": [-1.5, -1.5], "high": [1.5, 1.5]}, "horizon": 2.0, "dt": 0.02,
       "sample_period": 0.1, "noise_std": 0.0,
       "excitation": [{"kind": "sines", "amplitude": 0.5, "n_sines": 2, "freq": [0.1, 0.5]}],
       "n_trajectories": 2, "split": {"train": 0.5, "val": 0.25, "test": 0.25}, "seed": 1}


def _train_yaml(tmp_path, recipe, **train):
    import yaml

    from torchdnn.data.generate import generate_dataset

    ds = generate_dataset(recipe, tmp_path / "ds")
    cfg = {"dataset": {"dir": str(ds)}, "out": str(tmp_path / "out"),
           "model": {"kind": "multilayer", "k": 4, "A": -2.0},
           "windows": {"length": 10, "stride": 5, "batch_size": 8},
           "train": {"lr": 0.05, "patience": 0, "figure_every": 0, "max_epochs": 2,
                     "accelerator": "cpu"} | train, "eval": {"baselines": ["linear"]}}
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return str(path)


def test_training_refuses_empty_splits_before_work(tmp_path, capsys):
    cfg = _train_yaml(tmp_path, TWO)  # 2 trajectories: floor(0.25 x 2) = 0 val and test
    assert main(["train", cfg, "--quiet", "--eval"]) == 2  # before: a raw IndexError
    assert "the test split is empty" in capsys.readouterr().err
    assert main(["train", cfg, "--quiet"]) == 2  # before: trained with no val/loss at all
    assert "the val split is empty" in capsys.readouterr().err
    assert not (tmp_path / "out" / "dnn" / "model.pt").exists()


def test_resume_with_fewer_epochs_than_the_checkpoint(tmp_path, capsys):
    cfg = _train_yaml(tmp_path, TWO | {"n_trajectories": 8})
    assert main(["train", cfg, "--quiet"]) == 0
    capsys.readouterr()
    code = main(["train", cfg, "--quiet", "--resume", "last", "--set", "train.max_epochs=1"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err  # before: Lightning's traceback
    assert "train.max_epochs=1: the checkpoint" in err and "already run 2 epochs" in err
    assert main(["train", cfg, "--quiet", "--set", "train.lr="]) == 2
    assert "--set train.lr=: empty value" in capsys.readouterr().err


def test_robot_observer_check_refuses_an_adaptive_method():
    """Below the schema (library callers of the robot loops): adaptive methods refused."""
    from torchdnn.observers import HighGainObserver
    from torchdnn.studies.robot.arm_setup import check_observer_steps

    with pytest.raises(ValueError, match=r"method='dopri5': expected a fixed-step method"):
        check_observer_steps({"o": HighGainObserver(2, eps=0.003)}, 1e-3, "dopri5")
    assert check_observer_steps({"o": HighGainObserver(2, eps=0.003)}, 1e-3, "rk4")["o"] < 1
