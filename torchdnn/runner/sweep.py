"""Parameter sweeps of an experiment: ``torchdnn sweep NAME --grid key=v1,v2,...``.

The grid is the Cartesian product of the ``--grid`` keys (each a config key of the
experiment, values parsed and type-checked like ``--set``); ``--set`` fixes the other
keys. Where the loop structure allows it, the variants run as **one batch** (one
``simulate`` call, one scenario per variant, as ``ricalde-sweep`` does): an experiment
opts in with :func:`batched_sweep`, naming the keys that may vary within a batch (those
that enter the loop as per-sample tensors or initial states). Any other grid runs the
variants one after the other through :func:`~torchdnn.runner.base.run_experiment`,
each into its own sub-folder. Either way the sweep writes ``sweep.json`` (one row per
variant: its values, status and metrics), ``sweep.md`` (the same as a Markdown table)
and ``sweep.png`` (the first metrics against the variants). The sequential sweep stops
at the first variant that is interrupted (Ctrl-C; the CLI exits 130) or raises
(:class:`SweepFailed`); ``sweep.json`` then holds the variants that finished and that
variant with its ``error``. Metrics whose names carry the swept value
(``bdf_wall_s`` for ``method=bdf``) share one table column (``{method}_wall_s``).

The studies register their batched sweeps beside their experiments (``ricalde-tracking``
over ``chi``, ``phi``, ``umax`` in :mod:`torchdnn.studies.inverse_optimal.ricalde`, the
``*-identification`` experiments over ``x_hat0`` in
:mod:`torchdnn.studies.chaos.identification`). Samples that diverge are frozen
(``on_divergence="freeze"``): their metrics are NaN and the other variants run to the end.
"""

from __future__ import annotations

import itertools
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from torchdnn.io import (
    atomic_save_figure,
    atomic_write_bytes,
    atomic_write_json,
    prepare_output_dir,
)
from torchdnn.runner.base import (
    Experiment,
    RunContext,
    default_out_dir,
    get_experiment,
    parse_device,
    parse_overrides,
    resolve_seed,
    run_experiment,
)
from torchdnn.sim.guards import SimulationInterrupted, stop_on_interrupt


@dataclass(frozen=True)
class BatchedSweep:
    """How to run variants of an experiment as one batch: ``fn(cfg, variants, ctx)`` gets
    the base config and one dict of swept values per variant and returns one metrics
    dict and one status per variant, in order."""

    keys: frozenset[str]
    fn: Callable[[dict, list[dict], RunContext], tuple[list[dict[str, float]], list[str]]]


BATCHED: dict[str, BatchedSweep] = {}


def batched_sweep(name: str, keys: Sequence[str]):
    """Register ``fn(cfg, variants, ctx) -> (metrics per variant, status per variant)``
    as the batched sweep of experiment ``name`` over ``keys``."""

    def deco(fn):
        BATCHED[name] = BatchedSweep(frozenset(keys), fn)
        return fn

    return deco


@dataclass
class SweepResult:
    """``rows``: per variant ``{"variant": i, **values, "status": ..., **metrics}``;
    ``mode``: ``"batched"`` or ``"sequential"``; ``wall_s``: time of the runs (s)."""

    name: str
    grid: dict[str, list[Any]]
    rows: list[dict[str, Any]]
    mode: str
    out: Path
    wall_s: float
    metric_names: list[str] = field(default_factory=list)

    @property
    def status(self) -> str:
        """``"interrupted"`` when a variant was interrupted (the sweep stopped there),
        ``"failed"`` when one raised, else ``"ok"`` (variants may still have diverged)."""
        found = {r["status"] for r in self.rows}
        return next((s for s in ("interrupted", "failed") if s in found), "ok")


class SweepFailed(RuntimeError):
    """Variant ``result.rows[-1]`` raised; ``sweep.json`` holds the variants that
    finished and its error (``__cause__`` is the exception)."""

    def __init__(self, message: str, result: SweepResult):
        super().__init__(message)
        self.result = result


def parse_grid(exp: Experiment, items: Sequence[str]) -> dict[str, list[Any]]:
    """``["key=v1,v2,...", ...]`` -> ``{key: [v1, v2, ...]}``. Each value is parsed and
    type-checked as ``--set key=value`` would; a value that is itself a list is written
    as a YAML list of values, ``key=[[1,0],[0,1]]``."""
    from torchdnn import yaml_loader
    from torchdnn.validation import excerpt

    if not items:
        raise ValueError(f"--grid: expected at least one KEY=V1,V2,... for {exp.name!r}; "
                         f"keys: {', '.join(exp.defaults)}")
    grid: dict[str, list[Any]] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not raw.strip():
            raise ValueError(f"--grid {item!r}: expected KEY=V1,V2,...")
        if key in grid:
            raise ValueError(f"--grid {key}: given twice")
        if key not in exp.defaults:
            raise ValueError(f"--grid {key}: unknown key for {exp.name!r}; valid keys: "
                             f"{', '.join(exp.defaults)}")
        if isinstance(exp.defaults[key], list):  # list-valued key: a YAML list of lists
            try:
                values = yaml_loader.safe_load(raw)
            except yaml_loader.YAMLError as exc:
                raise ValueError(f"--grid {key}: cannot parse {excerpt(raw)}: {exc}") from None
            if not (isinstance(values, list) and values and all(isinstance(v, list)
                                                                 for v in values)):
                raise ValueError(f"--grid {key}: expected a list of lists like "
                                 f"[{exp.defaults[key]}, ...], got {excerpt(raw)}")
            texts = [json.dumps(v) for v in values]
        else:
            texts = [v.strip() for v in raw.split(",")]
            if any(not v for v in texts):
                raise ValueError(f"--grid {key}: empty value in {raw!r}")
        parsed = [parse_overrides(exp, [f"{key}={v}"])[key] for v in texts]
        if len(set(map(json.dumps, parsed))) != len(parsed):
            raise ValueError(f"--grid {key}: repeated values in {raw!r}")
        grid[key] = parsed
    return grid


def grid_variants(grid: Mapping[str, Sequence[Any]]) -> list[dict[str, Any]]:
    """The Cartesian product of the grid, the first key varying slowest."""
    keys = list(grid)
    return [dict(zip(keys, combo, strict=True))
            for combo in itertools.product(*(grid[k] for k in keys))]


def check_variants(exp: Experiment, base: Mapping[str, Any],
                   variants: Sequence[Mapping[str, Any]]) -> None:
    """Validate every variant's whole config (``base`` + its swept values) against the
    schema before the first one runs; one ``ValueError`` names each failing variant."""
    from torchdnn.runner.schema import ConfigError, problems

    bad = []
    for i, v in enumerate(variants):
        found = problems(exp.name, exp.defaults, {**base, **v})
        if found:
            values = ", ".join(f"{k}={json.dumps(x)}" for k, x in v.items())
            bad += [f"variant {i} ({values}): {p}" for p in found]
    if bad:
        raise ConfigError(exp.name, bad)


def _warn_unread_grid(grid: Mapping[str, Any], out_dir: Path,
                      rows: Sequence[Mapping[str, Any]]) -> None:
    """Warn once per swept key that no finished variant read (its rows can differ only
    by chance: the key has no effect with these settings)."""
    import warnings

    from torchdnn.runner.config_reads import UnreadConfigWarning

    unread: list[set[str]] = []
    for r in rows:
        if r.get("status") != "ok":
            continue
        try:
            cfg = json.loads((out_dir / f"variant-{r['variant']:03d}" / "config.json")
                             .read_text())
        except (OSError, ValueError):
            return
        unread.append(set(cfg.get("unread_keys", [])))
    for k in grid:
        if unread and all(k in u for u in unread):
            warnings.warn(UnreadConfigWarning(
                f"--grid {k}: no variant read this key (it has no effect with these "
                "settings); the rows differ in its value only"), stacklevel=3)


def run_sweep(name: str, grid_items: Sequence[str], *, overrides: Sequence[str] = (),
              out: str | Path | None = None, dtype: str = "float64", device: str = "cpu",
              seed: int | None = None, progress: bool = False, force: bool = False,
              batched: bool | None = None, max_variants: int = 10_000) -> SweepResult:
    """Run experiment ``name`` over the grid; ``batched=None`` batches when the
    experiment registered the swept keys (:func:`batched_sweep`), ``True`` requires it,
    ``False`` runs the variants one by one."""
    exp = get_experiment(name)
    base = parse_overrides(exp, list(overrides))
    grid = parse_grid(exp, grid_items)
    clash = set(grid) & {item.partition("=")[0].strip() for item in overrides}
    if clash:
        raise ValueError(f"--set {sorted(clash)}: also swept by --grid; give each key once")
    variants = grid_variants(grid)
    if len(variants) > max_variants:
        raise ValueError(f"--grid: {len(variants)} variants exceed max_variants="
                         f"{max_variants}")
    check_variants(exp, base, variants)
    spec = BATCHED.get(name)
    can_batch = spec is not None and set(grid) <= spec.keys
    if batched and not can_batch:
        allowed = sorted(spec.keys) if spec else []
        raise ValueError(f"--batched: {name!r} batches over {allowed or 'no keys'}, not "
                         f"{sorted(set(grid) - set(allowed))}")
    use_batch = can_batch if batched is None else bool(batched)
    if dtype not in ("float32", "float64"):
        raise ValueError(f"--dtype: expected float32 or float64, got {dtype!r}")
    dev = parse_device(device)
    out_dir = prepare_output_dir(out if out is not None else default_out_dir(f"{name}-sweep"),
                                 force=force, what="--out")
    start = time.perf_counter()
    rows: list[dict[str, Any]] = []
    failure: BaseException | None = None
    if use_batch:
        assert spec is not None
        base, run_seed = resolve_seed(base, seed, overrides)  # type: ignore[arg-type]  # a list
        ctx = RunContext(out_dir, getattr(torch, dtype), dev, run_seed, progress)
        torch.manual_seed(ctx.seed)
        try:
            with stop_on_interrupt():
                metrics, statuses = spec.fn(base, variants, ctx)
        except SimulationInterrupted as stop:  # the batch's one simulation
            rows = [{"variant": i, **v, "status": "interrupted", "error": stop.message}
                    for i, v in enumerate(variants)]
        except Exception as exc:  # noqa: BLE001 - recorded in sweep.json, then re-raised
            failure = exc
            rows = [{"variant": i, **v, "status": "failed", "error": _error(exc)}
                    for i, v in enumerate(variants)]
        else:
            for i, (v, m, s) in enumerate(zip(variants, metrics, statuses, strict=True)):
                rows.append({"variant": i, **v, "status": s, **m})
    else:  # only the keys the user set (the rest are defaults): no "had no effect"
        from torchdnn.runner.config_reads import given_keys

        given = {k: base[k] for k in given_keys(list(overrides)) if k in base}
        rows, failure = _run_sequential(name, variants, given, out_dir, dtype, device, seed,
                                        progress, force)
        _warn_unread_grid(grid, out_dir, rows)
    wall = time.perf_counter() - start
    res = SweepResult(name, grid, rows, "batched" if use_batch else "sequential", out_dir,
                      wall, _metric_names(rows, grid))
    _write(res, base)
    if failure is not None:
        bad = rows[-1]
        values = ", ".join(f"{k}={json.dumps(bad[k])}" for k in grid)
        done = sum(r["status"] not in ("failed", "interrupted") for r in rows)
        what = f"the batch of {len(rows)} variants" if use_batch else \
            f"variant {bad['variant']} ({values})"
        raise SweepFailed(f"{what} failed: {bad['error']}; {out_dir / 'sweep.json'} holds "
                          f"the {done} variant(s) that finished and this error", res) \
            from failure
    return res


def _error(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def _run_sequential(name, variants, base, out_dir, dtype, device, seed, progress, force):
    """One :func:`run_experiment` per variant, each into ``variant-NNN``; stops at the
    first variant that is interrupted (Ctrl-C: its partial files are written, or none
    when the interrupt came outside a simulation) or raises. Returns ``(rows,
    exception or None)``."""
    import warnings

    from torchdnn.runner.config_reads import UnreadConfigWarning

    rows: list[dict[str, Any]] = []
    for i, v in enumerate(variants):
        try:
            with warnings.catch_warnings():  # a swept key never read: said once, by run_sweep
                for k in v:
                    warnings.filterwarnings("ignore", f"--set {k} had no effect",
                                            UnreadConfigWarning)
                result, _ = run_experiment(name, out=out_dir / f"variant-{i:03d}",
                                           overrides=base | v, dtype=dtype, device=device,
                                           seed=seed, progress=progress, force=force)
        except KeyboardInterrupt:
            rows.append({"variant": i, **v, "status": "interrupted",
                         "error": "interrupted (Ctrl-C) before its files were written"})
            return rows, None
        except Exception as exc:  # noqa: BLE001 - recorded in sweep.json, then re-raised
            rows.append({"variant": i, **v, "status": "failed", "error": _error(exc)})
            return rows, exc
        rows.append({"variant": i, **v, "status": result.status,
                     **({"error": result.message} if result.status == "interrupted" else {}),
                     **{k: float(val) for k, val in result.metrics.items()}})
        if result.status == "interrupted":
            return rows, None
    return rows, None


def _metric_names(rows: Sequence[Mapping[str, Any]], grid: Mapping[str, Any]) -> list[str]:
    """The metrics of all rows in order of first appearance, a name carrying the row's
    swept value (``bdf_wall_s`` for ``method=bdf``) written with the key in braces
    (``{method}_wall_s``), so that the variants share its column."""
    names: dict[str, None] = {}
    for r in rows:
        for k in r:
            if k not in ("variant", "status", "error", *grid):
                names.setdefault(_generic(k, r, grid), None)
    return list(names)


def _generic(metric: str, row: Mapping[str, Any], grid: Mapping[str, Any]) -> str:
    """``metric`` with each swept value of ``row`` that appears in it as a whole
    ``_``-separated word (strings, and numbers as ``%g``) replaced by ``{key}``."""
    words = metric.split("_")
    for key in grid:
        v = row.get(key)
        text = v if isinstance(v, str) else (f"{v:g}" if isinstance(v, (int, float))
                                             and not isinstance(v, bool) else None)
        if text:
            parts = text.split("_")
            for j in range(len(words) - len(parts) + 1):
                if words[j:j + len(parts)] == parts:
                    words[j:j + len(parts)] = ["{" + key + "}"]
                    break
    return "_".join(words)


def _cell(row: Mapping[str, Any], name: str, grid: Mapping[str, Any]):
    """The value of metric column ``name`` (a :func:`_metric_names` entry) in ``row``."""
    if name in row:
        return row[name]
    return next((v for k, v in row.items() if k not in ("variant", "status", "error", *grid)
                 and _generic(k, row, grid) == name), None)


def format_table(res: SweepResult, metrics: Sequence[str] | None = None,
                 limit: int = 6) -> str:
    """Markdown table: one row per variant, its swept values, status and metrics."""
    shown = list(metrics) if metrics else res.metric_names[:limit]
    head = ["variant", *res.grid, "status", *shown]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in res.rows:
        cells = [str(r["variant"]), *(json.dumps(r[k]) for k in res.grid), r["status"],
                 *(_num(_cell(r, k, res.grid)) for k in shown)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _num(v) -> str:
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return f"{v:.4g}"
    return "" if v is None else str(v)


def sweep_figure(res: SweepResult, metrics: Sequence[str] | None = None, limit: int = 4):
    """The first metrics against the variants (one subplot each): against the swept
    value when one key is swept, else against the variant index."""
    import matplotlib.pyplot as plt

    shown = list(metrics) if metrics else res.metric_names[:limit]
    fig, axes = plt.subplots(len(shown) or 1, 1, figsize=(7, 2.2 * max(len(shown), 1) + 0.6),
                             sharex=True, squeeze=False)
    keys = list(res.grid)
    numeric = len(keys) == 1 and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                     for v in res.grid[keys[0]])
    xs = [r[keys[0]] for r in res.rows] if numeric else [r["variant"] for r in res.rows]
    exp = get_experiment(res.name)
    for ax, m in zip(axes[:, 0], shown, strict=False):
        ys = [float(v) if isinstance(v := _cell(r, m, res.grid), (int, float)) else math.nan
              for r in res.rows]
        ax.plot(xs, ys, "o-", lw=1.0)
        unit = exp.unit(m)
        ax.set_ylabel(f"{m}\n[{unit}]" if unit else f"{m}\n[unit: see metrics]", fontsize=8)
        ax.grid(alpha=0.3)
        positive = [y for y in ys if math.isfinite(y)]
        if positive and min(positive) > 0 and max(positive) / min(positive) > 100:
            ax.set_yscale("log")
    if numeric and min(xs) > 0 and max(xs) / min(xs) > 50:
        axes[-1, 0].set_xscale("log")
    axes[-1, 0].set_xlabel(f"{keys[0]}: {exp.describe(keys[0])}" if numeric else
                           "variant (" + ", ".join(keys) + ": see sweep.md)")
    fig.suptitle(f"{res.name}: sweep over {', '.join(keys)} ({res.mode}, "
                 f"{len(res.rows)} variants)")
    fig.tight_layout()
    return fig


def _write(res: SweepResult, base: Mapping[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    atomic_write_json(res.out / "sweep.json",
                      {"experiment": res.name, "grid": res.grid, "base_config": dict(base),
                       "mode": res.mode, "wall_s": res.wall_s, "rows": res.rows})
    atomic_write_bytes(res.out / "sweep.md", (format_table(res) + "\n").encode())
    fig = sweep_figure(res)
    try:
        atomic_save_figure(res.out / "sweep.png", fig)
    finally:
        plt.close(fig)


# ---------------------------------------------------------------------- batched runs
def per_sample(m: Mapping[str, torch.Tensor], tr, batch: int):
    """One metrics dict per sample of a batched run (a metric of one element is shared by
    all) and their statuses: ``"interrupted"``, ``"diverged"`` (the sample's
    ``diverged_at`` is set) or ``"ok"``."""
    rows = [{k: float(v.reshape(-1)[i]) if v.numel() == batch else float(v.reshape(-1)[0])
             for k, v in m.items()} for i in range(batch)]
    if tr.status == "interrupted":
        return rows, ["interrupted"] * batch
    dead = tr.diverged_at
    statuses = ["diverged" if dead is not None and not math.isnan(float(dead[i])) else "ok"
                for i in range(batch)]
    return rows, statuses
