"""Is the full Ge-Hong-Lee controller's loss of tracking a step-size instability?

``python benchmarks/backstepping_stability.py [--dt 2e-3] [--eps0 1.0] [--t-end 40]
[--partials jvp|analytic] [--every 10] [--tail 150]`` simulates the full controller of
``delay-backstepping`` alone (one sample: compensation and networks on) with RK4 at
``--dt``, then linearises the loop at recorded states: every ``--every``-th record and
every record of the last ``--tail`` records before the end (or the divergence). At each
it takes the Jacobian of the loop's right-hand side in the flat state (central
differences, all columns in one batched evaluation; the delayed plant state is held at
its recorded value, interpolated linearly between records) and prints the largest
``|R(dt lambda)|`` over the decaying modes for dt = 1e-3 and 2e-3 (RK4's stability
polynomial ``R``: above 1, the step itself amplifies a mode that the loop damps).

It prints the divergence time (or "bounded"), the largest ``|lambda|`` and, per step,
the largest ``|R|`` and the fraction of checked states where it exceeds 1 + 1e-4.
"""

from __future__ import annotations

import argparse
import time

import torch

from torchdnn.control.backstepping import AdaptiveBackstepping
from torchdnn.control.backstepping_blocks import SineReference
from torchdnn.control.backstepping_loop import backstepping_loop
from torchdnn.plants.delay import GeExamplePlant
from torchdnn.sim import simulate
from torchdnn.sim.integrators import stability_factor

STEPS = (1e-3, 2e-3)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dt", type=float, default=2e-3)
    ap.add_argument("--eps0", type=float, default=1.0)
    ap.add_argument("--t-end", type=float, default=40.0)
    ap.add_argument("--partials", default="jvp")
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--tail", type=int, default=150)
    a = ap.parse_args()
    torch.set_num_threads(1)
    plant = GeExamplePlant()
    ctrl = AdaptiveBackstepping(plant, eps0=a.eps0, partials=a.partials)
    loop = backstepping_loop(plant, ctrl, SineReference([0.5, 0.5], [1.0, 0.5], order=2))
    start = time.perf_counter()
    tr = simulate(loop, (0.0, a.t_end), a.dt, record_every=max(1, round(0.01 / a.dt)),
                  initial_history=plant.history_function("plant"), on_divergence="return",
                  progress=False)
    print(f"dt {a.dt:g} s, eps0 {a.eps0:g}, partials {a.partials}: {tr.status} "
          f"{tr.message[:90]} ({time.perf_counter() - start:.0f} s)")
    t = tr.t
    X = torch.cat([tr[f"{s.component}.{s.name}"].reshape(len(t), -1) for s in loop.slots], -1)
    xs, h_rec = tr["plant.x"][:, 0], float(t[1] - t[0])
    last = int(torch.isfinite(X).all(-1).nonzero().max())
    rows = sorted(set(range(0, last + 1, a.every)) | set(range(max(0, last - a.tail), last + 1)))

    def delayed(s: float) -> torch.Tensor:  # the plant state at time s (recorded)
        if s <= 0:
            phi = plant.initial_history(torch.tensor(s, dtype=torch.float64))
            return xs[0] if phi is None else torch.as_tensor(phi, dtype=torch.float64)
        i = min(int(s / h_rec), len(t) - 2)
        w = (s - float(t[i])) / h_rec
        return (1 - w) * xs[i] + w * xs[i + 1]

    lam_max, worst = 0.0, {dt: [] for dt in STEPS}
    for r in rows:
        x, tr_t = X[r], t[r]
        h = 1e-6 * x.abs().clamp_min(1.0)
        xb = torch.cat([x + torch.diag(h), x - torch.diag(h)])
        now, rows_b = float(tr_t), xb.shape[0]

        def history(_signal: str, tau, now=now, rows=rows_b) -> torch.Tensor:
            return delayed(now - float(tau)).expand(rows, -1)

        with torch.no_grad():
            d, _ = loop.evaluate(tr_t, xb, history)
        n = len(x)
        ev = torch.linalg.eigvals(((d[:n] - d[n:]) / (2 * h[:, None])).T)
        lam_max = max(lam_max, float(ev.abs().max()))
        decaying = ev[ev.real < -1e-9]
        for dt in STEPS:
            worst[dt].append(float(stability_factor(dt * decaying, "rk4").max())
                             if decaying.numel() else 0.0)
    print(f"checked {len(rows)} states up to t = {float(t[last]):.2f} s; largest |lambda| "
          f"{lam_max:.4g} 1/s")
    for dt in STEPS:
        f = torch.tensor(worst[dt])
        print(f"  RK4 at dt = {dt:g} s: largest |R(dt lambda)| {float(f.max()):.4f}, "
              f"states with |R| > 1 + 1e-4: {float((f > 1 + 1e-4).double().mean()):.1%}")


if __name__ == "__main__":
    main()
