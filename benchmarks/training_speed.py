"""Training step time: library IdentifierModule vs a bare torchdiffeq loop (same model,
batch, solver), and direct vs adjoint backprop time and peak memory (tracemalloc).

Also: step time against the hidden width ``k`` of the DNN ``W1 sigma(V1 x_hat)`` and
float32 against float64 (the ``train.precision`` choice), and the traced rk4 forward
(``TracedWindows``, the default for the library identifiers) against the eager one for the
pipeline's DNN (k = 320) and MLP (32 x 2), CPU time per step, medians of 5 alternating
rounds.

Run: ``python benchmarks/training_speed.py [--steps 30]``; prints the ratios.
"""

from __future__ import annotations

import argparse
import time
import tracemalloc

import torch
import torchdiffeq

from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.identifiers.multilayer import MultilayerDNN
from torchdnn.training.module import IdentifierModule


def make_batch(B=32, L=20, n=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"y": torch.randn(B, L + 1, n, generator=g, dtype=torch.float64),
            "u": torch.randn(B, L + 1, n, generator=g, dtype=torch.float64)}


def make_model():
    return DNNIdentifier(2, 2, A=-2.0, W1=0.3 * torch.ones(2, 2, dtype=torch.float64),
                         dtype=torch.float64)


def bare_step(model, opt, batch, period):
    """Hand-written: odeint over the window with linear interpolation of u."""
    y, u = batch["y"], batch["u"]
    K = u.shape[1]

    def f(s, x):
        pos = (s / period).clamp(0, K - 1)
        i = int(min(int(pos), K - 2))
        w = pos - i
        return model.vector_field(x, u[:, i] + w * (u[:, i + 1] - u[:, i]))

    ts = torch.arange(K, dtype=torch.float64) * period
    out = torchdiffeq.odeint(f, y[:, 0], ts, method="rk4", options={"step_size": period})
    loss = (out.transpose(0, 1)[:, 1:] - y[:, 1:]).pow(2).mean()
    opt.zero_grad()
    loss.backward()
    opt.step()


def lib_step(module, opt, batch):
    loss = module.loss_of(module(batch), batch["y"])
    opt.zero_grad()
    loss.backward()
    opt.step()


def timeit(fn, steps):
    for _ in range(3):
        fn()
    t = time.perf_counter()
    for _ in range(steps):
        fn()
    return (time.perf_counter() - t) / steps


def traced_vs_eager(batch, period, steps, rounds=5):
    """CPU ms per training step of the pipeline's models, traced and eager forward."""
    import statistics

    from torchdnn.training.baselines import MLPODE

    V1 = torch.randn(320, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    models = {"DNN k = 320": lambda: MultilayerDNN(2, 2, k=320, A=-2.0, V1=V1,
                                                      dtype=torch.float64),
              "MLP 32 x 2": lambda: MLPODE(2, 2, hidden=32)}
    for name, make in models.items():
        times = {"traced": [], "eager": []}
        mods = {}
        for label in times:
            m = make()
            mods[label] = (IdentifierModule(m, sample_period=period),
                           torch.optim.Adam(m.parameters(), 1e-3))
        mods["eager"][0]._windows = None
        for _ in range(rounds):
            for label, (mod, o) in mods.items():
                lib_step(mod, o, batch)  # warm (the first traced call traces)
                t = time.process_time()
                for _ in range(steps):
                    lib_step(mod, o, batch)
                times[label].append((time.process_time() - t) / steps)
        tr, ea = (statistics.median(times[k]) for k in ("traced", "eager"))
        print(f"{name}: traced forward {tr * 1e3:.2f} ms/step CPU, eager {ea * 1e3:.2f} "
              f"ms/step, traced/eager {tr / ea:.2f}")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=30)
    args = ap.parse_args(argv)
    from torchdnn.threads import apply

    apply()  # the library's thread policy (one intra-op thread unless TORCHDNN_THREADS)
    batch, period = make_batch(), 0.05
    m1 = make_model()
    o1 = torch.optim.Adam(m1.parameters(), 1e-3)
    t_bare = timeit(lambda: bare_step(m1, o1, batch, period), args.steps)
    m2 = make_model()
    mod = IdentifierModule(m2, sample_period=period)
    o2 = torch.optim.Adam(m2.parameters(), 1e-3)
    t_lib = timeit(lambda: lib_step(mod, o2, batch), args.steps)
    print(f"step time: bare torchdiffeq {t_bare * 1e3:.2f} ms, library module "
          f"{t_lib * 1e3:.2f} ms, overhead ratio {t_lib / t_bare:.3f}")
    traced_vs_eager(batch, period, args.steps)
    res = {}
    for adjoint in (False, True):
        m = make_model()
        mod = IdentifierModule(m, sample_period=period, adjoint=adjoint)
        o = torch.optim.Adam(m.parameters(), 1e-3)
        t = timeit(lambda mod=mod, o=o: lib_step(mod, o, batch), args.steps)
        tracemalloc.start()
        lib_step(mod, o, batch)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        res[adjoint] = (t, peak)
        print(f"{'adjoint' if adjoint else 'direct '}: {t * 1e3:.2f} ms/step, peak traced "
              f"memory {peak / 1024:.0f} KiB")
    print(f"adjoint/direct: time {res[True][0] / res[False][0]:.2f}x, memory "
          f"{res[True][1] / res[False][1]:.2f}x")
    base = None
    for k in (2, 32, 320):
        for dtype in (torch.float64, torch.float32):
            g = torch.Generator().manual_seed(0)
            m = MultilayerDNN(2, 2, k=k, A=-2.0,
                              V1=torch.randn(k, 2, generator=g, dtype=torch.float64)).to(dtype)
            mod = IdentifierModule(m, sample_period=period).to(dtype)
            o = torch.optim.Adam(m.parameters(), 1e-3)
            b = {key: v.to(dtype) for key, v in batch.items()}
            t = timeit(lambda mod=mod, o=o, b=b: lib_step(mod, o, b), args.steps)
            base = base or t
            print(f"hidden width k = {k:>3} ({2 * 2 * k:>4} parameters), "
                  f"{str(dtype).removeprefix('torch.')}: {t * 1e3:.2f} ms/step "
                  f"({t / base:.2f}x k = 2 float64)")


if __name__ == "__main__":
    main()
