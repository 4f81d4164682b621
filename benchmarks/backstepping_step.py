"""Ops and time per traced step of the backstepping loops.

``python benchmarks/backstepping_step.py [--order 2|3] [--steps N] [--partials analytic|jvp]``
prints the aten nodes of the traced RK4 step and the traced ms per step (median of the
chunks of one run of N steps), and the CPU seconds of the run.
"""

from __future__ import annotations

import argparse
import time

import torchdnn.sim.tracing as tracing
from torchdnn.control.backstepping import AdaptiveBackstepping
from torchdnn.control.backstepping_blocks import SineReference
from torchdnn.control.backstepping_loop import backstepping_loop
from torchdnn.plants.delay import GeExamplePlant, GeThirdOrderPlant
from torchdnn.sim import simulate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--order", type=int, default=2)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--partials", default=None)
    ap.add_argument("--compile", default="trace")
    a = ap.parse_args()
    a.compile = {"true": True, "false": False}.get(a.compile, a.compile)
    plant = GeExamplePlant() if a.order == 2 else GeThirdOrderPlant()
    dt = 1e-3 if a.order == 2 else 5e-3
    kw = {} if a.partials is None else {"partials": a.partials}
    ctrl = AdaptiveBackstepping(plant, gamma=2.0 if a.order == 2 else 0.2,
                                compensate=[True, False, True], use_nn=[True, True, False],
                                per_dim=3 if a.order == 2 else (3, 2, 2), **kw)
    ref = SineReference([0.5, 0.5] if a.order == 2 else [0.5],
                        [1.0, 0.5] if a.order == 2 else [1.0], order=a.order)
    loop = backstepping_loop(plant, ctrl, ref)
    nodes = {}
    orig = tracing._trace

    def counting(loop_, fn, args, eager, what):
        g = orig(loop_, fn, args, eager, what)
        nodes[what] = sum(1 for nd in g.graph.nodes() if nd.kind().startswith("aten::"))
        return g

    tracing._trace = counting
    cpu0, wall0 = time.process_time(), time.perf_counter()
    tr = simulate(loop, (0.0, a.steps * dt), dt, batch=3, record_every=10,
                  initial_history=plant.history_function("plant"), compile=a.compile,
                  progress=False)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    run_s = tr.timings.get("run_s", float("nan"))
    print(f"order {a.order} partials {a.partials or 'default'} compile {a.compile}: "
          f"aten nodes {nodes}, run_s {run_s:.3f} s for {a.steps} steps = "
          f"{1e3 * run_s / a.steps:.3f} ms/step; wall {wall:.2f} s, cpu {cpu:.2f} s; "
          f"timings { {k: round(v, 3) for k, v in tr.timings.items()} }")


if __name__ == "__main__":
    main()
