"""Pre-train, then adapt: a DNN trained off-line keeps learning on-line on the plant.

1. A dataset of a Van der Pol oscillator under random excitation is generated from a
   recipe (``generate_dataset``), as ``torchdnn generate`` does.
2. A DNN ``x' = A x + W1 sigma(V1 x) + B u`` is trained on it with the library's
   Lightning trainer (``fit_dataset``, as ``torchdnn fit``) and loaded back as an
   ``nn.Module`` (``load_model``).
3. The trained DNN runs on-line next to the plant, under a fresh input, twice: frozen,
   and with the gradient learning law ``W1' = -K1 P D sigma^T`` (``RiccatiLaw``)
   continuing from the trained weights.

Writes ``adaptation.png`` into the output folder (first argument, default
``tutorial-output/pretrain-adapt``), next to the dataset and the trained model.
"""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

import torchdnn  # noqa: E402
from torchdnn.data.generate import generate_dataset  # noqa: E402
from torchdnn.laws import RiccatiLaw  # noqa: E402
from torchdnn.plants import ModifiedVanDerPol  # noqa: E402
from torchdnn.sim import ClosedLoop, simulate  # noqa: E402
from torchdnn.sim.signals import SumOfSines  # noqa: E402
from torchdnn.training.fit import fit_dataset  # noqa: E402

RECIPE = {  # keys: datasets/README.md
    "name": "vdp-tutorial", "plant": "van-der-pol",
    "params": {"mu": 0.5, "a": 0.0, "w": 1.1, "umax": 5.0},
    "x0": {"low": [-2.0, -2.0], "high": [2.0, 2.0]},
    "horizon": 6.0, "dt": 0.01, "sample_period": 0.05, "noise_std": 0.0,
    "excitation": [{"kind": "sines", "amplitude": 0.6, "n_sines": 3, "freq": [0.05, 0.5]}],
    "n_trajectories": 16, "split": {"train": 0.75, "val": 0.125, "test": 0.125}, "seed": 0,
}


def main(out: Path) -> dict[str, float]:
    out.mkdir(parents=True, exist_ok=True)
    data = generate_dataset(RECIPE, out / "dataset", force=True)
    fit = fit_dataset(data, out / "fit", model="dnn", hidden=16, epochs=3, force=True)
    trained = torchdnn.load_model(out / "fit")  # MultilayerDNN, float64, eval mode

    frozen, adapted = copy.deepcopy(trained), copy.deepcopy(trained)
    # W1(0) = the trained W1. P = I: the fitted A is the least-squares linear model of the
    # data (a lightly damped oscillator), for which A^T P + P A + P R P + Q = 0 has no
    # positive solution with R = Q = I; any SPD P still makes -P D sigma^T a descent
    # direction of D^T P D.
    law = RiccatiLaw(adapted, K1=20.0, P=torch.eye(2, dtype=torch.float64))
    loop = ClosedLoop(
        {"plant": ModifiedVanDerPol(mu=0.5, a=0.0), "exc": SumOfSines([[0.5], [0.4]],
                                                                       [[0.15], [0.07]]),
         "frozen": frozen, "dnn": adapted, "law": law},
        {"plant.u": "exc.value", "frozen.u": "exc.value", "dnn.u": "exc.value",
         "law.u": "exc.value", "dnn.W1": "law.W1", "law.x_hat": "dnn.x_hat",
         "law.x": "plant.x"})
    x0 = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    with torch.no_grad():
        tr = simulate(loop, (0.0, 20.0), 0.01, record_every=5,
                      overrides={"plant.x": x0, "frozen.x_hat": x0, "dnn.x_hat": x0})

    x = tr["plant.x"][:, 0]
    late = tr.t >= 10.0
    result = {"fit_percent_dnn": float(fit["fit_percent_dnn"])}
    for name in ("frozen", "dnn"):
        result[f"rms_{name}"] = float((tr[f"{name}.x_hat"][:, 0] - x)[late].pow(2).mean().sqrt())

    fig, ax = plt.subplots(figsize=(7, 3))
    for name, label in (("frozen", "trained, frozen"), ("dnn", "trained + adapting")):
        ax.semilogy(tr.t, (tr[f"{name}.x_hat"][:, 0] - x).norm(dim=-1).clamp_min(1e-8),
                    label=label)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("|x_hat - x|")
    ax.legend(fontsize=8)
    fig.savefig(out / "adaptation.png", dpi=80, bbox_inches="tight")
    plt.close(fig)
    return result


if __name__ == "__main__":
    folder = Path(sys.argv[1] if len(sys.argv) > 1 else "tutorial-output/pretrain-adapt")
    res = main(folder)
    for k, v in res.items():
        print(f"{k}: {v:.4g}")
    assert res["rms_dnn"] < 0.5 * res["rms_frozen"], res  # adapting beats frozen
