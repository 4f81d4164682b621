"""Open-loop run of the strict-feedback delay example (``docs/theory/backstepping.md``):
``delay-openloop``."""

from __future__ import annotations

import math

import numpy as np
import torch

from torchdnn.plants.delay import GeExamplePlant, delay_loop, method_of_steps
from torchdnn.plotting import compare_states, phase_portrait
from torchdnn.runner.base import ExperimentResult, RunContext, experiment
from torchdnn.runner.schema_rules import Cross
from torchdnn.runner.schema_tables import GT0
from torchdnn.sim import SimulationDiverged

OPENLOOP_RULES = {"tau1": GT0, "tau2": GT0, "tau_max": GT0}
OPENLOOP_CROSS = (
    Cross(("tau1", "tau_max"), lambda c: c["tau1"] <= c["tau_max"], "tau1 <= tau_max"),
    Cross(("tau2", "tau_max"), lambda c: c["tau2"] <= c["tau_max"], "tau2 <= tau_max"))


@experiment("delay-openloop",
            rules=OPENLOOP_RULES, cross=OPENLOOP_CROSS,
            help="strict-feedback example with delays tau1=1, tau2=2 and u = 0 (Ge eq. 1)",
            defaults={"t_end": 3.0, "dt": 5e-3, "method": "rk4", "compile": "trace",
                      "record_every": 10, "history": 0.1,
                      "tau1": 1.0, "tau2": 2.0, "tau_max": 3.0, "reference": True},
            key_help={
                "history": "constant initial history phi(s) on [-tau_max, 0] (state units)",
                "tau1": "delay of x1 in the first equation (s)",
                "tau2": "delay of x2 in the second equation (s)",
                "tau_max": "declared delay bound: length of the history buffer (s)",
                "reference": "also solve by the method of steps (scipy) and compare (bool)"})
def delay_openloop(cfg: dict, ctx: RunContext) -> ExperimentResult:
    """Constant initial history on [-tau_max, 0]; the free plant escapes in finite time a
    little after 4 s, reported as ``status = "diverged"`` with the time."""
    plant = GeExamplePlant(tau1=cfg["tau1"], tau2=cfg["tau2"], tau_max=cfg["tau_max"],
                           history=cfg["history"])
    loop = delay_loop(plant).to(ctx.dtype)
    divergence_time = math.nan
    try:
        tr = ctx.simulate(loop, cfg, initial_history=plant.history_function("plant"),
                          on_divergence="raise")
    except SimulationDiverged as err:
        tr, divergence_time = err.trajectory, err.time
    t, x = tr.t, tr["plant.x"][:, 0]
    metrics = {"t_reached": float(t[-1]),
               **({} if math.isnan(divergence_time) else {"divergence_time": divergence_time}),
               "x1_final": float(x[-1, 0]), "x2_final": float(x[-1, 1]),
               "max_abs_x": float(x.abs().max())}
    curves = {"rk4 + history buffer": x}
    if cfg["reference"] and tr.status == "ok" and len(t) > 1:
        ref = method_of_steps(plant, float(t[-1]))
        R = torch.as_tensor(np.stack([ref(float(s)) for s in t]), dtype=x.dtype)
        metrics["reference_max_error"] = float((x - R).abs().max())
        curves["method of steps (scipy)"] = R
    figures = {"states": compare_states(t, curves, title="delay example, u = 0"),
               "phase": phase_portrait({"x": x}, title="phase portrait")}
    return ExperimentResult(
        trajectory={"t": t, "x": x, "u": torch.zeros(len(t), 1, dtype=x.dtype),
                    "y": tr["plant.y"][:, 0]},
        metrics=metrics, figures=figures, status=tr.status, message=tr.message,
        notes={"plant": "docs/theory/backstepping.md example (Ge eq. 1 form), tau1, tau2, tau_max",
               "history": "constant on [-tau_max, 0], x(0) = history",
               "delays": "linear interpolation in the loop's history buffer: global order 2 "
                         "in dt (measured), so dt = 5e-3 gives about 4e-7 on [0, 3]",
               "reference": "method of steps, scipy DOP853 rtol 1e-12 per interval of "
                            "min(tau)"},
    )
