"""Time and score each observer-estimation variant alone (the experiment runs all ten in
one simulation, so its wall time is not per variant).

For every variant of :data:`torchdnn.studies.observers.estimation.VARIANTS` and noise in
{0, d}: a loop with the plant, the input, (the noise) and that observer only, the
experiment's defaults (20 s, dt = 0.02, Heun); prints the x2 error ratio (RMS error /
RMS x2 over the second half, the same for every repeat) and the simulation's wall and
CPU time, median [min, max] over ``--repeats`` runs (import and design excluded).

Usage: ``python benchmarks/observer_variants.py [--repeats N]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

from torchdnn.sim import ClosedLoop, simulate
from torchdnn.studies.observers.design import ESTIMATION_DEFAULTS, VARIANTS, measured_bandwidth
from torchdnn.studies.observers.estimation import estimation_loop


def _sub_loop(full: ClosedLoop, name: str) -> ClosedLoop:
    """The blocks of ``full`` that variant ``name`` needs (its own, plant, input, noise,
    and for high_gain / ekf the DNN observer block, without its law, that forms y) with
    their wires."""
    keep = {"plant", "u", "r", "xi", f"obs_{name}", f"law_{name}"}
    if name.split("_noisy")[0] in ("high_gain", "ekf"):
        keep.add(f"obs_dnn_observer{'_noisy' if name.endswith('_noisy') else ''}")
    blocks = {k: v for k, v in full.blocks.items() if k in keep}
    wires = {d: s for d, s in full.wiring.items()
             if d.split(".")[0] in blocks and s.split(".")[0] in blocks}
    return ClosedLoop(blocks, wires)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    cfg = dict(ESTIMATION_DEFAULTS)
    bw = cfg["bandwidth_factor"] * measured_bandwidth(cfg)
    full, x_hat = estimation_loop(cfg, bw)
    print(f"bandwidth {bw:.4g} rad/s\n")
    print("| variant | x2 error / x2 RMS | wall s | cpu s |\n|---|---|---|---|")
    for name, sig in x_hat.items():
        walls, cpus, ratio = [], [], float("nan")
        for _ in range(args.repeats):
            loop = _sub_loop(full, name)
            w0, c0 = time.perf_counter(), time.process_time()
            tr = simulate(loop, (0.0, cfg["t_end"]), cfg["dt"], method=cfg["method"],
                          record_every=cfg["record_every"], progress=False)
            walls.append(time.perf_counter() - w0)
            cpus.append(time.process_time() - c0)
            x2, sel = tr["plant.x"][:, 0, 1], tr.t >= cfg["transient"]
            err = (tr[sig][:, 0, 1] - x2)[sel].pow(2).mean().sqrt()
            ratio = float(err / x2[sel].pow(2).mean().sqrt())
        label = VARIANTS[name.split("_noisy")[0]][0] + (" (noisy)" if "noisy" in name else "")

        def fmt(v):
            return f"{statistics.median(v):.2f} [{min(v):.2f}, {max(v):.2f}]"

        print(f"| {label} | {ratio:.4g} | {fmt(walls)} | {fmt(cpus)} |")


if __name__ == "__main__":
    main()
