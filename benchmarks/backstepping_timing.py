"""Cold and warm wall times of the backstepping experiments, each in a fresh process with
the import included (``python -m torchdnn.cli run NAME``), median [min, max] of repeats,
with the load average before and after.

``python benchmarks/backstepping_timing.py [--names A,B] [--repeats 3] [--cold 1]
[--set KEY=VALUE ...] [--keep DIR]``: ``--cold`` runs start from an empty compile cache
(a fresh ``TORCHDNN_CACHE_DIR``), the warm ones share the cache the first cold run
filled. ``--set`` is passed to every run (e.g. ``--set step=loop`` for the traced loop).
The machine's other load counts in every number: state the load with them.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

NAMES = ("delay-backstepping", "delay-backstepping-order3", "delay-backstepping-sweep")


def run_once(name: str, sets: list[str], cache: Path, out: Path) -> float:
    """Wall seconds of one run of ``name`` in a fresh process (raises on failure)."""
    env = {**os.environ, "TORCHDNN_CACHE_DIR": str(cache), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torchdnn.cli", "run", name, "--out", str(out), "--force",
           "--quiet", *[a for s in sets for a in ("--set", s)]]
    start = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def summary(values: list[float]) -> str:
    if not values:
        return "-"
    return f"{statistics.median(values):.1f} s [{min(values):.1f}, {max(values):.1f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--names", default=",".join(NAMES))
    ap.add_argument("--repeats", type=int, default=3, help="warm runs per experiment")
    ap.add_argument("--cold", type=int, default=1, help="cold runs per experiment")
    ap.add_argument("--set", action="append", default=[], dest="sets", metavar="KEY=VALUE")
    ap.add_argument("--keep", default=None, help="folder for the last warm run's outputs, "
                    "one sub-folder per experiment (metrics.json, ...)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bstep-bench-") as tmp:
        root = Path(tmp)
        print(f"{'experiment':28s} {'cold':24s} {'warm':24s} load before/after")
        for name in a.names.split(","):
            load0 = os.getloadavg()[0]
            warm_cache = root / f"warm-{name}"  # filled by the first cold run
            cold = [run_once(name, a.sets, warm_cache if i == 0 else root / f"cold-{name}-{i}",
                             root / "out") for i in range(a.cold)]
            if not cold:
                run_once(name, a.sets, warm_cache, root / "out")  # fills the cache
            out = Path(a.keep) / name if a.keep else root / "out"
            warm = [run_once(name, a.sets, warm_cache, out) for _ in range(a.repeats)]
            load1 = os.getloadavg()[0]
            print(f"{name:28s} {summary(cold):24s} {summary(warm):24s} "
                  f"{load0:.1f} / {load1:.1f}", flush=True)


if __name__ == "__main__":
    main()
