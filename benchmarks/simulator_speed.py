"""Simulator speed: torchdnn (eager and compiled RK4) against torchdiffeq's rk4.

The system is the ``lorenz-identification`` loop with the Riccati law (Lorenz plant +
DNN identifier + ``W1' = -K1 P D sigma^T``, 15 states), float64, one thread, dt = 1e-3,
recorded every ``--chunk`` steps. Rows, at each batch size B:

* ``hand-written torchdiffeq`` (the baseline): the same vector field written by hand as
  one plain torch function, ``torchdiffeq.odeint(f, x0, t_record, method="rk4",
  options={"step_size": dt})`` under ``torch.no_grad()``, as a user would write it;
* ``torchdiffeq on loop.rhs``: the same call on the library's right-hand side;
* ``torchdnn eager`` / ``traced`` / ``compiled``: ``simulate(..., compile=False /
  "trace" (the default: a TorchScript trace of one step, made per run) / True)`` (the
  compile time of the warm-up call is reported separately).

Plus the sliding-mode identification loop (history reads, heun, dt = 2e-3, the
experiment's defaults) and the adaptive path (Van der Pol, mu = 1, over 20 s, recorded
every 0.01 s at rtol = atol = 1e-9: right-hand-side calls against one bare
``torchdiffeq.odeint`` call on the same grid, and the error against scipy at 1e-12).

Every timing is repeated ``--repeats`` times, the variants interleaved within each
round (so a load change hits all of them); the ratios are computed per round and
reported as median [min, max]. ``--baseline-src DIR`` also times the sliding-mode loop
with the ``torchdnn`` found under DIR (e.g. an unpacked ``git archive`` of an older
commit), interleaved with this tree, in fresh subprocesses.

Usage: ``python benchmarks/simulator_speed.py [--steps 2000] [--repeats 5]
[--batches 1 1024] [--no-compiled] [--baseline-src DIR] [--json out.json]``;
``--compile-time B`` only times one compilation (run it twice for the warm cache).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import torch
import torchdiffeq

from torchdnn.sim import ClosedLoop, Component, simulate
from torchdnn.studies.chaos.identification import lorenz_identification_loop

DT = 1e-3


def hand_written_rhs(loop: ClosedLoop):
    """The lorenz-identification vector field as one plain torch function of the flat
    state (plant x 0:3, x_hat 3:6, W1 6:15), with the loop's A, P and K1."""
    A = loop.blocks["dnn"].A.detach().clone()
    P = loop.blocks["law"].P.detach().clone()
    K1 = float(loop.blocks["law"].K1)
    plant = loop.blocks["plant"]
    s_, r_, b_ = plant.s, plant.r, plant.b

    def f(t, x):
        p, xh, W = x[:, 0:3], x[:, 3:6], x[:, 6:15].reshape(-1, 3, 3)
        x1, x2, x3 = p.unbind(-1)
        dp = torch.stack([s_ * (x2 - x1), r_ * x1 - x2 - x1 * x3, -b_ * x3 + x1 * x2], -1)
        sig = 2 * torch.sigmoid(2 * xh) - 0.5
        dxh = (A * xh.unsqueeze(-2)).sum(-1) + (W * sig.unsqueeze(-2)).sum(-1)
        PD = (P * (xh - p).unsqueeze(-2)).sum(-1)
        dW = -K1 * PD.unsqueeze(-1) * sig.unsqueeze(-2)
        return torch.cat([dp, dxh, dW.reshape(-1, 9)], -1)

    return f


def _odeint_steps_per_s(f, x0, steps: int, chunk: int) -> float:
    t = torch.arange(0, steps + 1, chunk, dtype=torch.float64) * DT
    with torch.no_grad():
        start = time.perf_counter()
        torchdiffeq.odeint(f, x0, t, method="rk4", options={"step_size": DT})
        return steps / (time.perf_counter() - start)


def _simulate_steps_per_s(loop, batch: int, steps: int, chunk: int, compile) -> float:
    start = time.perf_counter()
    simulate(loop, (0, steps * DT), DT, batch=batch, record_every=chunk, compile=compile,
             progress=False)
    return steps / (time.perf_counter() - start)


def _summary(values: list[float]) -> dict[str, float]:
    return {"median": statistics.median(values), "min": min(values), "max": max(values)}


def _fmt(s: dict[str, float], unit: str = "x") -> str:
    return f"{s['median']:.2f}{unit} [{s['min']:.2f}, {s['max']:.2f}]"


def bench_batch(batch: int, steps: int, chunk: int, repeats: int, compiled: bool) -> dict:
    loop = lorenz_identification_loop()
    hand = hand_written_rhs(loop)
    x0 = loop.initial_state(batch)
    torch.testing.assert_close(hand(0.0, x0), loop.rhs(torch.tensor(0.0, dtype=x0.dtype), x0))
    compile_s = None
    if compiled:
        start = time.perf_counter()
        simulate(loop, (0, chunk * DT), DT, batch=batch, record_every=chunk, compile=True,
                 progress=False)
        compile_s = time.perf_counter() - start
    variants = {"hand_torchdiffeq": lambda: _odeint_steps_per_s(hand, x0, steps, chunk),
                "loop_rhs_torchdiffeq": lambda: _odeint_steps_per_s(loop.rhs, x0, steps, chunk),
                "eager": lambda: _simulate_steps_per_s(loop, batch, steps, chunk, False),
                "traced": lambda: _simulate_steps_per_s(loop, batch, steps, chunk, "trace")}
    if compiled:
        variants["compiled"] = lambda: _simulate_steps_per_s(loop, batch, steps, chunk, True)
    for fn in variants.values():  # warm-up (allocator, first calls)
        fn()
    rates: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(repeats):
        for k, fn in variants.items():
            rates[k].append(fn())
    base = rates["hand_torchdiffeq"]
    row = {"batch": batch, "steps": steps, "compile_s": compile_s,
           "steps_per_s": {k: _summary(v) for k, v in rates.items()},
           "vs_hand_torchdiffeq": {k: _summary([a / b for a, b in zip(v, base, strict=True)])
                                   for k, v in rates.items() if k != "hand_torchdiffeq"},
           "eager_vs_loop_rhs_torchdiffeq": _summary(
               [a / b for a, b in zip(rates["eager"], rates["loop_rhs_torchdiffeq"],
                                      strict=True)])}
    return row


SLIDING_CODE = """
import json, sys, time, torch
torch.set_num_threads(1)
from torchdnn.studies.chaos.identification import identification_defaults, identification_loop
from torchdnn.plants import Lorenz
from torchdnn.sim import simulate
cfg = identification_defaults([1.0, -5.0, 0.0])
loop = identification_loop(Lorenz(), cfg)
steps = int(sys.argv[1])
mode = {"True": True, "False": False}.get(sys.argv[2], sys.argv[2])
kw = {} if mode == "default" else {"compile": mode}
simulate(loop, (0, 50 * cfg["dt"]), cfg["dt"], method="heun", record_every=5, progress=False,
         **kw)
start = time.perf_counter()
simulate(loop, (0, steps * cfg["dt"]), cfg["dt"], method="heun", record_every=5,
         progress=False, **kw)
print(json.dumps({"steps_per_s": steps / (time.perf_counter() - start),
                  "module": __import__("torchdnn").__file__}))
"""


def _sliding_once(steps: int, src: str | None, mode: str = "default") -> float:
    env = dict(os.environ)
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if src is not None:
        env["PYTHONPATH"] = os.pathsep.join([src, env.get("PYTHONPATH", "")])
    # `python -c` puts the working directory first on sys.path: run inside the tree
    out = subprocess.run([sys.executable, "-c", SLIDING_CODE, str(steps), mode], env=env,
                         cwd=src or here, capture_output=True, text=True, check=True)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    if src is not None and not got["module"].startswith(os.path.abspath(src)):
        raise RuntimeError(f"--baseline-src: imported {got['module']}, not from {src}")
    return got["steps_per_s"]


def bench_sliding(steps: int, repeats: int, baseline_src: str | None) -> dict:
    """This tree at its default stepping (traced) and eager, and ``baseline_src`` at its
    default, interleaved in fresh processes."""
    now, eager, before = [], [], []
    for _ in range(repeats):
        now.append(_sliding_once(steps, None))
        eager.append(_sliding_once(steps, None, "False"))
        if baseline_src:
            before.append(_sliding_once(steps, baseline_src))
    row = {"steps": steps, "steps_per_s": _summary(now), "eager_steps_per_s": _summary(eager)}
    if baseline_src:
        row["baseline_steps_per_s"] = _summary(before)
        row["speedup"] = _summary([a / b for a, b in zip(now, before, strict=True)])
        row["eager_speedup"] = _summary([a / b for a, b in zip(eager, before, strict=True)])
    return row


class VanDerPol(Component):
    """``x1' = x2``, ``x2' = mu (1 - x1^2) x2 - x1`` (mu = 1), x(0) = (2, 0)."""

    def __init__(self, mu: float = 1.0):
        super().__init__()
        self.mu = mu
        self.state_shapes = {"x": (2,)}

    def initial_state(self, batch, dtype, device):
        return {"x": torch.tensor([[2.0, 0.0]], dtype=dtype, device=device).expand(batch, 2)}

    def derivatives(self, t, state, inputs):
        x1, x2 = state["x"].unbind(-1)
        return {"x": torch.stack([x2, self.mu * (1 - x1 * x1) * x2 - x1], -1)}


def bench_adaptive(repeats: int) -> dict:
    loop = ClosedLoop({"vdp": VanDerPol()})
    t_end, dt, tol = 20.0, 0.01, 1e-9
    calls = {"n": 0}

    def f(t, x):
        calls["n"] += 1
        return loop.rhs(t, x)

    grid = torch.linspace(0, t_end, int(round(t_end / dt)) + 1, dtype=torch.float64)
    x0 = loop.initial_state(1)
    times_lib, times_bare = [], []
    for _ in range(repeats):
        start = time.perf_counter()
        tr = simulate(loop, (0, t_end), dt, method="dopri5", rtol=tol, atol=tol,
                      progress=False)
        times_lib.append(time.perf_counter() - start)
        calls["n"] = 0
        start = time.perf_counter()
        with torch.no_grad():
            bare = torchdiffeq.odeint(f, x0, grid, method="dopri5", rtol=tol, atol=tol)
        times_bare.append(time.perf_counter() - start)
    row = {"rhs_calls": tr.timings["rhs_calls"], "bare_odeint_rhs_calls": calls["n"],
           "rhs_ratio": tr.timings["rhs_calls"] / calls["n"],
           "wall_s": _summary(times_lib), "bare_wall_s": _summary(times_bare),
           "max_diff_to_bare": float((tr["vdp.x"][:, 0] - bare[:, 0]).abs().max())}
    try:
        from scipy.integrate import solve_ivp

        ref = solve_ivp(lambda t, x: [x[1], (1 - x[0] ** 2) * x[1] - x[0]], (0, t_end),
                        [2.0, 0.0], method="DOP853", rtol=1e-12, atol=1e-12,
                        t_eval=grid.numpy())
        row["max_error_vs_scipy"] = float(abs(tr["vdp.x"][:, 0].numpy() - ref.y.T).max())
    except ImportError:  # pragma: no cover
        pass
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=2000, help="steps at B = 1 (B > 1: / 4)")
    p.add_argument("--chunk", type=int, default=10, help="record every (steps)")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 1024])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--no-compiled", action="store_true", help="skip the compiled rows")
    p.add_argument("--sliding-steps", type=int, default=2000)
    p.add_argument("--baseline-src", default=None,
                   help="folder holding an older torchdnn for the sliding-mode comparison")
    p.add_argument("--skip", nargs="*", default=[], choices=["rk4", "sliding", "adaptive"])
    p.add_argument("--compile-time", type=int, default=None, metavar="B",
                   help="only compile the B-scenario chunk once and print its compile time "
                   "(run twice: the second process finds inductor's on-disk cache warm)")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    if args.compile_time is not None:
        torch.set_num_threads(1)
        start, cpu = time.perf_counter(), time.process_time()
        tr = simulate(lorenz_identification_loop(), (0, args.chunk * DT), DT,
                      batch=args.compile_time, record_every=args.chunk, compile=True,
                      progress=False)
        print(f"B={args.compile_time}: compile {tr.timings['compile_s']:.1f} s "
              f"(process: {time.perf_counter() - start:.1f} s wall, "
              f"{time.process_time() - cpu:.1f} s CPU); load average {os.getloadavg()}")
        return
    if args.repeats < 1:
        p.error("--repeats: expected >= 1")
    torch.set_num_threads(1)
    report: dict = {"threads": 1, "repeats": args.repeats,
                    "load_average_start": os.getloadavg()}
    if "rk4" not in args.skip:
        report["rk4"] = []
        for batch in args.batches:
            steps = args.steps if batch == 1 else max(200, args.steps // 4)
            row = bench_batch(batch, steps, args.chunk, args.repeats, not args.no_compiled)
            report["rk4"].append(row)
            ratios = row["vs_hand_torchdiffeq"]
            base = row["steps_per_s"]["hand_torchdiffeq"]
            line = (f"B={batch:5d}: hand-written torchdiffeq {base['median'] * batch:10.0f} "
                    f"scenario-steps/s | loop.rhs torchdiffeq "
                    f"{_fmt(ratios['loop_rhs_torchdiffeq'])} | eager {_fmt(ratios['eager'])} | "
                    f"traced {_fmt(ratios['traced'])}")
            if "compiled" in ratios:
                line += (f" | compiled {_fmt(ratios['compiled'])} (compile "
                         f"{row['compile_s']:.1f} s)")
            print(line, flush=True)
    if "sliding" not in args.skip:
        row = bench_sliding(args.sliding_steps, args.repeats, args.baseline_src)
        report["sliding_mode"] = row
        line = (f"sliding-mode loop (heun, history reads): traced "
                f"{_fmt(row['steps_per_s'], '')}, eager {_fmt(row['eager_steps_per_s'], '')}"
                " steps/s")
        if "speedup" in row:
            line += (f" vs {_fmt(row['baseline_steps_per_s'], '')} with --baseline-src: "
                     f"traced {_fmt(row['speedup'])}, eager {_fmt(row['eager_speedup'])}")
        print(line, flush=True)
    if "adaptive" not in args.skip:
        row = bench_adaptive(args.repeats)
        report["adaptive"] = row
        print(f"adaptive (Van der Pol, dopri5, 1e-9, 2001 records): {row['rhs_calls']:.0f} "
              f"right-hand sides vs {row['bare_odeint_rhs_calls']} for one bare odeint "
              f"({row['rhs_ratio']:.3f}x); wall {_fmt(row['wall_s'], ' s')} vs "
              f"{_fmt(row['bare_wall_s'], ' s')}; max error vs scipy "
              f"{row.get('max_error_vs_scipy', float('nan')):.2g}", flush=True)
    report["load_average_end"] = os.getloadavg()
    print(f"load average (1, 5, 15 min) at start {report['load_average_start']}, "
          f"end {report['load_average_end']}")
    if args.json:
        from pathlib import Path

        from torchdnn.io import atomic_write_json

        atomic_write_json(Path(args.json), report)


if __name__ == "__main__":
    main()
