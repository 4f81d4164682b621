"""Run every registered experiment with its defaults and print a Markdown table of the
metrics (the README's experiment table is made with this script).

Usage: ``python benchmarks/experiments_table.py [--out runs/table] [--only NAME ...]
[--metrics N]``. Each run writes its contract files under ``--out/NAME``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from torchdnn.experiments import load_all, run_experiment


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="runs/table")
    p.add_argument("--only", nargs="*", default=None)
    p.add_argument("--metrics", type=int, default=4, help="metrics shown per experiment")
    args = p.parse_args()
    rows = []
    for name in sorted(load_all()):
        if args.only and name not in args.only:
            continue
        start = time.perf_counter()
        result, out = run_experiment(name, out=Path(args.out) / name, progress=False)
        wall = time.perf_counter() - start
        shown = list(result.metrics.items())[: args.metrics]
        cells = ", ".join(f"{k} = {v:.3g}" for k, v in shown)
        rows.append(f"| `{name}` | {result.status} | {cells} | {wall:.0f} s |")
        print(rows[-1], flush=True)
        (Path(args.out) / "table.json").write_text(json.dumps(rows, indent=1))
    print("\n| experiment | status | metrics (defaults) | wall |\n|---|---|---|---|")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
