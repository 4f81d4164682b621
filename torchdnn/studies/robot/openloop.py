"""Open-loop runs of the two-link arm (book ch. 8), the ozonation reactor (book 9.7.1) and
the strict-feedback delay example (``backstepping.md``)."""

from __future__ import annotations

import math

import numpy as np
import torch

from torchdnn.plants.arm import TwoLinkArm
from torchdnn.plants.delay import GeExamplePlant, delay_loop, method_of_steps
from torchdnn.plants.ozonation import (
    PRESETS,
    OzonationMeasurement,
    OzonationReactor,
    OzoneFeedIntegral,
)
from torchdnn.plotting import compare_states, phase_portrait, plot_signals
from torchdnn.runner.base import ExperimentResult, RunContext, experiment
from torchdnn.sim import ClosedLoop, SimulationDiverged
from torchdnn.sim.signals import SumOfSines


# ---------------------------------------------------------------------------- arm
@experiment("arm-openloop",
            help="two-link arm with time-varying friction excited by sums of sines (book 8.5)",
            defaults={"t_end": 10.0, "dt": 2e-3, "method": "rk4", "compile": "trace",
                      "record_every": 10, "friction": "exact",
                      "eps": 0.01, "amplitude": [4.0, 1.5], "frequency": [0.3, 0.7],
                      "offset": [0.0, 0.0], "x0": [0.0, 0.0, 0.0, 0.0]},
            key_help={
                "friction": "friction model: exact (sign), tanh or none (-)",
                "eps": "tanh friction: sgn(s) ~ tanh(s / eps) (rad/s)",
                "amplitude": "torque amplitude a_j per joint (N m)",
                "frequency": "base frequency f_j per joint, second tone at 2.3 f_j (Hz)",
                "offset": "constant torque per joint (N m)",
                "x0": "initial (q1, q2, q1', q2') (rad, rad/s)"})
def arm_openloop(cfg: dict, ctx: RunContext) -> ExperimentResult:
    """Torques ``tau_j = offset_j + a_j (sin(2 pi f_j t) + 0.5 sin(2 pi 2.3 f_j t))``
    (N m, two tones per joint), arm starting horizontal at rest."""
    a = torch.as_tensor(cfg["amplitude"], dtype=torch.float64)
    f = torch.as_tensor(cfg["frequency"], dtype=torch.float64)
    if a.shape != (2,) or f.shape != (2,):
        raise ValueError("amplitude, frequency: expected 2 values (one per joint)")
    amp = torch.stack([a, 0.5 * a], -1)
    freq = torch.stack([f, 2.3 * f], -1)
    arm = TwoLinkArm(friction=cfg["friction"], eps=cfg["eps"], x0=cfg["x0"])
    exc = SumOfSines(amp, freq, offset=cfg["offset"])
    loop = ClosedLoop({"plant": arm, "tau": exc}, {"plant.u": "tau.value"}).to(ctx.dtype)
    tr = ctx.simulate(loop, cfg)
    t, x, u = tr.t, tr["plant.x"][:, 0], tr["tau.value"][:, 0]
    E = arm.energy(x)
    W2 = torch.stack([arm.friction(tk, xk[None, 2:])[0] for tk, xk in zip(t, x, strict=True)])
    metrics = {"q1_min": float(x[:, 0].min()), "q1_max": float(x[:, 0].max()),
               "q2_min": float(x[:, 1].min()), "q2_max": float(x[:, 1].max()),
               "max_speed": float(x[:, 2:].abs().max()), "energy_final": float(E[-1]),
               "energy_min": float(E.min()), "energy_max": float(E.max()),
               "rms_torque": float(u.pow(2).mean().sqrt()),
               "rms_friction": float(W2.pow(2).mean().sqrt())}
    figures = {
        "states": compare_states(t, {"arm": x}, names=["q1", "q2", "q1'", "q2'"],
                                 title="two-link arm, open loop"),
        "torque": plot_signals(t, {"tau": u, "friction W2": W2}, ylabel="N m",
                               title="input torques and friction"),
        "energy": plot_signals(t, {"E": E}, ylabel="J", title="mechanical energy"),
    }
    return ExperimentResult(
        trajectory={"t": t, "x": x, "u": u, "y": tr["plant.y"][:, 0], "friction": W2,
                    "energy": E},
        metrics=metrics, figures=figures, status=tr.status, message=tr.message,
        notes={"model": "book 8.1 with point masses at the link tips; angles from the "
                        "horizontal; C in Christoffel form (M' - 2C skew)",
               "parameters": "m1 = m2 = 1.53 kg, l1 = l2 = 0.365 m, g = 9.81 (book 8.5); "
                             "book's r, v unused",
               "friction": "kappa(t) v, kappa0 and dkappa of book 8.5, w = 2 rad/s",
               "excitation": "two tones per joint: a (sin 2 pi f t + 0.5 sin 2 pi 2.3 f t)"},
    )


# ---------------------------------------------------------------------------- ozonation
@experiment("ozonation-openloop",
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


# ---------------------------------------------------------------------------- delay
@experiment("delay-openloop",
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
        notes={"plant": "backstepping.md example (Ge eq. 1 form), tau1, tau2, tau_max",
               "history": "constant on [-tau_max, 0], x(0) = history",
               "delays": "linear interpolation in the loop's history buffer: global order 2 "
                         "in dt (measured), so dt = 5e-3 gives about 4e-7 on [0, 3]",
               "reference": "method of steps, scipy DOP853 rtol 1e-12 per interval of "
                            "min(tau)"},
    )
