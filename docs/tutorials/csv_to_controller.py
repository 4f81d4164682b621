"""Your own CSV to a model to a controller.

"Your plant" is two cascaded tanks (Torricelli outflow) that the library does not know.
Three logged runs are written as CSV files, imported into a dataset
(``import_records``, as ``torchdnn dataset import``), a DNN is fitted to them
(``fit_dataset``, as ``torchdnn fit``), and the fitted model drives a tracking
controller on the plant: direct linearisation (book 6.9) + the local-optimal
compensator (6.28) + an input box ``|u_i| <= umax``, wired block by block. Writes
``fit.png`` (held-out run against the model, from ``fit_dataset``) and ``tracking.png``
into the output folder (first argument, default ``tutorial-output/csv-to-controller``).
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

import torchdnn  # noqa: E402
from torchdnn.control import (  # noqa: E402
    CompensatedInput,
    DirectLinearization,
    LocalOptimalCompensator,
    Saturation,
    SetPointReference,
)
from torchdnn.data.importer import import_records  # noqa: E402
from torchdnn.plants import Plant  # noqa: E402
from torchdnn.sim import ClosedLoop, simulate  # noqa: E402
from torchdnn.training.fit import fit_dataset  # noqa: E402


def tanks(t, h, u):
    """The logged plant (unknown to the library): levels h (m), pump voltages u (V)."""
    s = np.sqrt(np.maximum(h, 0))
    return [0.5 * u(t)[0] - 0.6 * s[0], 0.3 * u(t)[1] + 0.6 * s[0] - 0.5 * s[1]]


def write_logs(folder: Path) -> list[Path]:
    """Three runs of 30 s sampled every 0.1 s under sums of sines, as CSV with a header."""
    rng, files = np.random.default_rng(0), []
    for i in range(3):
        f, ph = rng.uniform(0.01, 0.2, (2, 3)), rng.uniform(0, 6.3, (2, 3))

        def u(t, f=f, ph=ph):
            return 1 + 0.15 * np.sin(2 * np.pi * f * t + ph).sum(-1)

        t = np.arange(0, 30.01, 0.1)
        h = solve_ivp(tanks, (0, 30), rng.uniform([0.3, 1], [1.2, 3]), t_eval=t, args=(u,)).y.T
        files.append(folder / f"run{i}.csv")
        np.savetxt(files[-1], np.c_[t, h, [u(s) for s in t]], delimiter=",", comments="",
                   header="t [s],h1 [m],h2 [m],u1 [V],u2 [V]")
    return files


class Tanks(Plant):
    """The same tanks as a torch plant, to close the loop in simulation."""

    n, m, x0_default = 2, 2, (0.7, 1.8)

    def equations(self, t, x, u):
        s = x.clamp_min(0).sqrt()
        return torch.stack([0.5 * u[:, 0] - 0.6 * s[:, 0],
                            0.3 * u[:, 1] + 0.6 * s[:, 0] - 0.5 * s[:, 1]], -1)


def main(out: Path) -> dict[str, float]:
    out.mkdir(parents=True, exist_ok=True)
    for sub in ("ds", "fit"):
        shutil.rmtree(out / sub, ignore_errors=True)
    files = write_logs(out)
    import_records(files, time="t [s]", states="h1 [m],h2 [m]", inputs="u1 [V],u2 [V]",
                   out=out / "ds")
    fit = fit_dataset(out / "ds", out / "fit", model="dnn", hidden=16, epochs=1)
    shutil.copy(next((out / "fit").glob("test_run*.png")), out / "fit.png")

    dnn = torchdnn.load_model(out / "fit", series_parallel=True)  # reads the measured x
    ref = SetPointReference([0.0, 15.0], [[0.8, 2.0], [1.0, 2.6]], smooth=2.0)  # levels, m
    loop = ClosedLoop(
        {"plant": Tanks(), "ref": ref, "dnn": dnn, "lin": DirectLinearization(dnn),
         "comp": LocalOptimalCompensator(R=0.01, A=dnn.A, Lambda=0.05, Q=0.05),
         "ctl": CompensatedInput(), "sat": Saturation(-3.0, 3.0)},
        {"dnn.x": "plant.x", "dnn.u": "sat.u", "lin.x_hat": "dnn.x_hat", "lin.x": "plant.x",
         "lin.x_ref": "ref.x", "lin.dx_ref": "ref.dx", "comp.x": "plant.x",
         "comp.x_ref": "ref.x", "ctl.u1": "lin.u1", "ctl.u2": "comp.u2",
         "ctl.G_pinv": "lin.G_pinv", "sat.u": "ctl.u", "plant.u": "sat.u"})
    x0 = torch.tensor([[0.7, 1.8]], dtype=torch.float64)
    tr = simulate(loop, (0.0, 30.0), 0.02, overrides={"plant.x": x0, "dnn.x_hat": x0})
    error = (tr["plant.x"] - tr["ref.x"])[:, 0].norm(dim=-1)
    result = {"fit_percent_dnn": float(fit["fit_percent_dnn"]),
              "max_error_after_5s": float(error[tr.t >= 5].max()),
              "max_abs_u": float(tr["sat.u"].abs().max())}

    fig, axes = plt.subplots(2, 1, figsize=(7, 4.5), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(tr.t, tr["plant.x"][:, 0, i], label="level")
        ax.plot(tr.t, tr["ref.x"][:, 0, i], "--", label="set point")
        ax.set_ylabel(f"h{i + 1} [m]")
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle("Tracking level set points with the DNN fitted from CSV")
    fig.savefig(out / "tracking.png", dpi=80, bbox_inches="tight")
    plt.close(fig)
    return result


if __name__ == "__main__":
    folder = Path(sys.argv[1] if len(sys.argv) > 1 else "tutorial-output/csv-to-controller")
    res = main(folder)
    for k, v in res.items():
        print(f"{k}: {v:.4g}")
    assert res["max_error_after_5s"] < 0.05, res  # metres
    assert res["max_abs_u"] <= 3.0 + 1e-12, res  # the input box holds
