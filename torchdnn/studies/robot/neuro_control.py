"""Two-link arm, book 8.5.2: PD warm-up while the DNN learns, then direct linearisation
with the exact / sliding / local-optimal compensators (``robot-neuro-control``);
numerical choices in :mod:`torchdnn.studies.robot`."""

from __future__ import annotations

import math
from typing import Any

import torch

from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.laws.base import identifier_wiring
from torchdnn.plotting import plot_signals
from torchdnn.runner.base import ExperimentResult, RunContext, experiment
from torchdnn.runner.schema_rules import Cross, Rule
from torchdnn.runner.schema_tables import GE0, GT0, INT_GE0, INT_GE1
from torchdnn.sim import ClosedLoop
from torchdnn.sim.blocks import SampleSelect
from torchdnn.studies.robot.arm_setup import (
    ARM_RULES,
    FRICTION_DEFAULTS,
    FRICTION_HELP,
    arm_from_config,
    simulate_arm,
)
from torchdnn.studies.robot.controllers import PDController
from torchdnn.studies.robot.references import NeuroRobotReference

NEURO_VARIANTS = ("exact", "sliding", "local_optimal")
#: the items of :data:`NEURO_BEYOND_BOOK` (metric ``<compensator>_uses_<item>`` = 1 / 0)
NEURO_EXTRA_INFORMATION = {
    "known_inertia": "known M(q) (tau = M v, Remark 8.6)",
    "measured_velocity": "measured q' (theta = q' + Lambda_s q)",
    "true_drift": "the plant's true drift theta' at zero input (PlantDrift)",
    "chosen_gain": "a constant of ours where the book's is unreadable or missing",
}
_NEURO_USES = {"exact": ("known_inertia", "measured_velocity", "true_drift"),
               "sliding": ("known_inertia", "measured_velocity", "chosen_gain"),
               "local_optimal": ("known_inertia", "measured_velocity", "chosen_gain")}
_NEURO_DETAIL = {"exact": "", "sliding": " (k = 40)",
                 "local_optimal": " (Q = 0.5, book: none; R read as 1/30)"}
#: what each 8.5.2 compensator uses that the book's controller does not have (composite
#: variable; see :func:`neuro_control_loop`)
NEURO_BEYOND_BOOK = {name: "; ".join(NEURO_EXTRA_INFORMATION[k] for k in uses)
                     + _NEURO_DETAIL[name] for name, uses in _NEURO_USES.items()}
NEURO_VARIABLES = ("composite", "position")

#: defaults of ``robot-neuro-control`` (also used by :func:`neuro_control_loop`)
NEURO_DEFAULTS: dict[str, Any] = {
    "step_time": 0.002, "warmup_steps": 480, "switch_steps": [800, 2000, 2800],
    "end_steps": 3000, "dt": 6e-3, "method": "rk4", "compile": "trace", "record_every": 1,
    "smooth": 0.1,
    "variable": "composite", "Lambda_s": 5.0, "A": -1.5, "K_law": 50.0, "Kp_warmup": 5.0,
    "Kd_warmup": 10.0, "k_sliding": 40.0, "Lambda": 4.5, "Q": 0.5, "R": 1 / 30,
    "gain": 2.0, "transient_steps": 250, **FRICTION_DEFAULTS,
}


def scalar_riccati_root(a: float, lam: float, q: float) -> float:
    """Stabilising root of ``2 a P + lam P^2 + q = 0`` (6.25 with ``A = a I``,
    ``Lambda = lam I``, ``Q = q I``): ``P = (-a - sqrt(a^2 - lam q)) / lam``; also at the
    double root ``a^2 = lam q``, where the Hamiltonian test of :func:`solve_riccati`
    refuses (eigenvalues on the imaginary axis)."""
    if not (a < 0 and lam > 0 and q >= 0):
        raise ValueError(f"expected A = a I with a < 0, Lambda > 0, Q >= 0; got a = {a}, "
                         f"Lambda = {lam}, Q = {q}")
    disc = a * a - lam * q
    if disc < 0:
        raise ValueError(f"Q = {q}: no real Riccati solution, need Q <= a^2 / Lambda = "
                         f"{a * a / lam:g}")
    return (-a - math.sqrt(disc)) / lam


def neuro_control_loop(cfg: dict | None = None, variants=NEURO_VARIANTS) -> ClosedLoop:
    """Book 8.5.2 as one batch (sample b runs ``variants[b]``; ``cfg`` overrides
    :data:`NEURO_DEFAULTS`).

    **Why not the literal form.** The book's network ``theta_hat' = -1.5 theta_hat +
    W sigma(theta_hat) + tau`` on the joint positions ``theta = q`` treats the torque as a
    velocity: the arm is second order, ``q'`` carries no ``tau``, the exact compensator
    6.11 then degenerates to a weak PD and the sliding / local-optimal ones have no
    velocity damping (they diverge: ``variable = "position"`` keeps this form).

    **Reconstruction** (``variable = "composite"``, default): the same first-order network
    (2 states, ``A = -1.5 I``, unit input gain) on the filtered variable
    ``theta = q' + Lambda_s q`` (:class:`CompositeVariable`), and the torque
    ``tau = M(q) v`` (:class:`InertiaMap`, M known as in Remark 8.6). Then

        theta' = f(t, q, q') + v,   f = Lambda_s q' - M^-1 (C q' + g + W2)

    (f: the arm's drift, unknown to the controller), so ``v`` enters ``theta'`` exactly as
    ``tau`` enters the network: the plant model of 6.4 ``theta' = A theta + W sigma +
    v + d`` holds with the identification residual ``d = f - A theta - W sigma(theta_hat)``.
    The network is trained on-line by the Riccati gradient law ``W' = -K P (theta_hat -
    theta) sigma^T`` (P = I; K = ``K_law``; the book gives none) from t = 0 on.

    * warm-up (``t < warmup_steps``): the book's PD ``tau = -Kp (q - q*) - Kd q'``,
      ``Kp = 5 I``, ``Kd = 10 I`` (the network sees ``v = M^-1 tau``);
    * then direct linearisation 6.9 ``v = u1 + u2``, ``u1 = theta*' - A theta* -
      W sigma(theta_hat)`` (:class:`DirectLinearization`, ``B = I``) with ``theta* =
      q*' + Lambda_s q*``, ``theta*' = q*'' + Lambda_s q*'``, so that the tracking error
      ``D = theta - theta*`` obeys ``D' = A D + u2 + d`` (6.10) and ``e = q - q*`` obeys
      ``e' = -Lambda_s e + D``.

    Compensators ``u2`` (sample's variant):

    * ``exact`` (6.11, :class:`ExactCompensator`): ``u2 = A (theta - theta_hat) -
      (theta' - theta_hat')``, both derivatives at zero input (``theta'`` from the
      measured drift, :class:`PlantDrift`): ``u2 = -d`` and ``D' = A D`` exactly (6.12):
      ``D(t) = exp(A (t - t_on)) D(t_on)`` (metric ``exact_decay_mismatch``);
    * ``sliding`` (6.16, :class:`SlidingModeCompensator`): ``u2 = -k P^-1 sgn(D)``,
      ``A^T P + P A = -I`` (``P = I / 3``), sliding while ``k > lambda_max(P) |d|``
      (metric ``sliding_gain_margin = k / (lambda_max(P) max |d|)``; the book's gain is
      unreadable: k = 40 gives a margin of 1.17 at the defaults, k = 30 one of 0.98);
      chatters;
    * ``local_optimal`` (6.28, :class:`LocalOptimalCompensator`): ``u2 = -g R^-1 P_t D``,
      ``P_t`` from the differential Riccati ``A^T P + P A + P Lambda P + Q = -P'``
      (:class:`DifferentialRiccati`), ``Lambda = 4.5 I`` (book), started on the
      algebraic root ``P = (-a - sqrt(a^2 - 4.5 Q)) / 4.5`` (A = a I; real for
      Q <= a^2 / 4.5 = 0.5). **Reading of R (decision):** the book prints
      ``R = 1/4``, ``P ~ 0.33`` and the law ``u2 = -20 (theta - theta*)``; with its own
      ``u2 = -2 R^-1 P D`` R = 1/4 gives -2.7, not -20. ``R = 1/30`` with ``Q = 0.5``
      (the book gives no Q; 0.5 is the double root, ``P = 1/3``) gives every printed
      number at once: P = 0.333, ``2 R^-1 P = 20`` exactly, with no fitted factor, so
      ``R = 1/30`` (a misread 1/4 in the print, we assume) and ``g = 2`` are the
      defaults. The earlier reading (R = 1/4, Q = 0.49, P = 0.286 and a fitted factor
      ``g = 17.5`` for the gain 20) gives the same closed loop (only ``g R^-1 P`` enters):
      ``--set R=0.25 --set Q=0.49 --set gain=17.5``; R = 1/4 with the printed factor 2
      is too weak (``--set R=0.25``: closing note of the README).

    Information each compensator uses beyond the book's controller
    (:data:`NEURO_BEYOND_BOOK`, also in ``config.json`` and the README table): all three
    use the known M(q) (``tau = M v``) and the measured q' (in ``theta``); ``exact`` also
    the plant's true drift (:class:`PlantDrift`) for ``theta'`` at zero input;
    ``sliding`` a gain k of our choice (the book's is unreadable); ``local_optimal`` our
    Q (the book gives none) and the R reading above.
    """
    from torchdnn.control.compensators import (
        ExactCompensator,
        LocalOptimalCompensator,
        PlantDrift,
        SlidingModeCompensator,
    )
    from torchdnn.control.differential_riccati import DifferentialRiccati
    from torchdnn.control.linearization import CompensatedInput, DirectLinearization
    from torchdnn.laws.riccati import RiccatiLaw
    from torchdnn.sim.signals import Switch
    from torchdnn.studies.robot.controllers import CompositeVariable, InertiaMap

    cfg = NEURO_DEFAULTS | (cfg or {})  # a RecordedConfig keeps recording
    variants = tuple(variants)
    bad = set(variants) - set(NEURO_VARIANTS)
    if bad:
        raise ValueError(f"variants: unknown {sorted(bad)}; expected from {NEURO_VARIANTS}")
    if cfg["variable"] not in NEURO_VARIABLES:
        raise ValueError(f"variable: expected one of {NEURO_VARIABLES}, got "
                         f"{cfg['variable']!r}")
    composite = cfg["variable"] == "composite"
    if composite and not cfg["Lambda_s"] > 0:
        raise ValueError(f"Lambda_s: expected > 0 1/s, got {cfg['Lambda_s']}")
    st = cfg["step_time"]
    arm = arm_from_config(cfg)
    A = float(cfg["A"])
    dnn = DNNIdentifier(2, 2, A=A, input_mode="direct", x_hat0=torch.zeros(2),
                        dtype=torch.float64)
    Am = A * torch.eye(2, dtype=torch.float64)
    lam = cfg["Lambda_s"] if composite else 0.0
    comps = {
        "plant": arm, "drift": PlantDrift(arm),
        "theta": CompositeVariable(2, Lambda_s=lam),
        "theta_ref": CompositeVariable(2, Lambda_s=lam),
        "ref": NeuroRobotReference([s * st for s in cfg["switch_steps"]],
                                   smooth=cfg["smooth"]),
        "dnn": dnn, "law": RiccatiLaw(dnn, K1=cfg["K_law"], P=1.0),
        "lin": DirectLinearization(dnn),
        "exact": ExactCompensator(dnn),
        "sliding": SlidingModeCompensator(Am, cfg["k_sliding"]),
        "riccati": DifferentialRiccati(Am, cfg["Lambda"], cfg["Q"],
                                       P0=scalar_riccati_root(A, cfg["Lambda"], cfg["Q"])),
        "lo": LocalOptimalCompensator(R=cfg["R"], P=torch.eye(2), gain=cfg["gain"]),
        "sel1": SampleSelect([v == "exact" for v in variants]),
        "sel2": SampleSelect([v == "local_optimal" for v in variants]),
        "neuro": CompensatedInput(),
        "pd": PDController(2, Kp=cfg["Kp_warmup"], Kd=cfg["Kd_warmup"]),
        "switch": Switch(cfg["warmup_steps"] * st),
    }
    wiring = {
        "drift.x": "plant.x", "theta.x": "plant.x", "theta.dx": "drift.dx",
        "theta_ref.x": "ref.x", "theta_ref.dx": "ref.dx",
        "lin.x_hat": "dnn.x_hat", "lin.W1": "law.W1", "lin.x_ref": "theta_ref.theta",
        "lin.dx_ref": "theta_ref.dtheta",
        "exact.x": "theta.theta", "exact.x_hat": "dnn.x_hat", "exact.dx": "theta.dtheta",
        "exact.W1": "law.W1", "sliding.x": "theta.theta", "sliding.x_ref": "theta_ref.theta",
        "lo.x": "theta.theta", "lo.x_ref": "theta_ref.theta", "lo.P": "riccati.P",
        "sel1.a": "exact.u2", "sel1.b": "sliding.u2", "sel2.a": "lo.u2", "sel2.b": "sel1.value",
        "neuro.u1": "lin.u1", "neuro.u2": "sel2.value",
        "pd.x": "plant.x", "pd.v": "plant.x", "pd.x_ref": "ref.x_pd",
    }
    if composite:  # network input v (rad/s^2), torque tau = M(q) v
        comps |= {"pd_v": InertiaMap(arm, inverse=True), "tau": InertiaMap(arm)}
        wiring |= {"pd_v.x": "plant.x", "pd_v.v": "pd.u", "switch.before": "pd_v.out",
                   "switch.after": "neuro.u", "tau.x": "plant.x", "tau.v": "switch.value",
                   "plant.u": "tau.out"}
    else:  # the book's literal form: network input = torque
        wiring |= {"switch.before": "pd.u", "switch.after": "neuro.u",
                   "plant.u": "switch.value"}
    wiring |= identifier_wiring(x="theta.theta", u="switch.value")
    return ClosedLoop(comps, wiring)


def neuro_torque_signal(cfg: dict) -> str:
    """The loop signal that carries the applied joint torque (N m) of
    :func:`neuro_control_loop`."""
    return "tau.out" if cfg.get("variable", "composite") == "composite" else "switch.value"


NEURO_RULES = {
    **ARM_RULES, "step_time": GT0, "warmup_steps": INT_GE0,
    "switch_steps": Rule(free_shape=True, min_length=1, integer=True, gt=0),
    "end_steps": INT_GE1,
    "variable": Rule(choices=("composite", "position")), "Lambda_s": GT0, "K_law": GT0,
    "Kp_warmup": GE0, "Kd_warmup": GE0, "k_sliding": GE0, "Q": Rule(gt=0.0, le=0.5),
    "transient_steps": INT_GE0}
NEURO_CROSS = (
    Cross(("warmup_steps", "transient_steps", "end_steps"),
          lambda c: c["warmup_steps"] + c["transient_steps"] < c["end_steps"],
          "warmup_steps + transient_steps < end_steps"),
    Cross(("switch_steps", "end_steps"),
          lambda c: all(s < c["end_steps"] for s in c["switch_steps"])
          and list(c["switch_steps"]) == sorted(set(c["switch_steps"])),
          "switch_steps increasing and < end_steps"),
    Cross(("dt", "step_time", "end_steps"),
          lambda c: c["dt"] <= c["step_time"] * c["end_steps"],
          "dt <= step_time * end_steps"))


@experiment("robot-neuro-control",
            rules=NEURO_RULES, cross=NEURO_CROSS,
            help="book 8.5.2: PD warm-up while the DNN learns, then direct linearisation "
                 "with the exact / sliding / local-optimal (differential Riccati) compensators",
            defaults=NEURO_DEFAULTS,
            key_help={
                **FRICTION_HELP,
                "step_time": "duration of one book time step (the book's time axis is in "
                             "steps) (s)",
                "warmup_steps": "PD warm-up length; neuro control from then on (steps)",
                "switch_steps": "times of the link-2 square-wave switches (steps)",
                "end_steps": "simulated horizon (steps)",
                "smooth": "time constant of the sigmoid smoothing each link-2 jump (s)",
                "variable": "network variable: 'composite' theta = q' + Lambda_s q with "
                            "tau = M(q) v (default), or 'position' theta = q with tau = v "
                            "(the book's literal form; diverges) (-)",
                "Lambda_s": "Lambda_s of theta = q' + Lambda_s q; position error = D "
                            "low-pass filtered at Lambda_s (1/s)",
                "A": "network matrix A = a I (book: -1.5) (1/s)",
                "K_law": "learning gain K of the network's Riccati gradient law (-)",
                "Kp_warmup": "proportional gain of the warm-up PD (N m/rad)",
                "Kd_warmup": "derivative gain of the warm-up PD (N m s/rad)",
                "k_sliding": "gain k of the sliding-mode compensator u2 = -k P^-1 sgn(D) "
                             "(units of theta')",
                "Lambda": "Lambda of the differential Riccati A^T P + P A + P Lambda P + Q "
                          "= -P' (book 4.5) (-)",
                "Q": "Q of the differential Riccati (<= 0.5 for a real solution; 0.5: "
                     "P = 1/3, the book's ~0.33) (-)",
                "R": "input weight R of the local-optimal compensator (printed 1/4; read "
                     "as 1/30, the value for which -2 R^-1 P gives the printed -20) (-)",
                "gain": "factor g of u2 = -g R^-1 P D (book: 2) (-)",
                "transient_steps": "steps after the warm-up left out of the error metrics "
                                   "(steps)",
            })
def robot_neuro_control(cfg: dict, ctx: RunContext) -> ExperimentResult:
    st = cfg["step_time"]
    loop = neuro_control_loop(cfg)
    B = len(NEURO_VARIANTS)
    tr = simulate_arm(loop, cfg["end_steps"] * st, cfg, ctx, batch=B)
    t = tr.t
    q, qr = tr["plant.x"][..., :2], tr["ref.x"][..., :2].expand(len(t), B, 2)
    u = tr[neuro_torque_signal(cfg)]
    e = q - qr
    D = tr["theta.theta"] - tr["theta_ref.theta"].expand(len(t), B, 2)
    t_on = cfg["warmup_steps"] * st
    on = t >= t_on - 1e-9 * st
    sel = t >= t_on + cfg["transient_steps"] * st - 1e-9 * st
    metrics: dict[str, float] = {}
    for b, name in enumerate(NEURO_VARIANTS):
        eb = e[sel][:, b]
        metrics[f"{name}_rms_error"] = float(eb.pow(2).sum(-1).mean().sqrt())
        metrics[f"{name}_rms_error_q1"] = float(eb[:, 0].pow(2).mean().sqrt())
        metrics[f"{name}_rms_error_q2"] = float(eb[:, 1].pow(2).mean().sqrt())
        metrics[f"{name}_max_error"] = float(eb.norm(dim=-1).max())
        metrics[f"{name}_rms_theta_error"] = float(D[sel][:, b].pow(2).sum(-1).mean().sqrt())
        metrics[f"{name}_input_tv"] = float(u[on][:, b].diff(dim=0).abs().sum())
        metrics[f"{name}_input_rms"] = float(u[sel][:, b].pow(2).sum(-1).mean().sqrt())
        metrics[f"{name}_input_max"] = float(u[on][:, b].abs().max())
    # 6.12: D(t) = exp(A (t - t_on)) D(t_on) under exact compensation
    b_ex = NEURO_VARIANTS.index("exact")
    i_on = int(on.nonzero()[0])
    D_on = D[i_on, b_ex]
    pred = torch.exp(cfg["A"] * (t[on] - t[i_on])).unsqueeze(-1) * D_on
    metrics["exact_decay_mismatch"] = float((D[on][:, b_ex] - pred).norm(dim=-1).max()
                                            / D_on.norm())
    # residual d = -u2_exact (every sample computes it) against the sliding gain (6.16)
    b_sl = NEURO_VARIANTS.index("sliding")
    d_max = float(tr["exact.d_hat"][sel][:, b_sl].abs().max())
    lam_P = float(torch.linalg.eigvalsh(loop.blocks["sliding"].P).max())
    metrics["sliding_residual_max"] = d_max
    metrics["sliding_gain_margin"] = cfg["k_sliding"] / (lam_P * d_max)
    P_end = tr["riccati.P"][-1, NEURO_VARIANTS.index("local_optimal")]
    metrics["riccati_P"] = float(P_end[0, 0])
    metrics["local_optimal_feedback_gain"] = float(cfg["gain"] / cfg["R"] * P_end[0, 0])
    metrics["identification_error_at_switch"] = float(
        (tr["dnn.x_hat"][i_on, 0] - tr["theta.theta"][i_on, 0]).norm())
    for name in NEURO_VARIANTS:  # information beyond the book (README table column)
        for item in NEURO_EXTRA_INFORMATION:
            metrics[f"{name}_uses_{item}"] = float(item in _NEURO_USES[name])
    metrics["tv_ratio_sliding_to_local_optimal"] = (metrics["sliding_input_tv"]
                                                    / metrics["local_optimal_input_tv"])
    figures = {}
    for j in range(2):
        figures[f"link{j + 1}"] = plot_signals(
            t, {"reference": qr[:, 0, j], **{n: q[:, b, j] for b, n in
                                             enumerate(NEURO_VARIANTS)}},
            ylabel=f"q{j + 1} [rad]", title=f"link {j + 1} (book fig. 8.12-8.19)")
    figures["inputs"] = plot_signals(t, {n: u[:, b] for b, n in enumerate(NEURO_VARIANTS)},
                                     ylabel="tau [N m]", title="joint torques "
                                     "(book fig. 8.14, 8.17, 8.20)")
    figures["theta_error"] = plot_signals(
        t, {n: D[:, b] for b, n in enumerate(NEURO_VARIANTS)},
        ylabel="theta - theta* [rad/s]", title="filtered tracking error D (6.10)")
    lam = cfg["Lambda_s"]
    return ExperimentResult(
        trajectory={"t": t, "x": tr["plant.x"], "u": u, "x_ref": tr["ref.x"][:, 0],
                    "q": q, "q_ref": qr[:, 0], "tau": u, "theta": tr["theta.theta"],
                    "theta_ref": tr["theta_ref.theta"][:, 0], "x_hat": tr["dnn.x_hat"],
                    "W1": tr["law.W1"], "P": tr["riccati.P"], "d_hat": tr["exact.d_hat"]},
        metrics=metrics, figures=figures, status=tr.status, message=tr.message,
        notes={
            "batch": f"batch axis = variants {list(NEURO_VARIANTS)}",
            "time": f"one book step = {st} s (the book's axis is in steps): PD until "
                    f"{cfg['warmup_steps']} steps, link-2 switches at {cfg['switch_steps']}, "
                    f"end {cfg['end_steps']}; RK4 step dt = {cfg['dt']} s; errors over t >= "
                    f"warm-up + {cfg['transient_steps']} steps",
            "variable": (f"theta = q' + {lam} q (1/s), theta* = q*' + {lam} q*; torque tau = "
                         "M(q) v (known M, Remark 8.6): v enters theta' with unit gain as "
                         "tau enters the book's network (the literal theta = q treats the "
                         "torque as a velocity and diverges: --set variable=position)")
            if cfg["variable"] == "composite" else
            "theta = q, tau = v (book literal; torque acts as a velocity)",
            "identifier": f"theta_hat' = {cfg['A']} theta_hat + W sigma(theta_hat) + v, "
                          f"sigma = 2/(1+e^-2x) - 1/2, W(0) = 0, Riccati law K = "
                          f"{cfg['K_law']}, P = I (book: no K)",
            "linearisation": "v = u1 + u2, u1 = theta*' - A theta* - W sigma(theta_hat) "
                             "(6.9); D = theta - theta*: D' = A D + u2 + d (6.10)",
            "reference": f"q1* = 0.5 sin t, q2* = +-2 square wave, jumps smoothed by a "
                         f"sigmoid of {cfg['smooth']} s",
            "exact": "u2 = A (theta - theta_hat) - (theta' - theta_hat') at zero input, "
                     "theta' from the measured drift: D' = A D exactly (6.12)",
            "sliding": f"u2 = -k P^-1 sgn(D), P = {lam_P:.4g} I (A^T P + P A = -I), k = "
                       f"{cfg['k_sliding']} (book: garbled gain); sliding needs k > "
                       "lambda_max(P) |d| (metric sliding_gain_margin)",
            "local_optimal": f"u2 = -g R^-1 P D, g = {cfg['gain']}, R = {cfg['R']}, P from "
                             f"A^T P + P A + P Lambda P + Q = -P', Lambda = {cfg['Lambda']}, "
                             f"Q = {cfg['Q']} (book: none; real P needs Q <= 0.5): P = "
                             f"{metrics['riccati_P']:.3f}, gain g R^-1 P = "
                             f"{metrics['local_optimal_feedback_gain']:.2f} (book prints -20 "
                             "and P ~ 0.33 with R = 1/4, which its -2 R^-1 P does not give; "
                             "R = 1/30 with Q = 0.5 gives both: our reading)",
            "information_beyond_book": dict(NEURO_BEYOND_BOOK),
        })


__all__ = ["neuro_control_loop", "NEURO_VARIANTS", "NEURO_DEFAULTS", "NEURO_BEYOND_BOOK",
           "scalar_riccati_root", "neuro_torque_signal"]
