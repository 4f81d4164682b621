"""Open-loop run of the ozonation reactor (book 9.7.1) and the reconstruction of Q and y
(9.5-9.11): ``ozonation-openloop``."""

from __future__ import annotations

import torch

from torchdnn.plants.ozonation import (
    PRESETS,
    OzonationMeasurement,
    OzonationReactor,
    OzoneFeedIntegral,
)
from torchdnn.plotting import plot_signals
from torchdnn.runner.base import ExperimentResult, RunContext, experiment
from torchdnn.runner.schema_rules import Cross, Rule, choices_of
from torchdnn.sim import ClosedLoop

OPENLOOP_RULES = {"preset": Rule(choices=choices_of("torchdnn.plants.ozonation", "PRESETS")),
                  "w_gas": Rule(nullable=True, type=float, gt=0.0)}
OPENLOOP_CROSS = (Cross(("h", "t_end"), lambda c: c["h"] < c["t_end"], "h < t_end"),)


@experiment("ozonation-openloop",
            rules=OPENLOOP_RULES, cross=OPENLOOP_CROSS,
            help="ozonation reactor of book 9.7.1 and the reconstruction of Q and y (9.5-9.11)",
            defaults={"t_end": 300.0, "dt": 0.05, "method": "rk4", "compile": "trace",
                      "record_every": 20, "preset": "9.7.1",
                      "w_gas": None, "h": 1.0, "transient": 5.0},
            key_help={
                "preset": "parameter set of book 9.7: 9.7.1, 9.7.1-literal or 9.7.2 (-)",
                "w_gas": "gas flow, null = the preset's (l/s)",
                "h": "difference step of the Q reconstruction from c_gas (s)",
                "transient": "initial interval left out of the reconstruction errors (s)"})
def ozonation_openloop(cfg: dict, ctx: RunContext) -> ExperimentResult:
    if cfg["preset"] not in PRESETS:
        raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {cfg['preset']!r}")
    extra = {} if cfg["w_gas"] is None else {"w_gas": float(cfg["w_gas"])}
    r = OzonationReactor.preset(cfg["preset"], **extra)
    meas = OzonationMeasurement(r, h=cfg["h"])
    loop = ClosedLoop({"plant": r, "meas": meas, "feed": OzoneFeedIntegral(r)},
                      {"meas.x": "plant.x", "feed.x": "plant.x"}).to(ctx.dtype)
    tr = ctx.simulate(loop, cfg)
    t, x = tr.t, tr["plant.x"][:, 0]
    p = r.physical(x)
    c, Q, cg = p["c"], p["Q"], p["c_gas"]
    Qbar = tr["meas.Qbar"][:, 0, 0] * r.Q_scale
    y, y_hat = c.sum(-1), tr["meas.y"][:, 0, 0] * r.c_scale
    hold = r.ozone_holdup(x)
    F = tr["feed.F"][:, 0, 0] * r.Q_scale
    balance = (hold - hold[0] - F).abs().max() / hold.abs().max()
    late = t >= cfg["transient"]
    c0 = r.c0.to(c)
    dc = torch.diff(c, dim=0)
    metrics = {
        "c_gas_min": float(cg.min()), "Q_min": float(Q.min()),
        **{f"c{i + 1}_final_rel": float(c[-1, i] / c0[i]) for i in range(r.N)},
        "c_max_increase": float(dc.max()),
        "balance_rel_residual": float(balance),
        "Qbar_rel_rms_error": float(((Qbar - Q)[late]).pow(2).mean().sqrt() / r.Qmax),
        "Qbar_rel_max_error": float((Qbar - Q)[late].abs().max() / r.Qmax),
        "y_rel_max_error": float((y_hat - y)[late].abs().max() / y[0]),
    }
    figures = {
        "concentrations": plot_signals(t, {"c_i [mol/l]": c}, ylabel="mol/l",
                                       title="compounds c_i (book 9.13)"),
        "c_gas": plot_signals(t, {"c_gas [mol/l]": cg}, ylabel="mol/l",
                              title="measured outlet ozone c_gas (9.3)"),
        "Q": plot_signals(t, {"Q (true)": Q, "Qbar (9.7)": Qbar}, ylabel="mol",
                          title="dissolved ozone and its reconstruction"),
        "y": plot_signals(t, {"y = sum c_i (true)": y, "y reconstructed (9.11)": y_hat},
                          ylabel="mol/l", title="total concentration and its reconstruction"),
    }
    return ExperimentResult(
        trajectory={"t": t, "x": x, "u": torch.zeros(len(t), 0, dtype=x.dtype),
                    "y": tr["plant.y"][:, 0], "c": c, "Q": Q, "c_gas": cg, "Qbar": Qbar,
                    "y_total": y, "y_hat": y_hat},
        metrics=metrics, figures=figures, status=tr.status, message=tr.message,
        notes={"parameters": r.params(), "preset": cfg["preset"],
               "w_gas": "preset 9.7.1 keeps v_liq = 8e-3 l, v_gas = 6e-3 l and takes "
                        "w_gas = 3.7e-3 l/s (>= Ksat Qmax / c_gas_in = 3.36e-3, +10 %) so "
                        "that c_gas >= 0; the printed 1.84e-3 is preset '9.7.1-literal' "
                        "and drives c_gas negative",
               "c_gas0": "c_gas(0) = c_gas_in (not printed)",
               "units": "state in scaled units c/1e-5, Q/1e-8, c_gas/1e-6; files in "
                        "physical units (mol/l, mol)",
               "reconstruction": "backward difference of step h through the history "
                                 "buffer; constant history c_gas(0) before t = h, so the "
                                 "errors are measured after `transient` s"},
    )
