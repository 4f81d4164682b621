"""Identification of the free chaotic plants by a DNN (book ch. 7, Exp. 1.1, 2.1, 3.1).

Identifier ``x_hat' = A x_hat + W1 sigma(x_hat) + B u`` (book ch. 7, A = -8 I, u = 0 for
the free plant), learning law chosen by ``law``:

* ``sliding_mode`` (default, book Exp. 1.1): algebraic weights, ``P = 20 I``,
  ``tau = 0.01`` s (:class:`~torchdnn.laws.sliding_mode.SlidingModeLaw`);
* ``riccati``: gradient law ``W1' = -K1 P D sigma^T`` with ``P`` from ``solve_riccati``;
* ``dead_zone``: the Riccati law with a dead zone (ball ``mu`` if ``mu > 0``, else the
  switch ``|D| > d0``).
"""

from __future__ import annotations

from typing import Any

import torch

from torchdnn.factory import build_law
from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.laws.base import identifier_wiring
from torchdnn.laws.riccati import RiccatiLaw
from torchdnn.plants import Chua, Duffing, Lorenz
from torchdnn.plants.base import Plant
from torchdnn.plotting import compare_states, phase_portrait, plot_signals
from torchdnn.runner.base import ExperimentResult, RunContext, experiment
from torchdnn.runner.schema_rules import Rule
from torchdnn.runner.sweep import batched_sweep, per_sample
from torchdnn.sim import ClosedLoop

LAWS = ("riccati", "dead_zone", "sliding_mode")


# --show-config: one line per key, with its unit (see ``experiment(key_help=...)``)
#: units of :func:`identification_metrics` and the Lyapunov monitor's metrics
IDENT_UNITS = {"*error*": "state units", "weight_*": "-", "V_*": "-"}

IDENT_HELP = {
    "law": "learning law: sliding_mode, riccati or dead_zone (-)",
    "A": "Hurwitz matrix A of the identifier (scalar a -> a I) (1/s)",
    "series_parallel": "the network reads the plant state x instead of x_hat (bool)",
    "P": "sliding-mode gain P (scalar -> P I) (state units/s)",
    "tau": "sliding-mode backward-difference delay of the derivative estimate (s)",
    "boundary_layer": "sliding mode: sat(D/phi) instead of sgn(D) when > 0 (state units)",
    "K1": "learning gain of the riccati / dead_zone laws (-)",
    "R": "Riccati weight R (scalar -> R I) of A^T P + P A + P R P + Q = 0 (-)",
    "Q": "Riccati weight Q (scalar -> Q I) (-)",
    "mu": "dead_zone: ball radius in the P-norm, used when > 0 (state units)",
    "d0": "dead_zone: switch threshold on |D| when mu = 0 (state units)",
}


def lorenz_identification_loop(*, A: float = -8.0, K1: float = 20000.0, R: float = 1.0,
                               Q: float = 1.0, x_hat0=(1.0, -5.0, 0.0),
                               series_parallel: bool = False) -> ClosedLoop:
    """Lorenz plant + single-layer DNN ``x_hat' = A x_hat + W1 sigma(x_hat)`` + Riccati law
    (book ch. 7 identifier with A = -8 I, x_hat(0) = (1, -5, 0); P solves 6.25 with R, Q)."""
    dnn = DNNIdentifier(3, 3, A=A, x_hat0=x_hat0, series_parallel=series_parallel,
                        dtype=torch.float64)
    law = RiccatiLaw(dnn, K1=K1, R=R, Q=Q)
    wiring = identifier_wiring()
    if series_parallel:
        wiring["dnn.x"] = "plant.x"
    return ClosedLoop({"plant": Lorenz(), "dnn": dnn, "law": law}, wiring)


def identification_loop(plant: Plant, cfg: dict) -> ClosedLoop:
    """Free ``plant`` + DNN (A, x_hat0, series_parallel, input matrix = the plant's
    actuation: identity for Lorenz/Chua, ``(0, 1)^T`` for Duffing) + the law ``cfg["law"]``."""
    n, m = plant.n, plant.m
    B = torch.eye(n, m, dtype=torch.float64) if m == n else \
        torch.cat([torch.zeros(n - m, m), torch.eye(m)]).to(torch.float64)
    dnn = DNNIdentifier(n, m, A=cfg["A"], x_hat0=cfg["x_hat0"], input_matrix=B,
                        series_parallel=cfg["series_parallel"], dtype=torch.float64)
    law_name = cfg["law"]
    if law_name not in LAWS:
        raise ValueError(f"law: expected one of {LAWS}, got {law_name!r}")
    # only the chosen law's keys are read (the others have no effect: run_experiment says so)
    if law_name == "sliding_mode":
        gains = {"P": cfg["P"], "tau": cfg["tau"], "boundary_layer": cfg["boundary_layer"]}
    else:
        gains = {"K1": cfg["K1"], "R": cfg["R"], "Q": cfg["Q"]}
        if law_name == "dead_zone":
            gains |= {"mu": cfg["mu"]} if cfg["mu"] > 0 else {"d0": cfg["d0"]}
    law = build_law({"type": law_name, **gains}, dnn)
    wiring = identifier_wiring()
    if cfg["series_parallel"]:
        wiring["dnn.x"] = "plant.x"
    return ClosedLoop({"plant": plant, "dnn": dnn, "law": law}, wiring)


def identification_metrics(t: torch.Tensor, x: torch.Tensor, x_hat: torch.Tensor,
                           W: torch.Tensor, transient: float) -> dict[str, float]:
    """RMS and max identification error after ``transient`` seconds, and the weight range."""
    D = (x_hat - x)[t >= transient]
    Wt = W[t >= transient]
    return {
        "rms_error_after_transient": float(D.pow(2).mean().sqrt()),
        "max_error_after_transient": float(D.abs().max()),
        **{f"rms_error_x{i + 1}": float(D[..., i].pow(2).mean().sqrt())
           for i in range(D.shape[-1])},
        "weight_min": float(W.min()),
        "weight_max": float(W.max()),
        "weight_min_after_transient": float(Wt.min()),
        "weight_max_after_transient": float(Wt.max()),
    }


def identification_defaults(x_hat0: list[float]) -> dict:
    return {"t_end": 10.0, "dt": 2e-3, "method": "heun", "record_every": 5,
            "law": "sliding_mode", "A": -8.0, "x_hat0": x_hat0, "series_parallel": False,
            "P": 20.0, "tau": 0.01, "boundary_layer": 0.0,
            "K1": 20000.0, "R": 1.0, "Q": 1.0, "mu": 0.0, "d0": 0.1,
            "transient": 1.0, "compile": "trace"}


_NOTES = {
    "sigma": "2/(1+exp(-2x)) - 0.5 (ch. 8 form; ch. 7's 7.3 is unreadable)",
    "identifier": "x_hat' = A x_hat + W1 sigma(x_hat) + B u, A = -8 I, u = 0 (free plant)",
    "sliding_mode": "W1 = [xdot_est - A x_hat - B u - P sgn(D)] sigma^T / |sigma|^2, "
                    "xdot_est = (x(t) - x(t - tau)) / tau from the loop history "
                    "(docs/theory/identification.md, reconstructions); P is a gain",
    "history": "x(t) = x(0) for t < 0, so xdot_est = 0 during the first tau seconds",
    "integrator": "fixed step (heun by default); sgn(D) makes the law discontinuous, "
                  "the step bounds the chattering amplitude (~ dt * P)",
}


def _run(plant: Plant, name: str, cfg: dict, ctx: RunContext, figs: dict[str, str]
         ) -> ExperimentResult:
    if not 0 <= cfg["transient"] < cfg["t_end"]:
        raise ValueError(f"transient: expected 0 <= transient < t_end={cfg['t_end']} s, got "
                         f"{cfg['transient']}")
    loop = identification_loop(plant, cfg).to(ctx.dtype)
    tr = ctx.simulate(loop, cfg)
    t, x, x_hat, W1 = tr.t, tr["plant.x"][:, 0], tr["dnn.x_hat"][:, 0], tr["law.W1"][:, 0]
    metrics = identification_metrics(t, x, x_hat, W1, cfg["transient"])
    V = tr["law.V"][:, 0] if cfg["law"] == "sliding_mode" else tr["law.V_D"][:, 0]
    from torchdnn.laws.monitoring import rise_fraction

    # fraction of time the law's Lyapunov function rises (mu = 0: no allowance; the free
    # chaotic plants are not exactly representable, so some rise is expected)
    metrics["V_rise_fraction"] = rise_fraction(t, V)
    figures = {
        "states": compare_states(t, {name: x, "DNN": x_hat},
                                 title=f"{name} identification ({cfg['law']}; book "
                                       f"{figs['states']})"),
        "error": plot_signals(t, {"|D|": (x_hat - x).norm(dim=-1).clamp_min(1e-12)},
                              ylabel="|x_hat - x|", logy=True, title="identification error"),
        "weights": plot_signals(t, {"W1": W1.reshape(len(t), -1)}, ylabel="W1",
                                title=f"weights (book {figs['weights']})"),
        "lyapunov": plot_signals(t, {"V": V.clamp_min(1e-300)}, ylabel="V", logy=True,
                                 title="Lyapunov function of the learning law"),
    }
    if plant.n == 2:
        figures["phase"] = phase_portrait({name: x, "DNN": x_hat}, title="phase portrait")
    notes: dict[str, Any] = dict(_NOTES)
    law = loop.blocks["law"]
    notes["P"] = law.P.tolist()  # type: ignore[operator]  # the law's P buffer
    notes["P_from"] = ("gain P (sliding mode)" if cfg["law"] == "sliding_mode"
                       else "solve_riccati(A, R I, Q I), book 6.25")
    return ExperimentResult(
        trajectory={"t": t, "x": x, "u": torch.zeros(len(t), plant.m, dtype=x.dtype),
                    "x_hat": x_hat, "W1": W1, "V": V},
        metrics=metrics, figures=figures, notes=notes, status=tr.status,
        message=tr.message,
    )


IDENTIFICATION_RULES = {"law": Rule(choices=("sliding_mode", "riccati", "dead_zone"))}


@experiment("lorenz-identification",
            rules=IDENTIFICATION_RULES,
            help="book Exp. 1.1: on-line DNN identification of the free Lorenz chaos",
            defaults=identification_defaults([1.0, -5.0, 0.0]), key_help=IDENT_HELP,
            metric_units=IDENT_UNITS)
def lorenz_identification(cfg: dict, ctx: RunContext) -> ExperimentResult:
    return _run(Lorenz(), "Lorenz", cfg, ctx, {"states": "figs. 7.2-7.4", "weights": "fig. 7.5"})


@experiment("duffing-identification",
            rules=IDENTIFICATION_RULES,
            help="book Exp. 2.1: on-line DNN identification of the forced Duffing chaos",
            defaults=identification_defaults([1.0, -5.0]), key_help=IDENT_HELP,
            metric_units=IDENT_UNITS)
def duffing_identification(cfg: dict, ctx: RunContext) -> ExperimentResult:
    return _run(Duffing(), "Duffing", cfg, ctx, {"states": "figs. 7.15", "weights": "fig. 7.16"})


@experiment("chua-identification",
            rules=IDENTIFICATION_RULES,
            help="book Exp. 3.1: on-line DNN identification of Chua's double scroll",
            defaults=identification_defaults([1.0, -5.0, 0.0]), key_help=IDENT_HELP,
            metric_units=IDENT_UNITS)
def chua_identification(cfg: dict, ctx: RunContext) -> ExperimentResult:
    return _run(Chua(), "Chua", cfg, ctx, {"states": "fig. 7.20", "weights": "fig. 7.21"})


def identification_batch(plant_cls: type[Plant]):
    """The batched sweep of an identification experiment over ``x_hat0`` (per-sample
    identifier initial states): one metrics dict and one status per variant."""
    def run(cfg: dict, variants: list[dict], ctx: RunContext):
        loop = identification_loop(plant_cls(), cfg).to(ctx.dtype)
        x_hat0 = torch.tensor([v.get("x_hat0", cfg["x_hat0"]) for v in variants],
                              dtype=torch.float64)
        tr = ctx.simulate(loop, cfg, batch=len(variants), overrides={"dnn.x_hat": x_hat0},
                          on_divergence="freeze")
        rows = []
        for i in range(len(variants)):
            rows.append(identification_metrics(tr.t, tr["plant.x"][:, i],
                                               tr["dnn.x_hat"][:, i], tr["law.W1"][:, i],
                                               cfg["transient"]))
        _, statuses = per_sample({}, tr, len(variants))
        return rows, statuses

    return run


for _name, _plant in (("lorenz-identification", Lorenz),
                      ("duffing-identification", Duffing), ("chua-identification", Chua)):
    batched_sweep(_name, keys=("x_hat0",))(identification_batch(_plant))
