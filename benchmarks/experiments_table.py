"""Run every registered experiment with its defaults and print a Markdown table of the
metrics and of where the time goes (the README's experiment tables are made with this).

Times per experiment (import excluded): ``wall`` and ``cpu`` (this process's CPU time,
which a machine shared with other jobs inflates much less than the wall), and, in CPU
seconds, ``sim`` (inside ``simulate``), ``plots`` (building figures with
``torchdnn.plotting`` plus writing the PNG files and TensorBoard events,
its import included) and ``files`` (all contract files).
With ``--repeats N`` every experiment runs N times, interleaved (round by round), and
each time is the median [min, max].

Usage: ``python benchmarks/experiments_table.py [--out runs/table] [--only NAME ...]
[--metrics N] [--repeats N] [--json times.json] [--threads N]``; the thread policy of the
command line (:mod:`torchdnn.threads`) applies. Each run writes its contract files
under ``--out/NAME`` (``--out/NAME-rK`` for repeats).
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import time
from pathlib import Path

import torchdnn.plotting as plotting
import torchdnn.runner.base as base
import torchdnn.sim as sim
import torchdnn.threads as threads
from torchdnn.arguments import add_threads_argument
from torchdnn.io import atomic_write_json

CLOCKS: dict[str, float] = {}


def _timed(fn, key: str):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        start = time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            CLOCKS[key] = CLOCKS.get(key, 0.0) + time.process_time() - start
    return wrapper


def _instrument() -> None:
    """Wrap ``simulate``, the plotting helpers and the contract writer with timers, before
    the experiment modules import them by name."""
    sim.simulate = _timed(sim.simulate, "sim")
    for name in dir(plotting):
        obj = getattr(plotting, name)
        if callable(obj) and not name.startswith("_") and getattr(obj, "__module__", "") \
                == plotting.__name__:
            setattr(plotting, name, _timed(obj, "figures"))
    base._write_contract = _timed(base._write_contract, "files")
    base.write_tensorboard = _timed(base.write_tensorboard, "tensorboard")
    import torchdnn.io as tio

    base.atomic_save_figure = _timed(tio.atomic_save_figure, "png")


def _run_once(name: str, out: Path) -> dict:
    CLOCKS.clear()
    wall0, cpu0 = time.perf_counter(), time.process_time()
    result, _ = base.run_experiment(name, out=out, progress=False, force=True)
    times = {"wall": time.perf_counter() - wall0, "cpu": time.process_time() - cpu0,
             "sim": CLOCKS.get("sim", 0.0), "files": CLOCKS.get("files", 0.0),
             "plots": CLOCKS.get("figures", 0.0) + CLOCKS.get("png", 0.0)
             + CLOCKS.get("tensorboard", 0.0)}
    return {"times": times, "status": result.status, "metrics": result.metrics}


def _cell(values: list[float]) -> str:
    med = statistics.median(values)
    if len(values) == 1:
        return f"{med:.1f} s"
    return f"{med:.1f} s [{min(values):.1f}, {max(values):.1f}]"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="runs/table")
    p.add_argument("--only", nargs="*", default=None)
    p.add_argument("--metrics", type=int, default=4, help="metrics shown per experiment")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--json", default=None, help="write the times and metrics here")
    add_threads_argument(p)
    args = p.parse_args()
    if args.repeats < 1:
        p.error("--repeats: expected >= 1")
    threads.apply(args.threads)  # the command line's policy, so the times are the CLI's
    _instrument()
    from torchdnn.runner import load_all

    names = [n for n in sorted(load_all()) if not args.only or n in args.only]
    unknown = set(args.only or []) - set(names)
    if unknown:
        p.error(f"--only: unknown experiments {sorted(unknown)}")
    runs: dict[str, list[dict]] = {n: [] for n in names}
    load = [os.getloadavg()]
    for r in range(args.repeats):
        for name in names:
            out = Path(args.out) / (name if args.repeats == 1 else f"{name}-r{r}")
            runs[name].append(_run_once(name, out))
            t = runs[name][-1]["times"]
            print(f"  {name}: wall {t['wall']:.1f} s, cpu {t['cpu']:.1f} s, sim "
                  f"{t['sim']:.1f} s, plots+tb {t['plots']:.2f} s", flush=True)
        load.append(os.getloadavg())
    metric_rows, time_rows = [], []
    for name in names:
        last = runs[name][-1]
        shown = list(last["metrics"].items())[: args.metrics]
        cells = ", ".join(f"{k} = {v:.3g}" for k, v in shown)
        metric_rows.append(f"| `{name}` | {last['status']} | {cells} |")
        col = {k: [run["times"][k] for run in runs[name]] for k in last["times"]}
        time_rows.append(f"| `{name}` | {_cell(col['wall'])} | {_cell(col['cpu'])} | "
                         f"{_cell(col['sim'])} | {_cell(col['plots'])} |")
    print("\n| experiment | status | metrics (defaults) |\n|---|---|---|")
    print("\n".join(metric_rows))
    print("\n| experiment | wall | cpu | cpu in simulate | cpu in plots + TensorBoard |\n"
          "|---|---|---|---|---|")
    print("\n".join(time_rows))
    print(f"\nload average (1, 5, 15 min) before and after each round: {load}")
    if args.json:
        atomic_write_json(Path(args.json), {"runs": runs, "load_average": load,
                                            "repeats": args.repeats})


if __name__ == "__main__":
    main()
