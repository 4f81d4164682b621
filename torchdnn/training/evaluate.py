"""Free-run evaluation on the test split: per-output fit % and NRMSE, JSON + TensorBoard.

Every model is simulated from each test trajectory's measured initial state
``y(0)`` over the whole horizon with the recorded input (linearly interpolated between
samples for ODE models; the linear baseline iterates its discrete map). For output ``j``,
pooling all test trajectories and samples ``k >= 1``:

``fit_j = 100 (1 - ||y_j - y_hat_j|| / ||y_j - mean(y_j)||)``,
``nrmse_j = rmse_j / std(y_j) = 1 - fit_j / 100``

(``mean``/``std`` over the pooled test samples). Non-finite predictions (a diverged free
run) are reported as such: ``diverged`` counts them and the fit becomes ``-inf``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from torchdnn.training.baselines import LinearStateSpace
from torchdnn.training.module import ObservedIdentifier, integrate, predict_outputs


def fit_metrics(y: Tensor, y_hat: Tensor, names: list[str] | None = None) -> dict[str, float]:
    """Per-output ``fit_<name>`` (%) and ``nrmse_<name>`` of ``y_hat`` vs ``y`` (..., p),
    pooled over all leading axes, plus their means ``fit_mean``, ``nrmse_mean``."""
    y = torch.as_tensor(y, dtype=torch.float64)
    y_hat = torch.as_tensor(y_hat, dtype=torch.float64)
    p = y.shape[-1]
    names = names or [f"x{j + 1}" for j in range(p)]
    y2, yh2 = y.reshape(-1, p), y_hat.reshape(-1, p)
    out: dict[str, float] = {}
    fits, nrmses = [], []
    for j in range(p):
        e = yh2[:, j] - y2[:, j]
        if not bool(torch.isfinite(e).all()):
            fit, nrmse = -math.inf, math.inf
        else:
            denom = (y2[:, j] - y2[:, j].mean()).norm()
            nrmse = float(e.norm() / denom) if float(denom) > 0 else math.inf
            fit = 100.0 * (1.0 - nrmse)
        out[f"fit_{names[j]}"], out[f"nrmse_{names[j]}"] = fit, nrmse
        fits.append(fit)
        nrmses.append(nrmse)
    out["fit_mean"] = float(np.mean(fits))
    out["nrmse_mean"] = float(np.mean(nrmses))
    return out


@torch.no_grad()
def free_run(model: nn.Module, split: Mapping[str, Any], period: float, *,
             method: str = "rk4", substeps: int = 1) -> Tensor:
    """Free-run prediction (N, T, p) of ``model`` on a split (``y``, ``u`` arrays): from
    ``y(0)``, or for a partially observed model (:class:`ObservedIdentifier`) from its
    encoder's estimate of ``x(0)``, read through ``C``."""
    y = torch.as_tensor(split["y"], dtype=torch.float64)
    u = torch.as_tensor(split["u"], dtype=torch.float64)
    if isinstance(model, LinearStateSpace):
        return model.simulate(y[:, 0], u)
    if isinstance(model, ObservedIdentifier):
        try:
            return predict_outputs(model, y, u, period, method=method, substeps=substeps)
        except AssertionError:
            return torch.full_like(y, math.nan)
    if getattr(model, "series_parallel", False):
        raise ValueError("free_run: a series-parallel model reads the measured state; "
                         "evaluate its parallel twin (same weights, series_parallel=False)")
    try:
        return integrate(model, y[:, 0], u, period, method=method, substeps=substeps)
    except AssertionError:  # torchdiffeq underflow / non-finite steps: report divergence
        return torch.full_like(y, math.nan)


def evaluate_models(models: Mapping[str, nn.Module], split: Mapping[str, Any], period: float, *,
                    method: str = "rk4", substeps: int = 1, start: int = 1
                    ) -> tuple[dict, dict[str, Tensor]]:
    """Report ``{model: {fit_y1, nrmse_y1, ..., diverged}}`` and the predictions, scored on
    samples ``k >= start`` (1; the encoder's ``h`` samples for partial observation)."""
    y = torch.as_tensor(split["y"], dtype=torch.float64)
    report: dict[str, Any] = {}
    preds: dict[str, Tensor] = {}
    for name, model in models.items():
        y_hat = free_run(model, split, period, method=method, substeps=substeps)
        preds[name] = y_hat
        m = fit_metrics(y[:, start:], y_hat[:, start:])
        m["diverged"] = int((~torch.isfinite(y_hat).all(-1).all(-1)).sum())
        report[name] = m
    return report, preds


def prediction_figure(t, y: Tensor, preds: Mapping[str, Tensor], sample: int = 0,
                      title: str = "free run on test trajectory {sample}",
                      report: Mapping[str, Mapping[str, float]] | None = None):
    """Measured vs each model's free run for one test trajectory; with ``report`` each
    model's label carries its test-split fit (mean over outputs, %)."""
    from torchdnn.plotting import compare_states

    def label(k: str) -> str:
        if report is None or k not in report:
            return k
        fit = report[k].get("fit_mean", math.nan)
        return f"{k} (test fit {fit:.1f} %)" if math.isfinite(fit) else f"{k} (diverged)"

    curves = {"measured": y[sample]} | {label(k): v[sample] for k, v in preds.items()}
    return compare_states(t, curves, title=title.format(sample=sample))


def write_report(out: str | Path, report: Mapping[str, Any], figures: Mapping[str, Any],
                 tb_dir: str | Path | None = None, step: int = 0) -> Path:
    """``out/eval_report.json``, ``out/<figure>.png`` and TensorBoard ``eval/<model>/<k>``."""
    from torchdnn.io import atomic_save_figure, atomic_write_json

    out = Path(out)
    atomic_write_json(out / "eval_report.json", report)
    for k, fig in figures.items():
        atomic_save_figure(out / f"{k}.png", fig)
    if tb_dir is not None:
        from torch.utils.tensorboard import SummaryWriter

        w = SummaryWriter(str(tb_dir))
        try:
            for model, metrics in report.get("models", report).items():
                if not isinstance(metrics, Mapping):
                    continue
                for k, v in metrics.items():
                    if isinstance(v, (int, float)) and math.isfinite(v):
                        w.add_scalar(f"eval/{model}/{k}", float(v), step)
            for k, fig in figures.items():
                w.add_figure(f"eval/{k}", fig, step, close=False)
        finally:
            w.close()
    return out / "eval_report.json"
