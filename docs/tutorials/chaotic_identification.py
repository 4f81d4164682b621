"""Identify a chaotic system on-line: a DNN learns the Lorenz system while it runs.

The identifier ``x_hat' = A x_hat + W1 sigma(x_hat) + u`` (book 7.2) is wired to the
plant with the sliding-mode learning law of book ch. 7 (Exp. 1.1) and, for comparison,
with the Riccati-type gradient law; both run in one batched simulation of 3 initial
states. Writes ``states.png`` and ``error.png`` into the output folder (first argument,
default ``tutorial-output/chaotic-identification``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from torchdnn.identifiers import DNNIdentifier  # noqa: E402
from torchdnn.laws import RiccatiLaw, SlidingModeLaw  # noqa: E402
from torchdnn.plants import Lorenz  # noqa: E402
from torchdnn.sim import ClosedLoop, simulate  # noqa: E402


def main(out: Path) -> dict[str, float]:
    out.mkdir(parents=True, exist_ok=True)
    # two identifiers, each with its own law, watching the same plant
    sliding = DNNIdentifier(3, 3, A=-8.0, x_hat0=(1.0, -5.0, 0.0))
    gradient = DNNIdentifier(3, 3, A=-8.0, x_hat0=(1.0, -5.0, 0.0))
    components = {
        "plant": Lorenz(),
        "sm": sliding, "sm_law": SlidingModeLaw(sliding, P=20.0, tau=0.01),
        "ric": gradient, "ric_law": RiccatiLaw(gradient, K1=20000.0, R=1.0, Q=1.0),
    }
    wiring = {  # every state is a signal "component.state"
        "sm.W1": "sm_law.W1", "sm_law.x_hat": "sm.x_hat", "sm_law.x": "plant.x",
        "ric.W1": "ric_law.W1", "ric_law.x_hat": "ric.x_hat", "ric_law.x": "plant.x",
    }
    loop = ClosedLoop(components, wiring)
    x0 = torch.tensor([[10.0, 10.0, 10.0], [1.0, 1.0, 1.0], [-5.0, 5.0, 20.0]],
                      dtype=torch.float64)
    tr = simulate(loop, (0.0, 3.0), 2e-3, method="heun", batch=3, record_every=5,
                  overrides={"plant.x": x0})

    late = tr.t >= 1.0  # after the first second
    result = {}
    for name in ("sm", "ric"):
        err = (tr[f"{name}.x_hat"] - tr["plant.x"]).norm(dim=-1)  # (T, B)
        result[f"{name}_rms_after_1s"] = float(err[late].pow(2).mean().sqrt())
        result[f"{name}_max_after_1s"] = float(err[late].max())

    t = tr.t.numpy()
    fig, axes = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(t, tr["plant.x"][:, 0, i], label="Lorenz")
        ax.plot(t, tr["sm.x_hat"][:, 0, i], "--", label="DNN, sliding-mode law")
        ax.set_ylabel(f"x{i + 1}")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle("On-line identification of the Lorenz system (sample 0)")
    fig.savefig(out / "states.png", dpi=80, bbox_inches="tight")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 3))
    for name, label in (("sm", "sliding-mode law"), ("ric", "Riccati law")):
        err = (tr[f"{name}.x_hat"] - tr["plant.x"]).norm(dim=-1)
        ax.semilogy(t, err[:, 0].clamp_min(1e-6), label=label)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("|x_hat - x|")
    ax.legend(fontsize=8)
    fig.savefig(out / "error.png", dpi=80, bbox_inches="tight")
    plt.close(fig)
    return result


if __name__ == "__main__":
    folder = Path(sys.argv[1] if len(sys.argv) > 1 else "tutorial-output/chaotic-identification")
    res = main(folder)
    for k, v in res.items():
        print(f"{k}: {v:.3g}")
    assert res["sm_max_after_1s"] < 0.5, res  # the book's claim: a small error after 1 s
