"""Train a DNN in your own torch loop, then use it in your own code.

A :class:`~torchdnn.identifiers.MultilayerDNN` is an ordinary ``nn.Module``: its
``vector_field(x_hat, u)`` is ``A x_hat + W1 sigma(V1 x_hat) + B u`` for batched
``x_hat`` (B, n) and ``u`` (B, m). Here it is fitted with a plain Adam loop through
``torchdiffeq.odeint`` to windows of simulated Van der Pol records (no Lightning, no
library trainer), saved with ``torch.save``, loaded into a fresh module, and run as a
component of the library's simulator next to the plant on a new input. Writes
``loss.png`` and ``prediction.png`` into the output folder (first argument, default
``tutorial-output/own-training-loop``).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from torchdiffeq import odeint  # noqa: E402

from torchdnn.identifiers import MultilayerDNN  # noqa: E402
from torchdnn.plants import ModifiedVanDerPol  # noqa: E402
from torchdnn.sim import ClosedLoop, simulate  # noqa: E402
from torchdnn.sim.signals import SumOfSines  # noqa: E402

DT = 0.05  # sampling period, s


def excitation(N: int, gen: torch.Generator):
    """Per-trajectory input ``u(t) = a sin(2 pi f t + ph)`` (N, 2): amplitude, Hz, rad."""
    a = 0.3 + 0.5 * torch.rand(N, 2, generator=gen, dtype=torch.float64)
    f = 0.05 + 0.3 * torch.rand(N, 2, generator=gen, dtype=torch.float64)
    ph = 2 * math.pi * torch.rand(N, 2, generator=gen, dtype=torch.float64)
    return a, f, ph


def records(N: int, horizon: float, seed: int):
    """``t`` (T,), states ``x`` (T, N, 2) of the plant under its inputs, and the inputs."""
    gen = torch.Generator().manual_seed(seed)
    plant = ModifiedVanDerPol(mu=0.5, a=0.0)
    a, f, ph = excitation(N, gen)
    x0 = 4 * torch.rand(N, 2, generator=gen, dtype=torch.float64) - 2
    t = torch.arange(0.0, horizon + DT / 2, DT, dtype=torch.float64)
    with torch.no_grad():
        x = odeint(lambda s, x: plant.equations(s, x, a * torch.sin(2 * math.pi * f * s + ph)),
                   x0, t, method="rk4", options={"step_size": DT / 4})
    return t, x, (a, f, ph)


def windows(t, x, u, length: int):
    """Every window of ``length`` samples: start times (W, 1), states (length, W, 2) and the
    input parameters per window."""
    T, N = x.shape[:2]
    starts = torch.arange(0, T - length, length // 2)
    xs = torch.stack([x[s:s + length] for s in starts], 1).flatten(1, 2)  # (L, S*N, 2)
    t0 = t[starts].repeat_interleave(N).unsqueeze(-1)
    a, f, ph = (p.repeat(len(starts), 1) for p in u)
    return t0, xs, (a, f, ph)


def main(out: Path, steps: int = 150) -> dict[str, float]:
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    t, x, u = records(N=24, horizon=8.0, seed=0)
    t0, xw, (a, f, ph) = windows(t, x, u, length=20)
    s = t[:20] - t[0]  # local time of a window

    V1 = 0.5 * torch.randn(32, 2, dtype=torch.float64)
    model = MultilayerDNN(2, 2, k=32, A=-1.0, V1=V1).double()  # x' = -x + W1 sigma(V1 x) + u
    opt = torch.optim.Adam(model.parameters(), lr=5e-2)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    losses = []
    for _step in range(steps):
        idx = torch.randint(0, xw.shape[1], (64,))
        ai, fi, phi, ti = a[idx], f[idx], ph[idx], t0[idx]

        def field(tau, xh, ai=ai, fi=fi, phi=phi, ti=ti):
            return model.vector_field(xh, ai * torch.sin(2 * math.pi * fi * (ti + tau) + phi))

        pred = odeint(field, xw[0, idx], s, method="rk4", options={"step_size": DT})
        loss = (pred - xw[:, idx]).pow(2).mean()  # free-run error over the window
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())

    # -- use it in your own code: save, load into a fresh module, simulate ------------
    torch.save(model.state_dict(), out / "dnn.pt")
    fresh = MultilayerDNN(2, 2, k=32, A=-1.0).double()
    fresh.load_state_dict(torch.load(out / "dnn.pt", weights_only=True))

    # a new input of the same kind as in training (one sine per input channel)
    exc = SumOfSines([[0.6], [0.45]], [[0.12], [0.2]], phase=[[0.5], [2.0]])
    untrained = MultilayerDNN(2, 2, k=32, A=-1.0, V1=V1).double()
    loop = ClosedLoop({"exc": exc, "plant": ModifiedVanDerPol(mu=0.5, a=0.0),
                       "dnn": fresh, "untrained": untrained},
                      {"plant.u": "exc.value", "dnn.u": "exc.value", "untrained.u": "exc.value"})
    x0 = torch.tensor([[1.0, -0.5]], dtype=torch.float64)
    with torch.no_grad():
        tr = simulate(loop, (0.0, 10.0), 0.01, record_every=5,
                      overrides={"plant.x": x0, "dnn.x_hat": x0, "untrained.x_hat": x0})
    xp = tr["plant.x"][:, 0]

    def fit(name: str) -> float:  # 100 (1 - |x - x_hat| / |x - mean x|), mean over states
        e = (tr[f"{name}.x_hat"][:, 0] - xp).norm(dim=0)
        return float((100 * (1 - e / (xp - xp.mean(0)).norm(dim=0))).mean())

    result = {"loss_first": losses[0], "loss_last": sum(losses[-10:]) / 10,
              "fit_trained": fit("dnn"), "fit_untrained": fit("untrained")}

    fig, ax = plt.subplots(figsize=(7, 3))
    ax.semilogy(losses)
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("window MSE")
    fig.savefig(out / "loss.png", dpi=80, bbox_inches="tight")
    plt.close(fig)

    fig, axes = plt.subplots(2, 1, figsize=(7, 4.5), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(tr.t, xp[:, i], label="plant")
        ax.plot(tr.t, tr["dnn.x_hat"][:, 0, i], "--", label="trained DNN (free run)")
        ax.plot(tr.t, tr["untrained.x_hat"][:, 0, i], ":", label="untrained")
        ax.set_ylabel(f"x{i + 1}")
    axes[0].legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("t [s]")
    fig.savefig(out / "prediction.png", dpi=80, bbox_inches="tight")
    plt.close(fig)
    return result


if __name__ == "__main__":
    folder = Path(sys.argv[1] if len(sys.argv) > 1 else "tutorial-output/own-training-loop")
    res = main(folder)
    for k, v in res.items():
        print(f"{k}: {v:.4g}")
    assert res["loss_last"] < 0.2 * res["loss_first"], res
    assert res["fit_trained"] > res["fit_untrained"] + 15, res
