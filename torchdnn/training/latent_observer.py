"""``torchdnn fit --online observer`` on input-output records: the trained latent model
run as a DNN observer (book eq. 6.36 with the Luenberger term only, ``L2 = 0``) on a
scored record from a wrong initial state, and how fast its output error converges.

    x_hat' = f(x_hat, u_n) + L (y_n - C x_hat),     y_hat = C x_hat

``f`` the trained model's right-hand side (:class:`~torchdnn.training.latent.LatentModel`,
normalised signals), ``y_n`` the measured output held over each sample (zero-order hold,
as the input). Gain from the data (ours): ``L = P C^T R^-1`` with ``P`` the stabilising
solution of the filter Riccati equation ``A P + P A^T - P C^T R^-1 C P + Q = 0`` of the
model's linear part ``A`` (the linear model's for the mlp), ``R = sigma_v^2 T`` with
``sigma_v`` the measurement noise estimated from the output's sample-to-sample
differences (``std(diff y_n) / sqrt(2)``, an upper bound for a slow signal) and
``Q = q I``, ``q`` the model's free-run mean squared output error per sample on the
training records divided by ``T`` (its modelling error as a process noise). The RK4
substeps are re-chosen for ``A - L C`` (the observer is faster than the model).

Convergence: the first time after which the output error's magnitude stays below
``2 x`` the model's free-run RMS on that record over the following ``init_samples``
samples (``t_converged``; ``None`` when never).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchdnn.training.latent import LatentModel
from torchdnn.training.latent_fit import LatentFitError, choose_substeps, free_run


def observer_gain(model: LatentModel, A: np.ndarray, train_recs) -> tuple[np.ndarray, dict]:
    """``L`` (n, p) per second (module docstring) and the quantities it came from."""
    from scipy.linalg import solve_continuous_are

    T = model.period
    ysd = model.y_std.numpy()
    dy = np.concatenate([np.diff(y, axis=0) / ysd for _, y in train_recs])
    sv2 = np.maximum((dy.std(0) / math.sqrt(2.0)) ** 2, 1e-10)
    err = np.concatenate([((free_run(model, u, y) - y) / ysd) ** 2 for u, y in train_recs])
    q = max(float(err.mean()), 1e-8) / T
    C = model.C.detach().numpy()
    R = np.diag(sv2 * T)
    try:
        P = solve_continuous_are(A.T, C.T, q * np.eye(model.n), R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise LatentFitError(f"--online observer: the filter Riccati equation of the "
                             f"{model.kind} model has no stabilising solution ({exc})") from None
    L = P @ C.T @ np.linalg.inv(R)
    return L, {"R_per_s": sv2.tolist(), "q_per_s": q, "noise_std_normalised":
               np.sqrt(sv2).tolist()}


def run_observer(model: LatentModel, L: np.ndarray, u: np.ndarray, y: np.ndarray,
                 x0: torch.Tensor, substeps: int) -> np.ndarray:
    """Observer output ``y_hat`` (T, p) in the data's units over one record."""
    with torch.no_grad():
        un, yn = model.normalise(torch.as_tensor(u[None]), torch.as_tensor(y[None]))
        Lt = torch.as_tensor(L * model.period).T  # per sample period
        a = 1.0 / substeps
        x, out = x0, [x0 @ model.C.T]

        def g(z, d, uk, yk):
            return model.rhs(z, d, uk) + (yk - z @ model.C.T) @ Lt

        for k in range(un.shape[1] - 1):
            uk, yk = un[:, k], yn[:, k]
            d = model.drive(uk) if model.kind != "mlp" else uk
            for _ in range(substeps):
                k1 = g(x, d, uk, yk)
                k2 = g(x + 0.5 * a * k1, d, uk, yk)
                k3 = g(x + 0.5 * a * k2, d, uk, yk)
                k4 = g(x + a * k3, d, uk, yk)
                x = x + (a / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
            out.append(x @ model.C.T)
        yh = torch.stack(out, 1)[0]
    return (model.y_mean + model.y_std * yh).numpy()


def online_observer(model: LatentModel, A: np.ndarray, train_recs, recs, out: Path,
                    T: float, cols: list[str], t_unit: str, bins: int = 10
                    ) -> dict[str, Any]:
    """Run the observer on the first of ``recs`` from ``x_hat(0) = 0`` (the normalised
    state's origin, not the encoder's estimate) and report the output error over time;
    writes ``OUT/online.json`` and ``OUT/online.png``."""
    from torchdnn.io import atomic_write_json

    L, info = observer_gain(model, A, train_recs)
    Aobs = A - L @ model.C.detach().numpy()
    radius = float(np.abs(np.linalg.eigvals(Aobs)).max())
    s = choose_substeps(radius, T, None, f"{model.kind} observer")
    u, y = recs[0]
    yh = run_observer(model, L, u, y, torch.zeros(1, model.n, dtype=torch.float64), s)
    if not np.isfinite(yh).all():
        raise LatentFitError(f"--online observer: the {model.kind} observer diverged "
                             "(non-finite estimate)")
    free = free_run(model, u, y)
    rms_free = float(np.sqrt(((free - y) ** 2).mean()))
    e = np.sqrt(((yh - y) ** 2).mean(1))  # (T,)
    K, tol = model.init_samples, 2.0 * rms_free
    conv = None
    for k in range(len(e) - K):
        if (e[k:k + K] <= tol).all():
            conv = k
            break
    edges = np.linspace(0, len(e), bins + 1).astype(int)
    rows = [{"t_from": float(a * T), "t_to": float((b - 1) * T),
             "rms": float(np.sqrt((e[a:b] ** 2).mean()))} for a, b in zip(edges[:-1],
                                                                           edges[1:],
                                                                           strict=True)]
    res = {"law": "observer", "model": model.kind, "gain_L_per_s": L.tolist(), **info,
           "substeps": s, "x_hat0": "0 (normalised state origin)",
           "initial_output_error": float(e[0]), "rms_over_time": rows,
           "rms_all": float(np.sqrt((e ** 2).mean())), "rms_free_run": rms_free,
           "tolerance": tol, "t_converged": None if conv is None else conv * T,
           "samples_to_converge": conv,
           "definition": "t_converged: first time after which |y - y_hat| <= 2 x the free-run "
                         f"RMS for the next {K} samples"}
    atomic_write_json(out / "online.json", res)
    _plot(out / "online.png", T, y, yh, free, cols, t_unit, conv)
    return res


def _plot(path, T, y, yh, free, cols, t_unit, conv) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchdnn.io import atomic_save_figure

    t = np.arange(len(y)) * T
    fig, axes = plt.subplots(len(cols), 1, figsize=(9, 2.8 * len(cols)), squeeze=False)
    for j, (ax, c) in enumerate(zip(axes[:, 0], cols, strict=True)):
        ax.plot(t, y[:, j], "k", lw=1.0, label="measured")
        ax.plot(t, yh[:, j], lw=1.0, label="observer from x_hat(0) = 0")
        ax.plot(t, free[:, j], lw=0.8, ls="--", label="free run (encoder x(0))")
        if conv is not None:
            ax.axvline(conv * T, color="grey", lw=0.8)
        ax.set_ylabel(c)
        ax.legend(fontsize=8)
    axes[-1, 0].set_xlabel(f"time [{t_unit}]")
    axes[0, 0].set_title("DNN observer (Luenberger, book 6.36) on the first scored record")
    atomic_save_figure(path, fig)
    plt.close(fig)
