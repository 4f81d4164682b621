"""Identification of the free chaotic plants by a DNN (book ch. 7, Exp. 1.1, 2.1, 3.1)."""

from __future__ import annotations

import torch

from torchdnn.experiments.base import ExperimentResult, RunContext, experiment
from torchdnn.experiments.plotting import compare_states, plot_signals
from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.laws.riccati import RiccatiLaw
from torchdnn.plants import Lorenz
from torchdnn.sim import ClosedLoop, simulate


def lorenz_identification_loop(*, A: float = -8.0, K1: float = 5000.0, R: float = 1.0,
                               Q: float = 1.0, x_hat0=(1.0, -5.0, 0.0),
                               series_parallel: bool = False) -> ClosedLoop:
    """Lorenz plant + single-layer DNN ``x_hat' = A x_hat + W1 sigma(x_hat)`` + Riccati law
    (book ch. 7 identifier with A = -8 I, x_hat(0) = (1, -5, 0); P solves 6.25 with R, Q)."""
    dnn = DNNIdentifier(3, 3, A=A, x_hat0=x_hat0, series_parallel=series_parallel)
    law = RiccatiLaw(dnn, K1=K1, R=R, Q=Q)
    wiring = {"dnn.W1": "law.W1", "law.x_hat": "dnn.x_hat", "law.x": "plant.x"}
    if series_parallel:
        wiring["dnn.x"] = "plant.x"
    return ClosedLoop({"plant": Lorenz(), "dnn": dnn, "law": law}, wiring)


def identification_metrics(t: torch.Tensor, x: torch.Tensor, x_hat: torch.Tensor,
                           W: torch.Tensor, transient: float) -> dict[str, float]:
    """RMS and max identification error after ``transient`` seconds, and the weight range."""
    D = (x_hat - x)[t >= transient]
    return {
        "rms_error_after_transient": float(D.pow(2).mean().sqrt()),
        "max_error_after_transient": float(D.abs().max()),
        **{f"rms_error_x{i + 1}": float(D[..., i].pow(2).mean().sqrt())
           for i in range(D.shape[-1])},
        "weight_min": float(W.min()),
        "weight_max": float(W.max()),
    }


@experiment("lorenz-identification",
            help="book Exp. 1.1: on-line DNN identification of the free Lorenz chaos",
            defaults={"t_end": 20.0, "dt": 1e-3, "record_every": 10, "law": "riccati",
                      "A": -8.0, "K1": 5000.0, "R": 1.0, "Q": 1.0,
                      "x_hat0": [1.0, -5.0, 0.0], "series_parallel": False,
                      "transient": 1.0, "compile": False})
def lorenz_identification(cfg: dict, ctx: RunContext) -> ExperimentResult:
    if cfg["law"] != "riccati":
        raise ValueError(f"law: expected 'riccati', got {cfg['law']!r}")
    loop = lorenz_identification_loop(A=cfg["A"], K1=cfg["K1"], R=cfg["R"], Q=cfg["Q"],
                                      x_hat0=cfg["x_hat0"],
                                      series_parallel=cfg["series_parallel"])
    loop = loop.to(ctx.dtype)
    tr = simulate(loop, (0.0, cfg["t_end"]), cfg["dt"], record_every=cfg["record_every"],
                  compile=cfg["compile"], progress=ctx.progress, dtype=ctx.dtype,
                  device=ctx.device, on_divergence="return")
    t, x, x_hat, W1 = tr.t, tr["plant.x"][:, 0], tr["dnn.x_hat"][:, 0], tr["law.W1"][:, 0]
    metrics = identification_metrics(t, x, x_hat, W1, cfg["transient"])
    P = loop.blocks["law"].P
    figures = {
        "states": compare_states(t, {"Lorenz": x, "DNN": x_hat},
                                 title="Lorenz identification (book fig. 7.2-7.4)"),
        "error": plot_signals(t, {"|D|": (x_hat - x).norm(dim=-1)}, ylabel="|x_hat - x|",
                              logy=True, title="identification error"),
        "weights": plot_signals(t, {"W1": W1.reshape(len(t), -1)}, ylabel="W1",
                                title="weights (book fig. 7.5)"),
    }
    return ExperimentResult(
        trajectory={"t": t, "x": x, "u": torch.zeros_like(x), "x_hat": x_hat, "W1": W1,
                    "V_D": tr["law.V_D"][:, 0]},
        metrics=metrics, figures=figures, status=tr.status, message=tr.message,
        notes={"sigma": "2/(1+exp(-2x)) - 0.5 (ch. 8 form; ch. 7's 7.3 is unreadable)",
               "P": P.tolist(), "P_from": "solve_riccati(A, R I, Q I), book 6.25"},
    )
