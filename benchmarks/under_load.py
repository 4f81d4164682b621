"""An experiment's time quiet and beside CPU-bound busy processes, and their ratio.

Runs ``torchdnn run NAME`` (a fresh process each time, ``--quiet``) ``--repeats`` times
as the machine is, then again beside ``--busy`` processes that spin on the CPU (started
and stopped here), and prints the medians [min, max] of the run time (``wall_time_s`` of
the run's config.json: import excluded), their ratio and the load averages. With one
intra-op thread (the default of :mod:`torchdnn.threads`) two busy processes on a 2-core
machine should cost about their fair share (~2-3x), not the thread pool's spin-waits.

Usage: ``python benchmarks/under_load.py NAME [--repeats 3] [--busy 2] [--threads N]
[--set KEY=VALUE ...] [--out runs/under_load]``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

SPIN = "while True: pass"


def run_once(name: str, out: Path, sets: list[str], threads: int | None) -> float:
    """One run in a fresh process; its run time in seconds (import excluded)."""
    if out.exists():
        shutil.rmtree(out)
    cmd = [sys.executable, "-m", "torchdnn.cli", "run", name, "--out", str(out), "--quiet"]
    cmd += [x for kv in sets for x in ("--set", kv)]
    if threads is not None:
        cmd += ["--threads", str(threads)]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return float(json.loads((out / "config.json").read_text())["wall_time_s"])


def spread(times: list[float]) -> str:
    return f"{statistics.median(times):.1f} s [{min(times):.1f}, {max(times):.1f}]"


def load() -> str:
    return ", ".join(f"{v:.1f}" for v in os.getloadavg())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("name")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--busy", type=int, default=2, help="CPU-bound processes beside the run")
    p.add_argument("--threads", type=int, default=None, help="--threads of the runs")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", default="runs/under_load")
    args = p.parse_args(argv)
    out = Path(args.out)
    times: dict[str, list[float]] = {"quiet": [], "loaded": []}
    loads: dict[str, list[str]] = {"quiet": [], "loaded": []}
    for phase in ("quiet", "loaded"):
        busy = [subprocess.Popen([sys.executable, "-c", SPIN]) for _ in range(args.busy)] \
            if phase == "loaded" else []
        try:
            for r in range(args.repeats):
                loads[phase].append(load())
                times[phase].append(run_once(args.name, out / f"{phase}-{r}", args.set,
                                             args.threads))
                print(f"{phase} run {r + 1}: {times[phase][-1]:.1f} s (load average before: "
                      f"{loads[phase][-1]})", flush=True)
        finally:
            for proc in busy:
                proc.kill()
                proc.wait()
        if phase == "quiet" and args.busy:
            time.sleep(1.0)
    q, b = statistics.median(times["quiet"]), statistics.median(times["loaded"])
    print(f"{args.name}: quiet {spread(times['quiet'])}, beside {args.busy} busy processes "
          f"{spread(times['loaded'])}: ratio {b / q:.2f} (medians of {args.repeats}; load "
          f"averages 1/5/15 min at the first quiet run: {loads['quiet'][0]}, at the first "
          f"loaded run: {loads['loaded'][0]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
