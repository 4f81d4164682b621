"""Robot-manipulator control of book ch. 8: PD (8.29, 8.42), the RBF compensator of
friction and gravity with the dead-zone learning laws (8.24-8.30, 8.50, Remark 8.7),
computed torque with the exact model (baseline), the admissible observer gain bound
of Theorem 8.4 (8.54, 8.65), and the two maps of the 8.5.2 neuro controller
(:class:`CompositeVariable` ``theta = q' + Lambda_s q``, :class:`InertiaMap`
``tau = M(q) v``).

Signals (n joints, the two-link arm: n = 2): ``x = (x1, x2) = (q, q')`` (2n,) in rad and
rad/s; ``x_ref = (x1d, x2d)`` (2n,); torques ``u`` (n,) in N m. The velocity used by a
controller comes from its ``v`` input, a (2n,) signal whose last n entries are read: wire
it to ``plant.x`` (measured velocity) or to a high-gain observer's ``x_hat``
(``x2_hat``, 8.42). Tracking error ``s = (x1 - x1d, v2 - x2d)`` (book: ``s = (x~1, x~2)``).

Derivation of the learning laws used here (the printed 8.30 and 8.50 are garbled). With
``P(q, q') = W* Phi(V* z) + p~`` (8.24), ``W~ = W* - W``, ``V~ = V* - V`` (8.28) and the
first-order Taylor step ``Phi(V* z) = Phi(V z) + D_sigma V~ z + nu`` (Property 3,
``D_sigma = dPhi/d(Vz)``), the closed loop of 8.29 is
``M x~2' = -C x~2 - Kp x~1 - Kd x~2 - W~ Phi - W D_sigma V~ z - (W* nu + p~)`` (8.32,
8.37). In the derivative of
``V1 = x~2^T M x~2 / 2 + x~1^T Kp x~1 / 2 + tr(W~^T Kw^-1 W~) / 2 + tr(V~^T Kv^-1 V~) / 2``
(8.33) the weight terms cancel with

    W' = -d_t Kw x~2 Phi(V z)^T,     V' = -d_t Kv D_sigma^T W^T x~2 z^T            (8.30)

(``W`` (n, N), ``V`` (k, 2n); the book writes ``W^T`` and the factor 2 is absorbed in
``Kw``, ``Kv``), leaving ``V1' <= -x~2^T Kd x~2 + |x~2| eta + ...`` and so the dead zone
``d_t`` (Theorem 8.2): learning only while the error is outside the band where the
residual can dominate.

The printed 8.30 has two more terms; both are options of :class:`RBFCompensator`
(numbered decisions):

1. W law, ``-2 d_t Kw D_sigma V^T s x~2^T`` (``w_taylor="printed"``:
   ``W' = -d_t Kw x~2 (Phi + D_sigma V z)^T``). The printed 8.37 keeps only
   ``W~ Phi + W D_sigma V~ z`` and gives this term no source. Expanding exactly,
   ``W* Phi(V* z) - W Phi(V z) = W~ (Phi - D_sigma V z) + W D_sigma V~ z +
   [W~ D_sigma V* z + W* nu]`` (Lewis' form, bracket bounded), whose cancelling law is
   ``W' = -d_t Kw x~2 (Phi - D_sigma V z)^T`` (``w_taylor="derived"``, the opposite
   sign). Default ``"none"`` (the law above).
2. V law, ``+2 d_t l Kv s s^T V Lambda3`` (``l > 0``: ``V' += d_t l Kv Lambda3 (V z)
   z^T``, our V being the book's ``V^T``; ``Lambda3 = W*^T Lambda1 W*`` is unknown, a
   scalar x I or a (k, k) SPD matrix here). It comes from bounding the Taylor residual
   ``|nu|^2 <= l |V~ z|^2`` and is positive feedback on V. Default ``l = 0``.
3. Dead zone (Remark 8.7): a fixed band (``dead_zone``) or the band of the bound,
   :func:`remark87_dead_zone`.
4. ``P21`` (8.50): from ``Q`` by 8.49 (default ``Q = I``) or from a given ``P``
   (:data:`BOOK_P`, the printed 8.5.3 matrix, see :func:`book_observer_matrices`).

Velocity-free variant (8.50, Theorem 8.4, Remark 8.6). With the observer error
``z_o = (x1 - x1_hat, eps (x2 - x2_hat))`` and ``V3 = (1 - d) V1 + d z_o^T P z_o``
(8.55), the weight terms of ``V3'`` multiply ``(1 - d) x~2 + 2 d eps M^-1 (P21 z_o1 +
P22 z_o2)``; choosing P22 so that the unmeasured ``x2 - x2_hat`` cancels (8.53) leaves the
measurable

    psi = (x2_hat - x2d) + (2 d eps / (1 - d)) M(x1)^-1 P21 (x1 - x1_hat),

which replaces ``x~2`` in 8.30 (the ``1 / (1 - d)`` of 8.50 is absorbed). ``M`` must be
known (Remark 8.6); ``P21`` is the off-diagonal block of ``A^T P + P A = -Q`` (8.49),
``A = [[-K1, I], [-K2, 0]]``. For a non-symmetric ``P`` (the book's) ``d(z^T P z)/dt =
z^T (P + P^T) z'``: the coupling is the block of the symmetric part,
``(P21 + P12^T) / 2`` (the printed 8.51 writes ``P12``, as for a symmetric P).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchdnn.linalg.matrices import batched_matvec, cast, spd_matrix
from torchdnn.plants.arm import TwoLinkArm
from torchdnn.sim.component import Component, Signals, StateDict
from torchdnn.studies.robot.joint_tracking import JointTracking, split_joints

#: book 8.5.3: PD gains
KP_BOOK = (31.0, 45.0)
KD_BOOK = (60.0, 80.0)
#: book 8.65 constants (a1 = lambda(Kd), a2 = |Q|, kappa2, beta1), d = 0.5 -> eps < 0.0558
BOOK_865 = {"a1": 80.0, "a2": 45.0, "kappa2": 84.3242, "beta1": 80.0288}


class PDController(JointTracking):
    """``u = -Kp (x1 - x1d) - Kd (v2 - x2d) + tau_c`` (book 8.29 with ``v = x``, 8.42 with
    ``v = x_hat``). ``Kp``, ``Kd`` (n, n) SPD (scalars/vectors accepted; book:
    diag(31, 45), diag(60, 80) in N m/rad, N m s/rad). Input ``tau_c`` (n,): a compensation
    torque (an :class:`RBFCompensator`'s ``tau_c``; zero when unwired: PD alone).
    Output ``u`` (n,) N m."""

    Kp: Tensor
    Kd: Tensor

    input_names = ("x", "v", "x_ref", "tau_c")
    output_names = ("u",)

    def __init__(self, n: int = 2, *, Kp=KP_BOOK, Kd=KD_BOOK):
        super().__init__(n)
        self.register_buffer("Kp", spd_matrix("Kp", Kp, n))
        self.register_buffer("Kd", spd_matrix("Kd", Kd, n))

    def has_default_input(self, name: str) -> bool:
        return name == "tau_c"

    def default_input(self, name, batch, dtype, device) -> Tensor:
        return torch.zeros(batch, self.n, dtype=dtype, device=device)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        s = self.tracking_error(inputs)
        n = self.n
        u = -s[..., :n] @ cast(self.Kp, s).T - s[..., n:] @ cast(self.Kd, s).T
        return {"u": u + inputs["tau_c"]}


class ComputedTorque(JointTracking):
    """Computed torque with the exact model (upper reference, not realisable without it):
    ``u = M(q) (q''_d - Kp e1 - Kd e2) + C(q, q') q' + g(q) + W2(t, q')``, ``e = s``.

    ``plant``: the :class:`TwoLinkArm` whose model is used (its friction mode included).
    ``Kp``, ``Kd`` (n, n) SPD in 1/s^2, 1/s (default 100, 20: critically damped at
    10 rad/s). Inputs as :class:`PDController` plus ``ddx_ref`` (n,) = ``q''_d``.
    """

    Kp: Tensor
    Kd: Tensor

    input_names = ("x", "v", "x_ref", "ddx_ref")
    output_names = ("u",)

    def __init__(self, plant: TwoLinkArm, *, Kp=100.0, Kd=20.0):
        super().__init__(2)
        if not isinstance(plant, TwoLinkArm):
            raise TypeError(f"plant: expected a TwoLinkArm, got {type(plant)}")
        self.plant = plant
        self.register_buffer("Kp", spd_matrix("Kp", Kp, 2))
        self.register_buffer("Kd", spd_matrix("Kd", Kd, 2))

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        s = self.tracking_error(inputs)
        q, qd = inputs["x"][..., :2], inputs["v"][..., 2:]
        a = inputs["ddx_ref"] - s[..., :2] @ cast(self.Kp, s).T \
            - s[..., 2:] @ cast(self.Kd, s).T
        p = self.plant
        u = batched_matvec(p.inertia(q), a) + batched_matvec(p.coriolis(q, qd), qd) \
            + p.gravity(q) + p.friction(t, qd)
        return {"u": u}


class JointReference(Component):
    """Smooth joint reference ``q_d = offset + amplitude sin(frequency t + phase)`` per
    joint, (n,) each (rad, rad/s). Outputs ``x = (q_d, q_d')`` (2n,) and ``ddx = q_d''``
    (n,) for the computed-torque baseline."""

    amplitude: Tensor
    frequency: Tensor
    offset: Tensor
    phase: Tensor

    output_names = ("x", "ddx")

    def __init__(self, amplitude, frequency, offset=0.0, phase=0.0):
        super().__init__()
        a = torch.as_tensor(amplitude, dtype=torch.float64).reshape(-1)
        n = a.shape[0]
        vals = {}
        for name, v in (("frequency", frequency), ("offset", offset), ("phase", phase)):
            t = torch.as_tensor(v, dtype=torch.float64).reshape(-1)
            if t.shape[0] == 1:
                t = t.expand(n).clone()
            if t.shape != (n,):
                raise ValueError(f"{name}: expected a scalar or shape ({n},), got "
                                 f"{tuple(t.shape)}")
            vals[name] = t
        self.n = n
        self.register_buffer("amplitude", a)
        for k, v in vals.items():
            self.register_buffer(k, v)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        a, w = cast(self.amplitude, t), cast(self.frequency, t)
        arg = w * t + cast(self.phase, t)
        q = cast(self.offset, t) + a * torch.sin(arg)
        dq = a * w * torch.cos(arg)
        ddq = -a * w**2 * torch.sin(arg)
        return {"x": torch.cat([q, dq], -1).unsqueeze(0), "ddx": ddq.unsqueeze(0)}


class CompositeVariable(Component):
    """Filtered joint variable ``theta = q' + Lambda_s q`` (n,) and its derivative
    ``theta' = q'' + Lambda_s q'`` (n,) from a (2n,) state ``x = (q, q')`` and its time
    derivative ``dx = (q', q'')`` (the first-order variable of the 8.5.2 neuro controller,
    see :func:`torchdnn.studies.robot.neuro_control_loop`).

    ``Lambda_s`` > 0 (1/s, scalar x I): a tracking error ``D = theta - theta*`` with
    ``theta* = q*' + Lambda_s q*`` is the sliding variable ``D = e' + Lambda_s e``,
    ``e = q - q*``, so ``e`` is ``D`` low-pass filtered at ``Lambda_s`` and
    ``|e| <= sup |D| / Lambda_s`` once the initial error has decayed. ``Lambda_s = 0``
    selects the book's literal variable ``theta = q``, ``theta' = q'`` (the joint
    positions). Wire ``dx`` to the plant's drift (:class:`~torchdnn.control.compensators.
    PlantDrift`) to get ``theta'`` at zero torque (the exact compensator 6.11), or to a
    reference's ``(q*', q*'')`` to get ``phi(theta*) = theta*'`` (6.9)."""

    input_names = ("x", "dx")
    output_names = ("theta", "dtheta")

    def __init__(self, n: int = 2, *, Lambda_s: float = 5.0):
        super().__init__()
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"n: expected an int >= 1 joints, got {n!r}")
        if not Lambda_s >= 0:
            raise ValueError(f"Lambda_s: expected >= 0 1/s (0: theta = q), got {Lambda_s}")
        self.n, self.Lambda_s = n, float(Lambda_s)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        (q, dq), (dq2, ddq) = split_joints(inputs["x"], self.n), split_joints(inputs["dx"], self.n)
        if self.Lambda_s == 0:
            return {"theta": q, "dtheta": dq2}
        return {"theta": dq + self.Lambda_s * q, "dtheta": ddq + self.Lambda_s * dq2}


class InertiaMap(Component):
    """Torque from an acceleration-level input and back with the known inertia (Remark 8.6:
    M is known): ``out = M(q) v`` (default) or ``out = M(q)^-1 v`` (``inverse=True``).

    With ``tau = M(q) v`` the arm obeys ``q'' = v + M^-1 (-C q' - g - W2)``: the input
    enters ``theta' = q'' + Lambda_s q'`` with unit gain, as ``tau`` enters the book's
    network ``theta_hat' = -1.5 theta_hat + W sigma(theta_hat) + tau`` (8.5.2). Inputs ``x``
    (2n,) (positions from ``x[:n]``), ``v`` (n,); output ``out`` (n,) (N m for ``M v``,
    rad/s^2 for ``M^-1 tau``). ``plant``: a :class:`TwoLinkArm` (2x2 closed-form inverse).
    """

    input_names = ("x", "v")
    output_names = ("out",)

    def __init__(self, plant: TwoLinkArm, *, inverse: bool = False):
        super().__init__()
        if not isinstance(plant, TwoLinkArm):
            raise TypeError(f"plant: expected a TwoLinkArm, got {type(plant)}")
        self.plant, self.inverse = plant, bool(inverse)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        p, v = self.plant, inputs["v"]
        # the entries of TwoLinkArm.inertia, without building the (B, 2, 2) matrix
        h = p.m2 * p.a1 * p.a2 * torch.cos(inputs["x"][..., 1])
        d = p.m2 * p.a2**2
        a = (p.m1 + p.m2) * p.a1**2 + d + 2 * h
        b = d + h
        if self.inverse:  # closed-form 2x2 solve, as TwoLinkArm.equations
            det = a * d - b**2
            out = torch.stack([(d * v[..., 0] - b * v[..., 1]) / det,
                               (a * v[..., 1] - b * v[..., 0]) / det], -1)
        else:
            out = torch.stack([a * v[..., 0] + b * v[..., 1], b * v[..., 0] + d * v[..., 1]], -1)
        return {"out": out}


# ---------------------------------------------------------------------------- 8.54 / 8.65
def observer_gain_polynomial(d: float, *, a1: float, a2: float, kappa2: float,
                             beta1: float) -> tuple[float, float, float, float, float]:
    """Coefficients ``(c4, c3, c2, c1, c0)`` of ``f(eps)`` in Theorem 8.4 (book 8.54; 8.65
    with the book's numbers):

        f(eps) = d^2 kappa2^2 / 2 eps^4 + (1 - d) d beta1 kappa2 eps^2
                 + (1 - d) d a1 kappa2 eps + (1 - d)^2 beta1^2 / 2 - (1 - d) d a1 a2.

    The printed 8.65 reads ``3555.3 d^2 eps^4 + 6748.4 (1-d) d eps^2 + 6745.9 (1-d) eps +
    3202.3 (1-d)^2 - 3600 (1-d) d`` (3555.3 = kappa2^2/2, 6748.4 = beta1 kappa2, 6745.9 =
    a1 kappa2, 3202.3 = beta1^2/2, 3600 = a1 a2); as printed its root for d = 0.5 is 0.0291,
    not the book's 0.0558. The book's 0.0558309561787 is the root when the linear term
    carries (1 - d) d like the quadratic one (with d = 0.5 only this factor matters, since
    d^2 = (1 - d) d = (1 - d)^2): that form is the one implemented.
    """
    if not 0 < d < 1:
        raise ValueError(f"d: expected 0 < d < 1, got {d}")
    for name, v in (("a1", a1), ("a2", a2), ("kappa2", kappa2), ("beta1", beta1)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name}: expected > 0, got {v}")
    return (d**2 * kappa2**2 / 2, 0.0, (1 - d) * d * beta1 * kappa2, (1 - d) * d * a1 * kappa2,
            (1 - d) ** 2 * beta1**2 / 2 - (1 - d) * d * a1 * a2)


def observer_eps_bound(d: float = 0.5, **constants: float) -> float:
    """Largest ``eps_bar`` with ``f(eps) < 0`` on ``(0, eps_bar)`` (Theorem 8.4, Remark 8.8).

    ``constants``: ``a1``, ``a2``, ``kappa2``, ``beta1`` (default: the book's 8.65 values
    ``BOOK_865``). Returns 0.0558309... for the book's values and d = 0.5. Raises a
    ``ValueError`` when ``f(0) >= 0`` (no admissible eps: the PD gains are too small for
    this d).
    """
    c = {**BOOK_865, **constants}
    coeffs = observer_gain_polynomial(d, **c)
    if coeffs[-1] >= 0:
        raise ValueError(f"f(0) = {coeffs[-1]:.4g} >= 0: no eps satisfies 8.54 for d = {d} "
                         f"(need (1 - d) beta1^2 / 2 < d a1 a2)")
    import numpy as np

    roots = np.roots(coeffs)
    real = sorted(float(r.real) for r in roots if abs(r.imag) < 1e-9 and r.real > 0)
    # f(0) < 0 and f -> +inf: the smallest positive real root ends the admissible interval
    return real[0]
