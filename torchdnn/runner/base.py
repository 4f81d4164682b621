"""Named experiments and the run contract.

An experiment is a function ``fn(cfg, ctx) -> ExperimentResult`` registered with
:func:`experiment` under a name, with a flat dict of defaults (the keys ``--set`` may
change). :func:`run_experiment` resolves the configuration, runs it and writes into the
output directory:

* ``trajectory.npz``: ``t`` (T,), ``x`` (T, n), ``u`` (T, m), and where they exist ``y``,
  ``x_hat``, ``x_ref``, weight histories ``W1``...; a batch run keeps a batch axis after
  time (T, B, ...);
* ``metrics.json``: flat JSON of named floats; for an interrupted run (Ctrl-C) the
  metrics computed so far are nested as ``{"status": "interrupted", "partial": true,
  "message": ..., "partial_metrics": {...}}``, so that nothing reads them as a result.
  The first interrupted ``simulate`` stops the whole experiment (it raises
  :class:`~torchdnn.sim.guards.SimulationInterrupted` inside :func:`run_experiment`);
  ``trajectory.npz`` then holds ``t`` and that simulation's signals by loop name
  (``"plant.x"``...) up to the interrupt;
* ``config.json``: every parameter used, the seed, dtype/device, library version and the
  reconstruction choices (``notes``); ``unread_keys``: the config keys the run never read
  (:class:`~torchdnn.runner.config_reads.RecordedConfig`; a key the user set among
  them warns that it had no effect);
* PNG plots (``ExperimentResult.figures``) and TensorBoard event files (``tb/``) with the
  metrics and the recorded signals as scalars.

Files are written atomically (temporary file + rename).
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchdnn import yaml_loader
from torchdnn.io import (
    atomic_save_figure,
    atomic_save_npz,
    atomic_write_json,
    prepare_output_dir,
    umask,
)
from torchdnn.runner.config_reads import RecordedConfig, given_keys, report_unread
from torchdnn.runner.schema_rules import Cross, Rule
from torchdnn.runner.schema_tables import EXPERIMENT_CROSS, EXPERIMENT_RULES
from torchdnn.runner.tensorboard_log import write_tensorboard
from torchdnn.validation import excerpt

EXPERIMENTS: dict[str, Experiment] = {}


@dataclass
class RunContext:
    """What an experiment gets besides its config: dtype, device, output dir, seed;
    ``force``: the user allowed replacing what an earlier run left in ``out`` (e.g. a
    dataset folder of another recipe)."""

    out: Path
    dtype: torch.dtype = torch.float64
    device: torch.device = torch.device("cpu")
    seed: int = 0
    progress: bool = True
    force: bool = False

    def simulate(self, loop, cfg: Mapping[str, Any], **overrides: Any):
        """:func:`torchdnn.sim.simulate` with the simulator keys every experiment shares:
        ``t_span = (0, cfg["t_end"])``, ``dt = cfg["dt"]`` and, where ``cfg`` has them,
        ``method``, ``compile`` and ``record_every``; the context's ``progress``,
        ``dtype`` and ``device``; a divergence returned as a result
        (``on_divergence="return"``). ``overrides`` (any :func:`simulate` argument,
        ``t_span`` and ``dt`` included) win over all of these; a key given there is not
        read from ``cfg``."""
        from torchdnn.sim import simulate

        # convert=True: the experiment built the loop's modules itself (in float64), and
        # ``--dtype`` / ``--device`` move them
        kw: dict[str, Any] = {"progress": self.progress, "dtype": self.dtype,
                              "device": self.device, "on_divergence": "return",
                              "convert": True}
        for key in SIMULATOR_KEYS:
            if key not in overrides and key in cfg:
                kw[key] = cfg[key]
        kw |= overrides
        t_span = kw.pop("t_span") if "t_span" in kw else (0.0, cfg["t_end"])
        dt = kw.pop("dt") if "dt" in kw else cfg["dt"]
        return simulate(loop, t_span, dt, **kw)


#: config keys :meth:`RunContext.simulate` passes on to the simulator when present
SIMULATOR_KEYS = ("method", "compile", "record_every")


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
    key_help: dict[str, str] = field(default_factory=dict)
    metric_units: dict[str, str] = field(default_factory=dict)

    def unit(self, metric: str) -> str | None:
        """Unit of metric ``metric``: the first ``metric_units`` pattern (``fnmatch``, e.g.
        ``"rms_*"``) that matches it, else the shared :data:`COMMON_METRIC_UNITS`, else
        None (unknown)."""
        from fnmatch import fnmatchcase

        for table in (self.metric_units, COMMON_METRIC_UNITS):
            for pattern, unit in table.items():
                if fnmatchcase(metric, pattern):
                    return unit
        return None

    def check(self, cfg: Mapping[str, Any]) -> None:
        """Validate ``cfg`` as a whole against the schema (types, ranges, choices,
        cross-key rules; :mod:`torchdnn.runner.schema`): one ``ValueError`` lists
        every violation."""
        from torchdnn.runner.schema import check_config

        check_config(self.name, self.defaults, cfg)

    def describe(self, key: str) -> str:
        """One line on config key ``key`` with its unit: the experiment's own ``key_help``,
        else the shared :data:`COMMON_KEY_HELP`, else a placeholder (never an error)."""
        return self.key_help.get(key) or COMMON_KEY_HELP.get(key) or "(no description)"


# Keys that mean the same in every experiment that has them; an experiment's own
# ``key_help`` takes precedence.
COMMON_KEY_HELP: dict[str, str] = {
    "t_end": "simulated horizon (s)",
    "dt": "integration step (s)",
    "method": "integration method: euler, heun, rk4 or a torchdiffeq method (-)",
    "record_every": "record one sample every this many steps (steps)",
    "transient": "initial interval left out of the error metrics (s)",
    "compile": "stepping: trace (TorchScript trace of one step, default), false (eager), "
               "true (torch.compile) or auto (trace, then torch.compile when it pays) (-)",
    "seed": "random seed (-)",
    "x0": "initial plant state (plant state units)",
    "x_hat0": "initial identifier state x_hat(0) (plant state units)",
    "baselines": "also run the comparison controllers/models (bool)",
    "progress_bar": "show a progress bar (bool)",
}


#: units of metric names that mean the same everywhere (``fnmatch`` patterns)
COMMON_METRIC_UNITS: dict[str, str] = {
    "*wall_s": "s", "run_s": "s", "*_time": "s", "*_time_s": "s", "*_fraction": "-",
    "fraction_*": "-",
}


def experiment(name: str, *, help: str, defaults: Mapping[str, Any],
               key_help: Mapping[str, str] | None = None,
               metric_units: Mapping[str, str] | None = None,
               rules: Mapping[str, Rule] | None = None, cross: Sequence[Cross] = ()):
    """Register ``fn(cfg, ctx) -> ExperimentResult`` as experiment ``name``.

    ``key_help`` (optional): ``{key: "one line (unit)"}`` shown by ``--show-config``;
    keys without one fall back to :data:`COMMON_KEY_HELP` (``tests/cli/test_help.py``
    checks that every key has a description and no entry names a missing key).
    ``metric_units`` (optional): ``{pattern: unit}`` of the metrics (``fnmatch``
    patterns, first match wins), shown on sweep plots. ``rules``: ``{key: Rule}``, the
    keys' own ranges and choices (they take precedence over the rules shared by key name,
    :data:`~torchdnn.runner.schema_tables.COMMON_RULES`); ``cross``: the experiment's own
    cross-key rules (besides the shared
    :data:`~torchdnn.runner.schema_tables.COMMON_CROSS`); :mod:`torchdnn.runner.schema`
    checks them (``tests/runner/test_schema.py`` checks that every experiment has
    rules)."""

    def deco(fn):
        if name in EXPERIMENTS:
            raise ValueError(f"experiment {name!r} registered twice")
        EXPERIMENTS[name] = Experiment(name, fn, help, dict(defaults), dict(key_help or {}),
                                       dict(metric_units or {}))
        if rules is not None:
            EXPERIMENT_RULES[name] = dict(rules)
        if cross:
            EXPERIMENT_CROSS[name] = tuple(cross)
        return fn

    return deco


def get_experiment(name: str) -> Experiment:
    from torchdnn.runner import load_all

    load_all()
    if name not in EXPERIMENTS:
        import difflib

        close = difflib.get_close_matches(name, list(EXPERIMENTS), n=3, cutoff=0.5)
        hint = f"did you mean {' or '.join(repr(c) for c in close)}? " if close else ""
        raise ValueError(f"unknown experiment {name!r}; {hint}known: {sorted(EXPERIMENTS)} "
                         "(see `torchdnn list`)")
    return EXPERIMENTS[name]


def format_config(exp: Experiment) -> str:
    """``--show-config``: one line per key, ``key = default  [accepted]  # what it is
    (unit)``, ``accepted`` being the key's range or choices in the schema."""
    from torchdnn.runner.schema import describe

    rows = [(f"{k} = {json.dumps(v, default=str)}",
             f"[{describe(exp.name, exp.defaults, k)}]".replace("[]", ""), exp.describe(k))
            for k, v in exp.defaults.items()]
    width = max((len(a) for a, _, _ in rows), default=0) + 2
    ranges = min(max((len(b) for _, b, _ in rows), default=0), 30)  # long lists overflow
    lines = [f"{exp.name}: {exp.help}", "(change a key with --set KEY=VALUE)"]
    for assign, accepted, text in rows:
        lines.append(f"{assign:<{width}}{accepted.ljust(ranges)}  # {text}")
    return "\n".join(lines)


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
        if not raw.strip():  # YAML reads "" as null: no silent "unset"
            raise ValueError(f"--set {key}=: empty value; expected a value like the default "
                             f"{exp.defaults[key]!r}")
        try:
            value = yaml_loader.safe_load(raw)
        except yaml_loader.YAMLError as exc:
            raise ValueError(f"--set {key}: cannot parse {excerpt(raw)}: {exc}") from None
        cfg[key] = _coerce(key, value, exp.defaults[key], valid)
    return cfg


def _coerce(key: str, value: Any, default: Any, valid: str) -> Any:
    if default is None or value is None:
        return value
    if key == "compile":  # simulate's compile argument
        if isinstance(value, bool) or value in ("trace", "auto"):
            return value
        raise ValueError(f"--set compile={excerpt(value)}: expected trace, auto, true or false; "
                         f"valid keys: {valid}")
    kind = type(default)
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if kind is list and isinstance(value, (list, tuple)):
        return list(value)
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise ValueError(f"--set {key}={excerpt(value)}: expected {kind.__name__} like the default "
                         f"{default!r}; valid keys: {valid}")
    return value


def default_out_dir(name: str) -> Path:
    """``runs/NAME-YYYYmmdd-HHMMSS``, with ``-2``, ``-3``... when that one already exists."""
    base = Path("runs") / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"
    out, k = base, 1
    while out.exists():
        k += 1
        out = base.with_name(f"{base.name}-{k}")
    return out


CONTRACT_FILES = ("trajectory.npz", "metrics.json", "config.json")


class RunWriteError(OSError):
    """Writing the run's files failed after computing; ``saved_to`` holds the result
    (the contract files written elsewhere) or is None when that failed too."""

    def __init__(self, message: str, saved_to: Path | None):
        super().__init__(message)
        self.saved_to = saved_to


def _check_destination(out: Path, force: bool) -> None:
    """Before computing: ``out`` is (or can become) a writable folder, empty unless
    ``force``, and none of the contract file names is taken by a folder."""
    prepare_output_dir(out, force=force, what="--out")
    for fname in CONTRACT_FILES:
        p = out / fname
        if p.exists() and not p.is_file():
            raise NotADirectoryError(f"--out {str(out)!r}: {fname} exists and is not a file; "
                                     "remove it or choose another folder")
    if (out / "tb").exists() and not (out / "tb").is_dir():
        raise NotADirectoryError(f"--out {str(out)!r}: tb exists and is not a folder")


def _write_contract(out_dir: Path, result: ExperimentResult, metrics: Mapping[str, float],
                    config: Mapping[str, Any], tensorboard: bool = True) -> None:
    """The contract files; metrics.json and config.json (its status) last, so that a
    write failure never leaves a folder that reads as a finished run."""
    atomic_save_npz(out_dir / "trajectory.npz", result.trajectory)
    for fname, fig in result.figures.items():
        atomic_save_figure(out_dir / f"{fname}.png", fig)
    if tensorboard:
        # --force over an earlier run: its event files would mix with these in TensorBoard
        for old in (out_dir / "tb").glob("events.out.tfevents*"):
            old.unlink()
        write_tensorboard(out_dir / "tb", result.trajectory, metrics, result.figures,
                           pngs={k: out_dir / f"{k}.png" for k in result.figures})
    atomic_write_json(out_dir / "metrics.json", metrics if result.status != "interrupted" else
                      {"status": "interrupted", "partial": True, "message": result.message,
                       "partial_metrics": dict(metrics)})
    atomic_write_json(out_dir / "config.json", config)


def _save_elsewhere(name: str, result: ExperimentResult, metrics, config) -> Path | None:
    """Write the contract files (no TensorBoard) into a fresh folder of the system's
    temporary directory; None when that fails too."""
    import tempfile

    try:
        tmp = Path(tempfile.mkdtemp(prefix=f"torchdnn-{name}-"))
        os.chmod(tmp, 0o777 & ~umask())
        _write_contract(tmp, result, metrics, config, tensorboard=False)
        return tmp
    except Exception:  # noqa: BLE001 - best effort; the caller reports the first failure
        return None


def parse_device(device: str | torch.device) -> torch.device:
    """``--device``: ``cpu``, ``cuda[:i]`` (when available) or ``mps``; anything else
    raises a ``ValueError`` naming the option."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise ValueError(f"--device {device!r}: expected cpu, cuda[:i] or mps") from None
    if dev.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"--device {device!r}: expected cpu, cuda[:i] or mps")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {device}: CUDA is not available on this machine")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"--device {device}: MPS is not available on this machine")
    return dev


def resolve_seed(cfg: dict[str, Any], seed: int | None,
                  overrides: list[str] | Mapping[str, Any] | None) -> tuple[dict, int]:
    """The run's seed: ``--seed`` wins and is also the config's ``seed`` key (the one the
    experiments read for their noise and initial states); ``--seed`` and a different
    ``--set seed=`` are refused."""
    if seed is None:
        return cfg, int(cfg.get("seed", 0))
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"--seed: expected an integer >= 0, got {seed!r}")
    given = given_keys(overrides)
    if "seed" in given and cfg.get("seed") != seed:
        raise ValueError(f"--seed {seed} and --set seed={cfg['seed']} disagree; give one")
    if "seed" in cfg:
        cfg = {**cfg, "seed": seed}
    return cfg, seed


def _run_stopping_on_interrupt(exp: Experiment, cfg: dict, ctx: RunContext) -> ExperimentResult:
    """``exp.fn(cfg, ctx)``, where the first interrupted simulate (Ctrl-C) stops the
    whole experiment: the result is then that simulation's partial trajectory (``t``
    and its signals by loop name, :func:`~torchdnn.sim.guards.partial_arrays`), no
    metrics, status ``"interrupted"``. A Ctrl-C outside every simulation
    (metrics, plots) after at least one finished saves the last finished simulation the
    same way; before any simulation finished it propagates (nothing to save)."""
    from torchdnn.sim.guards import SimulationInterrupted, partial_arrays, stop_on_interrupt

    try:
        with stop_on_interrupt() as record:
            return exp.fn(cfg, ctx)
    except SimulationInterrupted as stop:
        return ExperimentResult(
            trajectory=partial_arrays(stop.trajectory), metrics={}, status="interrupted",
            message=stop.message,
            notes={"partial": "the experiment stopped at the first interrupted simulation; "
                              "trajectory.npz holds that simulation's signals up to the "
                              "interrupt, by loop name"})
    except KeyboardInterrupt as exc:
        # a subclass (e.g. TrainingInterrupted) carries its own handling: leave it alone
        if type(exc) is not KeyboardInterrupt or record["last"] is None:
            raise
        return ExperimentResult(
            trajectory=partial_arrays(record["last"]), metrics={}, status="interrupted",
            message=f"interrupted outside a simulation, after simulation {record['runs']} "
                    "of the run had finished",
            notes={"partial": "Ctrl-C came between or after the simulations (metrics, "
                              "plots); trajectory.npz holds the last finished simulation's "
                              "signals, by loop name"})


def run_experiment(name: str, *, out: str | Path | None = None,
                   overrides: list[str] | Mapping[str, Any] | None = None,
                   dtype: str = "float64", device: str = "cpu", seed: int | None = None,
                   progress: bool = True, force: bool = False) -> tuple[ExperimentResult, Path]:
    """Run experiment ``name`` and write the contract files into ``out``.

    The destination is checked before computing: ``out`` must be (or become) a writable
    folder, empty unless ``force`` (then files of the same names are replaced), with no
    contract file name taken by a folder. When writing fails after computing, the
    result is written into a temporary folder and a :class:`RunWriteError` says where.
    A diverged run is a result (``status="diverged"``), not an exception.
    ``config.json`` lists the config keys the run never read (``unread_keys``, see
    :class:`RecordedConfig`); a key among them that the user set warns
    (:class:`UnreadConfigWarning`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    exp = get_experiment(name)
    if isinstance(overrides, Mapping):
        cfg = parse_overrides(exp, [f"{k}={json.dumps(v)}" for k, v in overrides.items()])
    else:
        cfg = parse_overrides(exp, overrides)
    exp.check(cfg)
    if dtype not in ("float32", "float64"):
        raise ValueError(f"--dtype: expected float32 or float64, got {dtype!r}")
    dev = parse_device(device)
    cfg, seed = resolve_seed(cfg, seed, overrides)
    out_dir = Path(out) if out is not None else default_out_dir(name)
    created = not out_dir.exists()
    _check_destination(out_dir, force)
    ctx = RunContext(out_dir, getattr(torch, dtype), dev, seed, progress, force)
    # "seed" seeds the global generators below: in effect whether or not the experiment
    # reads it itself
    cfg = RecordedConfig(cfg, reads={"seed"})
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    start = time.perf_counter()
    try:
        result = _run_stopping_on_interrupt(exp, cfg, ctx)
    except BaseException:
        if created and out_dir.is_dir() and not any(out_dir.iterdir()):
            out_dir.rmdir()  # nothing was written: leave no empty folder behind
        raise
    wall = time.perf_counter() - start
    from torchdnn import __version__

    # a run stopped early (diverged, interrupted) may not have reached a key's use
    unread = report_unread(cfg, given_keys(overrides) if result.status == "ok" else [])
    config = {"experiment": name, "config": dict(cfg), "unread_keys": unread,
              "seed": seed, "dtype": dtype,
              "device": str(dev), "torchdnn_version": __version__,
              "torch_version": torch.__version__, "notes": result.notes,
              "status": result.status, "message": result.message, "wall_time_s": wall}
    metrics = {k: float(v) for k, v in result.metrics.items()}
    try:
        _write_contract(out_dir, result, metrics, config)
    except OSError as exc:
        for stale in ("metrics.json", "config.json"):  # from an earlier run (--force)
            with contextlib.suppress(OSError):
                (out_dir / stale).unlink(missing_ok=True)
        saved = _save_elsewhere(name, result, metrics, config)
        where = (f"the computed result was saved to {saved}" if saved is not None else
                 "saving it to a temporary folder failed too; the result is lost")
        raise RunWriteError(f"--out {str(out_dir)!r}: writing the run's files failed "
                            f"({exc.strerror or exc}); {where}", saved) from exc
    finally:
        for fig in result.figures.values():
            plt.close(fig)
    return result, out_dir
