"""What a traced step costs: the operations of every traced graph of an experiment.

``PYTHONPATH=. python benchmarks/traced_ops.py NAME [key=value ...] [--first] [--calls N]``
runs experiment ``NAME`` (with the ``--set``-style overrides) and, for each graph the
simulator traces (the step and the outputs at a record time), prints:

* ``aten`` nodes of the recorded graph and ``executed`` nodes of the graph TorchScript's
  optimised executor runs after its warm-up (common-subexpression elimination merges
  equal computations, so this is the count that costs; ``prim::Constant`` excluded);
* the median microseconds per call of the step graph over 5 rounds of ``--calls`` calls
  under ``torch.inference_mode`` (as the simulator replays it);
* the most frequent executed operations;
* the pairs of its scalar constants that the optimised executor would merge
  (:func:`torchdnn.sim.tracing.mergeable_constants`; such a graph replays unoptimised).

``--first`` stops after the first traced step and its outputs (the long backstepping
runs). One intra-op thread.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import statistics
import time

import torch

import torchdnn.sim.tracing as tracing
import torchdnn.threads as threads
from torchdnn.runner.base import run_experiment


class _Enough(Exception):
    """Raised after the first traced step and outputs with ``--first``."""


def _executed(graph, args: tuple) -> collections.Counter:
    with torch.inference_mode():
        for _ in range(3):
            graph(*args)
    run = torch.jit.last_executed_optimized_graph()
    return collections.Counter(n.kind() for n in run.nodes() if n.kind() != "prim::Constant")


def _us_per_call(graph, args: tuple, calls: int) -> float:
    rounds = []
    with torch.inference_mode():
        for _ in range(5):
            start = time.perf_counter()
            for _ in range(calls):
                graph(*args)
            rounds.append((time.perf_counter() - start) / calls * 1e6)
    return statistics.median(rounds)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("name")
    ap.add_argument("overrides", nargs="*", help="key=value, as torchdnn run --set")
    ap.add_argument("--first", action="store_true")
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--out", default="runs/traced-ops")
    a = ap.parse_args()
    threads.apply(None)
    graphs = []
    trace = tracing._trace

    def recording(loop, fn, args, eager, what):
        g = trace(loop, fn, args, eager, what)
        graphs.append((what, g, args, loop))
        if a.first and what == "outputs":
            raise _Enough
        return g

    tracing._trace = recording
    with contextlib.suppress(_Enough):
        run_experiment(a.name, out=f"{a.out}/{a.name}", overrides=a.overrides, force=True,
                       progress=False)
    for what, g, args, loop in graphs:
        for p in loop.parameters():
            p.requires_grad_(False)
        aten = sum(1 for n in g.graph.nodes() if n.kind().startswith("aten::"))
        ops = _executed(g, args)
        line = f"{what}: aten {aten}, executed {sum(ops.values())}"
        if what == "step":
            line += f", {_us_per_call(g, args, a.calls):.1f} us per call"
        print(line)
        print("  most frequent:", ", ".join(f"{k.split('::')[-1]} {v}"
                                            for k, v in ops.most_common(12)))
        print("  mergeable constants:", tracing.mergeable_constants(g.graph) or "none")


if __name__ == "__main__":
    main()
