"""Two-link arm, book 8.5.1: two DNNs identify the arm's positions and velocities
(``robot-identification``), dead-zone Riccati law vs sliding-mode learning."""

from __future__ import annotations

import math

import torch

from torchdnn.identifiers.activations import Sigmoid
from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.laws.base import LearningLaw, identifier_wiring
from torchdnn.laws.dead_zone import DeadZoneRiccatiLaw
from torchdnn.laws.sliding_mode import SlidingModeLaw
from torchdnn.plants.arm import TwoLinkArm
from torchdnn.plotting import compare_states, plot_signals
from torchdnn.runner.base import ExperimentResult, RunContext, experiment
from torchdnn.runner.schema_tables import GE0, GT0
from torchdnn.sim import ClosedLoop
from torchdnn.sim.blocks import StateTap
from torchdnn.sim.signals import SumOfSines
from torchdnn.studies.robot.arm_setup import simulate_arm


def arm_identifier() -> DNNIdentifier:
    """2-state network of 8.5.1: ``x_hat' = -2 x_hat + W sigma(x_hat) + W' phi(x_hat) tau``,
    ``sigma = 2/(1+e^-2x) - 1/2``, ``phi = 0.2/(1+e^-0.2x) - 0.05``, W(0) = [[1, 10], [10,
    1]], W'(0) = 0.1 I."""
    return DNNIdentifier(2, 2, A=-2.0, sigma=Sigmoid(2.0, 2.0, 0.5),
                         phi=Sigmoid(0.2, 0.2, 0.05), input_mode="phi",
                         W1=torch.tensor([[1.0, 10.0], [10.0, 1.0]]), W2=0.1 * torch.eye(2),
                         x_hat0=torch.zeros(2), dtype=torch.float64)


IDENTIFICATION_RULES = {"sliding_P": GT0, "sliding_tau": GT0, "sliding_boundary": GE0}


@experiment("robot-identification",
            rules=IDENTIFICATION_RULES,
            help="book 8.5.1: two DNNs identify the arm's positions and velocities under "
                 "tau = (7 sin t, 0); dead-zone Riccati law vs sliding-mode learning",
            defaults={"t_end": 10.0, "dt": 2e-3, "method": "rk4", "compile": "trace",
                      "record_every": 5,
                      "transient": 2.0, "amplitude": 7.0, "P": 0.2, "K": 50.0, "d0": 0.1,
                      "sliding_P": 20.0, "sliding_tau": 0.01, "sliding_boundary": 0.05},
            key_help={
                "amplitude": "excitation torque tau = (amplitude sin t, 0) on link 1 (N m)",
                "P": "P of the dead-zone Riccati law, scalar x I (-)",
                "K": "learning gains K1 = K2 of the dead-zone Riccati law (-)",
                "d0": "dead zone: learning stops while |x_hat - x| <= d0 (rad or rad/s)",
                "sliding_P": "gain P of the sat(D / boundary) term of sliding-mode "
                             "learning (rad/s or rad/s^2)",
                "sliding_tau": "delay tau of the derivative estimate (x_t - x_t-tau) / tau (s)",
                "sliding_boundary": "boundary layer of sat(D / boundary) (rad or rad/s)",
            })
def robot_identification(cfg: dict, ctx: RunContext) -> ExperimentResult:
    arm = TwoLinkArm()
    exc = SumOfSines([[cfg["amplitude"]], [0.0]], [[1 / (2 * math.pi)], [0.0]])
    comps = {"plant": arm, "tau": exc, "pos": StateTap(arm, (0, 1)),
             "vel": StateTap(arm, (2, 3))}
    wiring = {"plant.u": "tau.value", "pos.x": "plant.x", "pos.u": "tau.value",
              "vel.x": "plant.x", "vel.u": "tau.value"}
    for law in ("dead_zone", "sliding_mode"):
        for part in ("pos", "vel"):
            dnn, name = arm_identifier(), f"{law}_{part}"
            lw: LearningLaw
            if law == "dead_zone":
                lw = DeadZoneRiccatiLaw(dnn, d0=cfg["d0"], P=cfg["P"], K1=cfg["K"], K2=cfg["K"])
                wiring |= {f"{name}_dnn.W2": f"{name}_law.W2"}
            else:
                lw = SlidingModeLaw(dnn, P=cfg["sliding_P"], tau=cfg["sliding_tau"],
                                    boundary_layer=cfg["sliding_boundary"])
            comps[f"{name}_dnn"], comps[f"{name}_law"] = dnn, lw
            wiring |= identifier_wiring(identifier=f"{name}_dnn", law=f"{name}_law",
                                        x=f"{part}.z", u="tau.value")
    tr = simulate_arm(ClosedLoop(comps, wiring), cfg["t_end"], cfg, ctx)
    t, x = tr.t, tr["plant.x"][:, 0]
    sel = t >= cfg["transient"]
    metrics: dict[str, float] = {}
    x_hat = {}
    for law in ("dead_zone", "sliding_mode"):
        xh = torch.cat([tr[f"{law}_pos_dnn.x_hat"][:, 0], tr[f"{law}_vel_dnn.x_hat"][:, 0]], -1)
        x_hat[law] = xh
        err = xh - x
        metrics[f"{law}_rms_error_position"] = float(err[sel, :2].pow(2).sum(-1).mean().sqrt())
        metrics[f"{law}_rms_error_velocity"] = float(err[sel, 2:].pow(2).sum(-1).mean().sqrt())
        metrics[f"{law}_rms_error"] = float(err[sel].pow(2).sum(-1).mean().sqrt())
        metrics[f"{law}_max_weight"] = float(max(tr[f"{law}_{p}_law.W1"].abs().max()
                                                 for p in ("pos", "vel")))
    metrics["rms_ratio_dead_zone_to_sliding"] = (metrics["dead_zone_rms_error"]
                                                 / metrics["sliding_mode_rms_error"])
    metrics["tap_mismatch"] = float((tr["pos.z"][:, 0] - x[:, :2]).abs().max())
    names = ("q1", "q2", "q1'", "q2'")
    figures = {
        "dead_zone": compare_states(t, {"plant": x, "DNN": x_hat["dead_zone"]}, names=names,
                                    title="dead-zone law (book fig. 8.2-8.3, 8.5-8.6)"),
        "sliding_mode": compare_states(t, {"plant": x, "DNN": x_hat["sliding_mode"]},
                                       names=names, title="sliding-mode learning "
                                       "(book fig. 8.8-8.11)"),
        "weights": plot_signals(t, {"W (dead zone, positions)": tr["dead_zone_pos_law.W1"][
            :, 0].reshape(len(t), -1)}, ylabel="W", title="weights (book fig. 8.4)"),
    }
    return ExperimentResult(
        trajectory={"t": t, "x": x, "u": tr["tau.value"][:, 0],
                    "x_hat": x_hat["sliding_mode"], "x_hat_dead_zone": x_hat["dead_zone"],
                    "W1_dead_zone_pos": tr["dead_zone_pos_law.W1"][:, 0],
                    "W1_dead_zone_vel": tr["dead_zone_vel_law.W1"][:, 0],
                    "W1_sliding_pos": tr["sliding_mode_pos_law.W1"][:, 0],
                    "W1_sliding_vel": tr["sliding_mode_vel_law.W1"][:, 0]},
        metrics=metrics, figures=figures, status=tr.status, message=tr.message,
        notes={
            "networks": "positions and velocities each by x_hat' = -2 x_hat + W sigma(x_hat) + "
                        "W' phi(x_hat) tau (parallel), W(0) = [[1, 10], [10, 1]], W'(0) = 0.1 I",
            "dead_zone": f"W' = -s_t K P D sigma^T (and W'), P = {cfg['P']} I, K = {cfg['K']} "
                         f"(book: no K printed), s_t = [|D| > {cfg['d0']}]",
            "sliding_mode": f"algebraic W = [(x_t - x_t-tau)/tau - A x_hat - W' phi tau - P "
                            f"sat(D/phi)] sigma^T / |sigma|^2, P = {cfg['sliding_P']}, tau = "
                            f"{cfg['sliding_tau']} s, boundary {cfg['sliding_boundary']} "
                            "(ch. 3/7 reconstruction; W' fixed at 0.1 I)",
            "excitation": f"tau = ({cfg['amplitude']} sin t, 0) N m, open loop; the arm swings "
                          "through large angles",
            "states": "the laws read the arm's positions / velocities through StateTap "
                      "states (equal to the plant's to rounding: metric tap_mismatch)",
        })



__all__ = ["arm_identifier"]
