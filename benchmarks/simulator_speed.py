"""Simulator speed: torchdnn (eager and compiled RK4) vs torchdiffeq.odeint(method="rk4").

Same vector field (the ``lorenz-identification`` loop: Lorenz plant + DNN identifier +
Riccati law, 15 states), same dt = 1e-3, float64, one thread, one process. Prints
steps/s and the ratios to torchdiffeq at B = 1 and B = 1024; compile time is reported
separately. Usage: ``python benchmarks/simulator_speed.py [--steps 2000] [--json out.json]``.
"""

from __future__ import annotations

import argparse
import json
import time

import torch
import torchdiffeq

from torchdnn.experiments.identification import lorenz_identification_loop
from torchdnn.sim import simulate

DT = 1e-3


def _time_library(loop, batch: int, steps: int, compile: bool, chunk: int) -> tuple[float, float]:
    t_end = steps * DT
    if compile:  # warm-up call compiles; its time is the compile time
        t0 = time.perf_counter()
        simulate(loop, (0, chunk * DT), DT, batch=batch, record_every=chunk, compile=True,
                 progress=False)
        compile_s = time.perf_counter() - t0
    else:
        compile_s = 0.0
    t0 = time.perf_counter()
    simulate(loop, (0, t_end), DT, batch=batch, record_every=chunk, compile=compile,
             progress=False)
    return steps / (time.perf_counter() - t0), compile_s


def _time_torchdiffeq(loop, batch: int, steps: int) -> float:
    x0 = loop.initial_state(batch)
    t = torch.linspace(0, steps * DT, steps + 1, dtype=torch.float64)
    with torch.no_grad():
        t0 = time.perf_counter()
        torchdiffeq.odeint(loop.rhs, x0, t, method="rk4")
        return steps / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--chunk", type=int, default=10, help="steps per compiled chunk")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 1024])
    p.add_argument("--json", default=None)
    args = p.parse_args()
    torch.set_num_threads(1)
    loop = lorenz_identification_loop()
    rows = []
    for batch in args.batches:
        steps = args.steps if batch == 1 else max(200, args.steps // 4)
        ref = _time_torchdiffeq(loop, batch, steps)
        eager, _ = _time_library(loop, batch, steps, False, args.chunk)
        comp, compile_s = _time_library(loop, batch, steps, True, args.chunk)
        row = {"batch": batch, "steps": steps, "torchdiffeq_steps_per_s": ref,
               "eager_steps_per_s": eager, "compiled_steps_per_s": comp,
               "eager_vs_torchdiffeq": eager / ref, "compiled_vs_torchdiffeq": comp / ref,
               "compile_s": compile_s}
        rows.append(row)
        print(f"B={batch:5d}: torchdiffeq {ref * batch:11.0f} scenario-steps/s | "
              f"eager {eager / ref:5.2f}x | compiled {comp / ref:6.2f}x "
              f"(compile {compile_s:.1f} s)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
