"""Open-loop run of the two-link arm (book ch. 8): ``arm-openloop``."""

from __future__ import annotations

import torch

from torchdnn.plants.arm import TwoLinkArm
from torchdnn.plotting import compare_states, plot_signals
from torchdnn.runner.base import ExperimentResult, RunContext, experiment
from torchdnn.runner.schema_rules import Rule
from torchdnn.runner.schema_tables import GE0
from torchdnn.sim import ClosedLoop
from torchdnn.sim.signals import SumOfSines

# ---------------------------------------------------------------------------- arm
OPENLOOP_RULES = {"friction": Rule(choices=("exact", "tanh", "none")), "frequency": GE0}


@experiment("arm-openloop",
            rules=OPENLOOP_RULES,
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
