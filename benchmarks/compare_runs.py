"""Compare the ``metrics.json`` of two folders of experiment runs, experiment by experiment
(the check that a refactor leaves every result as it was).

Make the runs from two checkouts (e.g. ``git worktree add /tmp/before <commit> --detach``)
with the same environment, one folder per experiment::

    for n in $(python -m torchdnn.cli list | awk '{print $1}'); do
        python -m torchdnn.cli run $n --out ROOT/$n --quiet; done

or ``python benchmarks/experiments_table.py --out ROOT``. Then
``python benchmarks/compare_runs.py BEFORE AFTER`` prints, per experiment, ``identical``
or the largest relative difference and its metric; wall-time metrics (``*wall*``,
``run_s``) are left out. Exit status 1 when a metric differs by more than ``--rtol``
(default 1e-12) or an experiment or metric is missing on one side.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from pathlib import Path

WALL = re.compile(r"wall|^run_s$")


def _numbers(path: Path) -> dict[str, float]:
    metrics = json.loads(path.read_text())
    return {k: v for k, v in metrics.items()
            if not WALL.search(k) and isinstance(v, (int, float))}


def relative(a: float, b: float) -> float:
    """``|a - b| / max(|a|, |b|)``; 0 for equal values, NaN pairs and equal infinities."""
    if a == b or (math.isnan(a) and math.isnan(b)):
        return 0.0
    if not (math.isfinite(a) and math.isfinite(b)):
        return math.inf
    return abs(a - b) / max(abs(a), abs(b))


def compare(before: Path, after: Path, rtol: float) -> bool:
    ok = True
    for run in sorted(p for p in before.iterdir() if (p / "metrics.json").is_file()):
        other = after / run.name / "metrics.json"
        if not other.is_file():
            print(f"{run.name:28s} missing in {after}")
            ok = False
            continue
        a, b = _numbers(run / "metrics.json"), _numbers(other)
        diffs = {k: relative(float(a[k]), float(b[k])) for k in a.keys() & b.keys()}
        worst = max(diffs, key=diffs.get, default=None)
        text = "identical" if worst is None or diffs[worst] == 0 else \
            f"max rel {diffs[worst]:.2e} ({worst})"
        if a.keys() ^ b.keys():
            text += f"; metrics on one side only: {sorted(a.keys() ^ b.keys())[:4]}"
            ok = False
        if worst is not None and diffs[worst] > rtol:
            ok = False
        print(f"{run.name:28s} {text}")
    return ok


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("before", type=Path)
    p.add_argument("after", type=Path)
    p.add_argument("--rtol", type=float, default=1e-12)
    args = p.parse_args()
    return 0 if compare(args.before, args.after, args.rtol) else 1


if __name__ == "__main__":
    raise SystemExit(main())
