"""Cost of one right-hand side and one Jacobian of the distillation column's open loop
(the calls the stiff solvers make thousands of times, :mod:`torchdnn.sim.stiff`).

Prints the number of torch operations of one ``loop.rhs`` call (deterministic, so it
compares checkouts on a busy machine) and the CPU time per ``loop.rhs`` call (B = 1)
and per Jacobian (``--jacobian``: ``"fd-forward"``, the column experiments' mode, B = 76, or
``"fd"``, B = 150), median [min, max] of ``--rounds`` rounds, under
``torch.no_grad`` and under ``torch.inference_mode`` (the column experiments' mode).
The state moves a little between calls, so the bubble-point Newton iteration works as
in a solve.

Usage: ``python benchmarks/column_rhs.py [--rounds 15] [--jacobian fd-forward]``; run it
from two checkouts (e.g. ``PYTHONPATH=/path/to/other python benchmarks/column_rhs.py``) to compare.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from torch.profiler import profile

from torchdnn.plants.distillation import DistillationColumn
from torchdnn.sim.signals import Constant
from torchdnn.sim.stiff import loop_jacobian
from torchdnn.studies.column.run import STIFF_OPTIONS, column_loop


def openloop():
    col = DistillationColumn(u_nominal=(4.0, 3.5), feed_nominal=(2.0, 2.0),
                             enthalpy="equimolar", vapour_feed="same")
    return column_loop(col, {"u": Constant([4.0, 3.5])}, {"plant.u": "u.value"},
                       feed=Constant([2.0, 2.0]), z=Constant(col.z_nominal))


def op_count(loop, t, x) -> int:
    """Top-level torch operations of one right-hand side (after a warm-up call)."""
    loop.rhs(t, x)
    with profile() as prof:
        loop.rhs(t, x * (1 + 1e-4))
    return sum(1 for e in prof.events() if e.cpu_parent is None)


def cpu_ms(fn, calls: int) -> float:
    start = time.process_time()
    for i in range(calls):
        fn(i)
    return (time.process_time() - start) / calls * 1e3


def fmt(v: list[float]) -> str:
    return f"{statistics.median(v):.3f} ms [{min(v):.3f}, {max(v):.3f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--jacobian", choices=("fd-forward", "fd"), default=STIFF_OPTIONS["jacobian"])
    args = ap.parse_args()
    torch.set_num_threads(1)
    loop = openloop()
    x0 = loop.initial_state(1)
    t = torch.tensor(5.0, dtype=torch.float64)
    modes = {"no_grad": torch.no_grad, "inference_mode": torch.inference_mode}
    with torch.no_grad():
        print(f"torch operations per rhs: {op_count(loop, t, x0)}")
    rhs = {m: [] for m in modes}
    jac = {m: [] for m in modes}
    for _ in range(args.rounds):  # modes interleaved round by round
        for m, mode in modes.items():
            with mode():
                rhs[m].append(cpu_ms(lambda i: loop.rhs(t, x0 * (1 + 1e-4 * i)), 40))
                jac[m].append(cpu_ms(lambda i: loop_jacobian(loop, t, x0 * (1 + 1e-4 * i),
                                                              args.jacobian), 3))
    for m in modes:
        print(f"{m:15s} rhs (B = 1) {fmt(rhs[m])}   {args.jacobian} Jacobian {fmt(jac[m])}")


if __name__ == "__main__":
    main()
