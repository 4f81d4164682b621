"""Estimate an unmeasured state: a DNN observer sees only ``y = x1`` of a Van der Pol
oscillator and estimates its velocity ``x2``.

The chain-form DNN observer (``A = A0 - L C`` with both poles at -10 rad/s, the network
in the row where the unknown dynamics enter, learning law book 6.45 with the
quasi-static error map) runs next to the same observer without learning (weights fixed at
zero: then it is a plain high-gain observer), in one closed loop. Writes ``estimate.png`` and
``error.png`` into the output folder (first argument, default
``tutorial-output/unmeasured-state``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from torchdnn.observers import (  # noqa: E402
    DNNObserver,
    ObserverLaw,
    chain_gains,
    observer_riccati,
    observer_wiring,
)
from torchdnn.plants import ModifiedVanDerPol  # noqa: E402
from torchdnn.sim import ClosedLoop, simulate  # noqa: E402


def observer() -> DNNObserver:
    A, L = chain_gains(10.0, 2)  # A = A0 - L C, both poles at -10 rad/s
    V1 = 0.5 * torch.randn(20, 2, generator=torch.Generator().manual_seed(0),
                           dtype=torch.float64)  # a fixed random hidden layer, 20 units
    return DNNObserver(2, C=[[1.0, 0.0]], m=2, A=A, Ly=L, k=20, V1=V1, input_mode="direct",
                       network_rows=[1])


def main(out: Path) -> dict[str, float]:
    out.mkdir(parents=True, exist_ok=True)
    learning, fixed = observer(), observer()
    design = observer_riccati(learning, Lambda4=30.0, Lambda_d=3.0, Lambda_xi2=1e4)
    law = ObserverLaw(learning, design, K1=2.0, robust=False, state_term=False,
                      learn_hidden=False, error_map="quasi_static", t_on=1.0)
    loop = ClosedLoop(  # "hg" has no law: its weights stay at their initial value, 0
        {"plant": ModifiedVanDerPol(), "dnn": learning, "law": law, "hg": fixed},
        observer_wiring("dnn", law="law", weights=learning.weight_names)
        | observer_wiring("hg"))
    tr = simulate(loop, (0.0, 20.0), 0.02, method="heun")

    x2 = tr["plant.x"][:, 0, 1]
    late = tr.t >= 10.0
    scale = float(x2[late].pow(2).mean().sqrt())
    result = {name: float((tr[f"{name}.x_hat"][:, 0, 1] - x2)[late].pow(2).mean().sqrt()) / scale
              for name in ("dnn", "hg")}

    t = tr.t.numpy()
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, x2, label="x2 (not measured)")
    ax.plot(t, tr["dnn.x_hat"][:, 0, 1], "--", label="DNN observer")
    ax.plot(t, tr["hg.x_hat"][:, 0, 1], ":", label="without learning (high gain)")
    ax.set_xlabel("t [s]")
    ax.legend(fontsize=8)
    fig.savefig(out / "estimate.png", dpi=80, bbox_inches="tight")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 3))
    for name, label in (("dnn", "DNN observer"), ("hg", "without learning")):
        ax.plot(t, (tr[f"{name}.x_hat"][:, 0, 1] - x2).abs(), label=label)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("|x2_hat - x2|")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    fig.savefig(out / "error.png", dpi=80, bbox_inches="tight")
    plt.close(fig)
    return result


if __name__ == "__main__":
    folder = Path(sys.argv[1] if len(sys.argv) > 1 else "tutorial-output/unmeasured-state")
    res = main(folder)
    print(f"RMS error of x2 / RMS of x2, 10-20 s: DNN observer {res['dnn']:.3f}, "
          f"without learning {res['hg']:.3f}")
    assert res["dnn"] < 0.8 * res["hg"], res  # learning is what lowers the error
