"""Named experiments and the run contract.

An experiment is a function ``fn(cfg, ctx) -> ExperimentResult`` registered with
:func:`experiment` under a name, with a flat dict of defaults (the keys ``--set`` may
change). :func:`run_experiment` resolves the configuration, runs it and writes into the
output directory:

* ``trajectory.npz``: ``t`` (T,), ``x`` (T, n), ``u`` (T, m), and where they exist ``y``,
  ``x_hat``, ``x_ref``, weight histories ``W1``...; a batch run keeps a batch axis after
  time (T, B, ...);
* ``metrics.json``: flat JSON of named floats;
* ``config.json``: every parameter used, the seed, dtype/device, library version and the
  reconstruction choices (``notes``);
* PNG plots (``ExperimentResult.figures``) and TensorBoard event files (``tb/``) with the
  metrics and the recorded signals as scalars.

Files are written atomically (temporary file + rename).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from torchdnn.io import atomic_save_figure, atomic_save_npz, atomic_write_json, to_numpy

EXPERIMENTS: dict[str, Experiment] = {}


@dataclass
class RunContext:
    """What an experiment gets besides its config: dtype, device, output dir, seed."""

    out: Path
    dtype: torch.dtype = torch.float64
    device: torch.device = torch.device("cpu")
    seed: int = 0
    progress: bool = True


@dataclass
class ExperimentResult:
    """What an experiment returns; see the module docstring for the files it becomes.

    ``trajectory``: arrays (tensors or numpy) by contract name; ``metrics``: named
    floats; ``figures``: ``name -> matplotlib Figure`` saved as ``name.png``; ``notes``:
    reconstruction choices recorded in ``config.json``; ``status``: ``"ok"``,
    ``"diverged"`` (with ``message``) or ``"interrupted"``.
    """

    trajectory: dict[str, Any]
    metrics: dict[str, float]
    figures: dict[str, Any] = field(default_factory=dict)
    notes: dict[str, Any] = field(default_factory=dict)
    status: str = "ok"
    message: str = ""


@dataclass
class Experiment:
    name: str
    fn: Callable[[dict, RunContext], ExperimentResult]
    help: str
    defaults: dict[str, Any]


def experiment(name: str, *, help: str, defaults: Mapping[str, Any]):
    """Register ``fn(cfg, ctx) -> ExperimentResult`` as experiment ``name``."""

    def deco(fn):
        if name in EXPERIMENTS:
            raise ValueError(f"experiment {name!r} registered twice")
        EXPERIMENTS[name] = Experiment(name, fn, help, dict(defaults))
        return fn

    return deco


def get_experiment(name: str) -> Experiment:
    from torchdnn.experiments import load_all

    load_all()
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; known: {sorted(EXPERIMENTS)} "
                         "(see `torchdnn list`)")
    return EXPERIMENTS[name]


def parse_overrides(exp: Experiment, items: list[str] | None) -> dict[str, Any]:
    """``["key=value", ...]`` -> config; values parse as YAML and must match the default's
    type. Unknown keys or bad values raise a ``ValueError`` listing the valid keys."""
    cfg = dict(exp.defaults)
    valid = ", ".join(f"{k}={v!r}" for k, v in exp.defaults.items())
    for item in items or []:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep:
            raise ValueError(f"--set {item!r}: expected key=value; valid keys: {valid}")
        if key not in cfg:
            raise ValueError(f"--set {key}: unknown key for {exp.name!r}; valid keys: {valid}")
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError as exc:
            raise ValueError(f"--set {key}: cannot parse {raw!r}: {exc}") from None
        cfg[key] = _coerce(key, value, exp.defaults[key], valid)
    return cfg


def _coerce(key: str, value: Any, default: Any, valid: str) -> Any:
    if default is None or value is None:
        return value
    kind = type(default)
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if kind is list and isinstance(value, (list, tuple)):
        return list(value)
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise ValueError(f"--set {key}={value!r}: expected {kind.__name__} like the default "
                         f"{default!r}; valid keys: {valid}")
    return value


def _write_tensorboard(logdir: Path, traj: Mapping[str, Any], metrics: Mapping[str, float],
                       figures: Mapping[str, Any], max_points: int = 500) -> None:
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(log_dir=str(logdir))
    try:
        t = to_numpy(traj["t"]) if "t" in traj else None
        if t is not None and t.size:
            stride = max(1, t.shape[0] // max_points)
            for name, arr in traj.items():
                a = to_numpy(arr)
                if name == "t" or a.ndim < 1 or a.shape[0] != t.shape[0]:
                    continue
                a = a.reshape(a.shape[0], -1)
                if a.shape[1] > 12:  # large weight matrices: their norm only
                    a = np.linalg.norm(a, axis=1, keepdims=True)
                    labels = [f"{name}/norm"]
                else:
                    labels = [f"{name}/{j}" for j in range(a.shape[1])]
                for j, label in enumerate(labels):
                    for i in range(0, a.shape[0], stride):
                        if np.isfinite(a[i, j]):
                            writer.add_scalar(label, float(a[i, j]), global_step=i,
                                              walltime=None)
        for k, v in metrics.items():
            if isinstance(v, (int, float)) and math.isfinite(v):
                writer.add_scalar(f"metrics/{k}", float(v), 0)
        for k, fig in figures.items():
            writer.add_figure(k, fig, close=False)
    finally:
        writer.close()


def default_out_dir(name: str) -> Path:
    return Path("runs") / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"


def run_experiment(name: str, *, out: str | Path | None = None,
                   overrides: list[str] | Mapping[str, Any] | None = None,
                   dtype: str = "float64", device: str = "cpu", seed: int | None = None,
                   progress: bool = True) -> tuple[ExperimentResult, Path]:
    """Run experiment ``name`` and write the contract files into ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    exp = get_experiment(name)
    if isinstance(overrides, Mapping):
        cfg = parse_overrides(exp, [f"{k}={json.dumps(v)}" for k, v in overrides.items()])
    else:
        cfg = parse_overrides(exp, overrides)
    if dtype not in ("float32", "float64"):
        raise ValueError(f"--dtype: expected float32 or float64, got {dtype!r}")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: CUDA is not available on this machine")
    seed = int(cfg.get("seed", 0) if seed is None else seed)
    out_dir = Path(out) if out is not None else default_out_dir(name)
    out_dir.mkdir(parents=True, exist_ok=True)
    ctx = RunContext(out_dir, getattr(torch, dtype), dev, seed, progress)
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    start = time.perf_counter()
    result = exp.fn(cfg, ctx)
    wall = time.perf_counter() - start
    from torchdnn import __version__

    config = {"experiment": name, "config": cfg, "seed": seed, "dtype": dtype,
              "device": str(dev), "torchdnn_version": __version__,
              "torch_version": torch.__version__, "notes": result.notes,
              "status": result.status, "message": result.message, "wall_time_s": wall}
    atomic_save_npz(out_dir / "trajectory.npz", result.trajectory)
    metrics = {k: float(v) for k, v in result.metrics.items()}
    atomic_write_json(out_dir / "metrics.json", metrics)
    atomic_write_json(out_dir / "config.json", config)
    for fname, fig in result.figures.items():
        atomic_save_figure(out_dir / f"{fname}.png", fig)
    _write_tensorboard(out_dir / "tb", result.trajectory, metrics, result.figures)
    for fig in result.figures.values():
        plt.close(fig)
    return result, out_dir
