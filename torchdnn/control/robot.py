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
(numbered decisions, issue 25):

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
from collections.abc import Callable

import torch
from torch import Tensor

from torchdnn.linalg import solve_lyapunov
from torchdnn.linalg.matrices import as_matrix
from torchdnn.plants.arm import TwoLinkArm
from torchdnn.sim.component import Component, Signals, StateDict
from torchdnn.sim.shapes import static_shape

#: book 8.5.3: PD gains
KP_BOOK = (31.0, 45.0)
KD_BOOK = (60.0, 80.0)
#: book 8.65 constants (a1 = lambda(Kd), a2 = |Q|, kappa2, beta1), d = 0.5 -> eps < 0.0558
BOOK_865 = {"a1": 80.0, "a2": 45.0, "kappa2": 84.3242, "beta1": 80.0288}
#: book 8.5.3 "P and Q are selected as" (4 x 4, n = 2), read row by row from the garbled
#: print; see :func:`book_observer_matrices`
BOOK_P = ((5.0, 0.0, -0.5, 0.0), (0.0, 5.0, 0.0, -0.5), (-5.0, 0.0, 1.0, 0.0),
          (0.0, -5.0, 0.0, 1.0))
BOOK_Q = ((45.0, 0.0, 0.0, 0.0), (0.0, 45.0, 0.0, 0.0), (-45.0, 0.0, 5.5, 0.0),
          (0.0, -45.0, 0.0, 5.5))
#: the observer gains K1 = K2 for which the printed P, Q solve 8.49 exactly
BOOK_PQ_K = 10.0


def _split(v: Tensor, n: int) -> tuple[Tensor, Tensor]:
    if static_shape(v)[-1] != 2 * n:
        raise ValueError(f"expected a (2n,) = ({2 * n},) signal (positions, velocities), got "
                         f"{tuple(v.shape)}")
    return v[..., :n], v[..., n:]


def _gain(name: str, value, n: int) -> Tensor:
    K = as_matrix(name, value, n)
    if not torch.allclose(K, K.T) or bool((torch.linalg.eigvalsh(K) <= 0).any()):
        raise ValueError(f"{name}: expected a symmetric positive definite ({n}, {n}) gain "
                         f"(scalar, vector or matrix), got {K.tolist()}")
    return K


class JointTracking(Component):
    """Base of the joint-space controllers: inputs ``x`` (positions from ``x[:n]``), ``v``
    (velocities from ``v[n:]``), ``x_ref`` (2n,). ``tracking_error`` gives
    ``s = (x1 - x1d, v2 - x2d)`` (2n,)."""

    def __init__(self, n: int):
        super().__init__()
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"n: expected an int >= 1 joints, got {n!r}")
        self.n = n

    def tracking_error(self, inputs: Signals) -> Tensor:
        x1, _ = _split(inputs["x"], self.n)
        _, v2 = _split(inputs["v"], self.n)
        r1, r2 = _split(inputs["x_ref"], self.n)
        return torch.cat([x1 - r1, v2 - r2], -1)


class PDController(JointTracking):
    """``u = -Kp (x1 - x1d) - Kd (v2 - x2d) + tau_c`` (book 8.29 with ``v = x``, 8.42 with
    ``v = x_hat``). ``Kp``, ``Kd`` (n, n) SPD (scalars/vectors accepted; book:
    diag(31, 45), diag(60, 80) in N m/rad, N m s/rad). Input ``tau_c`` (n,): a compensation
    torque (an :class:`RBFCompensator`'s ``tau_c``; zero when unwired: PD alone).
    Output ``u`` (n,) N m."""

    input_names = ("x", "v", "x_ref", "tau_c")
    output_names = ("u",)

    def __init__(self, n: int = 2, *, Kp=KP_BOOK, Kd=KD_BOOK):
        super().__init__(n)
        self.register_buffer("Kp", _gain("Kp", Kp, n))
        self.register_buffer("Kd", _gain("Kd", Kd, n))

    def has_default_input(self, name: str) -> bool:
        return name == "tau_c"

    def default_input(self, name, batch, dtype, device) -> Tensor:
        return torch.zeros(batch, self.n, dtype=dtype, device=device)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        s = self.tracking_error(inputs)
        n = self.n
        u = -s[..., :n] @ self.Kp.to(s.dtype).T - s[..., n:] @ self.Kd.to(s.dtype).T
        return {"u": u + inputs["tau_c"]}


class ComputedTorque(JointTracking):
    """Computed torque with the exact model (upper reference, not realisable without it):
    ``u = M(q) (q''_d - Kp e1 - Kd e2) + C(q, q') q' + g(q) + W2(t, q')``, ``e = s``.

    ``plant``: the :class:`TwoLinkArm` whose model is used (its friction mode included).
    ``Kp``, ``Kd`` (n, n) SPD in 1/s^2, 1/s (default 100, 20: critically damped at
    10 rad/s). Inputs as :class:`PDController` plus ``ddx_ref`` (n,) = ``q''_d``.
    """

    input_names = ("x", "v", "x_ref", "ddx_ref")
    output_names = ("u",)

    def __init__(self, plant: TwoLinkArm, *, Kp=100.0, Kd=20.0):
        super().__init__(2)
        if not isinstance(plant, TwoLinkArm):
            raise TypeError(f"plant: expected a TwoLinkArm, got {type(plant)}")
        self.plant = plant
        self.register_buffer("Kp", _gain("Kp", Kp, 2))
        self.register_buffer("Kd", _gain("Kd", Kd, 2))

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        s = self.tracking_error(inputs)
        q, qd = inputs["x"][..., :2], inputs["v"][..., 2:]
        a = inputs["ddx_ref"] - s[..., :2] @ self.Kp.to(s.dtype).T \
            - s[..., 2:] @ self.Kd.to(s.dtype).T
        p = self.plant
        u = (p.inertia(q) @ a.unsqueeze(-1)).squeeze(-1) \
            + (p.coriolis(q, qd) @ qd.unsqueeze(-1)).squeeze(-1) + p.gravity(q) \
            + p.friction(t, qd)
        return {"u": u}


class JointReference(Component):
    """Smooth joint reference ``q_d = offset + amplitude sin(frequency t + phase)`` per
    joint, (n,) each (rad, rad/s). Outputs ``x = (q_d, q_d')`` (2n,) and ``ddx = q_d''``
    (n,) for the computed-torque baseline."""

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
        a, w = self.amplitude.to(t.dtype), self.frequency.to(t.dtype)
        arg = w * t + self.phase.to(t.dtype)
        q = self.offset.to(t.dtype) + a * torch.sin(arg)
        dq = a * w * torch.cos(arg)
        ddq = -a * w**2 * torch.sin(arg)
        return {"x": torch.cat([q, dq], -1).unsqueeze(0), "ddx": ddq.unsqueeze(0)}


class SampleSelect(Component):
    """Per-sample switch ``value[b] = a[b] if mask[b] else b_in[b]`` (input ``b`` zero when
    unwired): runs several controller variants as one batch of the same loop (sample b
    uses variant ``mask[b]``), so they share every step of the simulator. ``mask`` (B,)
    booleans; the loop must be simulated with ``batch = len(mask)``."""

    input_names = ("a", "b")
    output_names = ("value",)

    def __init__(self, mask):
        super().__init__()
        m = torch.as_tensor(mask, dtype=torch.bool).reshape(-1)
        if m.numel() < 1:
            raise ValueError("mask: expected at least one sample")
        self.register_buffer("mask", m)

    def has_default_input(self, name: str) -> bool:
        return name == "b"

    def default_input(self, name, batch, dtype, device) -> Tensor:
        return torch.zeros((), dtype=dtype, device=device)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        a, b = inputs["a"], inputs["b"]
        if static_shape(a)[0] not in (1, static_shape(self.mask)[0]):
            raise ValueError(f"a: batch {a.shape[0]} does not match mask of "
                             f"{self.mask.shape[0]} samples")
        m = self.mask.to(a.device).reshape(-1, *([1] * (a.dim() - 1)))
        return {"value": torch.where(m, a, b.to(a.dtype))}


class CompositeVariable(Component):
    """Filtered joint variable ``theta = q' + Lambda_s q`` (n,) and its derivative
    ``theta' = q'' + Lambda_s q'`` (n,) from a (2n,) state ``x = (q, q')`` and its time
    derivative ``dx = (q', q'')`` (the first-order variable of the 8.5.2 neuro controller,
    see :func:`torchdnn.experiments.robot.neuro_control_loop`).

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
        (q, dq), (dq2, ddq) = _split(inputs["x"], self.n), _split(inputs["dx"], self.n)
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


def default_centres(N: int, k: int, half_width: float = 1.5) -> Tensor:
    """``N`` RBF centres (N, k) spread over ``[-half_width, half_width]^k`` by the first N
    points of the (unscrambled) Sobol sequence: deterministic, no grid (N = 10 nodes cannot
    grid a 4-dimensional input)."""
    if not (isinstance(N, int) and N >= 1):
        raise ValueError(f"N: expected an int >= 1 nodes, got {N!r}")
    pts = torch.quasirandom.SobolEngine(k, scramble=False).draw(N + 1, dtype=torch.float64)[1:]
    return (2 * pts - 1) * half_width


def book_observer_matrices() -> tuple[Tensor, Tensor, Tensor]:
    """The printed 8.5.3 ``P``, ``Q`` (4, 4) and the observer matrix ``A`` (8.18) they
    belong to (numbered decision 4 of the module docstring).

    The print is garbled; read row by row (the stray ``45 0`` after Kd is Q's first row)
    ``P = [[5 I, -0.5 I], [-5 I, I]]``, ``Q = [[45 I, 0], [-45 I, 5.5 I]]``. This reading
    is confirmed by the numbers: ``A^T P + P A = -Q`` holds exactly for
    ``A = [[-K1, I], [-K2, 0]]`` with ``K1 = K2 = 10`` I (:data:`BOOK_PQ_K`, the gains
    the book never states), and ``|Q|`` by the book's definition (the largest real part
    of an eigenvalue) is 45, the ``a2 = |Q| = 45`` of 8.65. Neither P nor Q is symmetric
    and the symmetric parts are indefinite (eigenvalues of (P + P^T)/2: -0.40, 6.40), so
    ``z^T P z`` is not a Lyapunov function; only the coupling block is used (8.50)."""
    P = torch.tensor(BOOK_P, dtype=torch.float64)
    Q = torch.tensor(BOOK_Q, dtype=torch.float64)
    k, eye = BOOK_PQ_K, torch.eye(2, dtype=torch.float64)
    A = torch.cat([torch.cat([-k * eye, eye], 1), torch.cat([-k * eye, 0 * eye], 1)], 0)
    return P, Q, A


def remark87_dead_zone(*, b: float, Kd, a: float = 0.0, R1=None, eps: float = 0.0,
                       C_H: float = 0.0) -> float:
    """Radius ``mu`` of the dead zone of Remark 8.7: learning runs while ``|y|_R1 > mu``,
    ``y = x - x_d`` measured (the observer's ``x_hat`` in place of the unmeasured x),

        mu^2 = a + b^2 / (4 lambda_min(Kd)) + 4 eps^2 lambda_max(R1) C_H.

    Our reading of the garbled remark (numbered decision 3): in 8.62-8.63,
    ``V3' <= a - (1 - d) 2 d_t |x~2| (lambda_min(Kd) |x~2| - b) - y^T R1 y``; the middle
    term is at most ``b^2 / (4 lambda_min(Kd))`` (per unit of ``(1 - d) 2``), so
    ``V3' < 0`` once ``|y|_R1^2`` exceeds ``a`` plus that maximum; replacing the true y
    by the measured one costs the observer error of Theorem 8.1, ``|x~| <= 2 eps^2 C_H``,
    the last term. ``a``, ``b`` (8.52) bound the residual (``b``: N m, the bound of the
    compensation residual ``|p~ + W* nu|``; ``a``: its constant part), ``Kd`` (n, n) SPD
    (N m s/rad), ``R1`` (2n, 2n) SPD (default I), ``eps`` the observer's, ``C_H`` the
    bound of Theorem 8.1 (0: measured velocity)."""
    if not (math.isfinite(b) and b >= 0):
        raise ValueError(f"b: expected a residual bound >= 0 (N m), got {b}")
    for name, v in (("a", a), ("eps", eps), ("C_H", C_H)):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name}: expected >= 0, got {v}")
    K = torch.as_tensor(Kd, dtype=torch.float64)
    n = K.shape[0] if K.dim() else 1
    lam_kd = float(torch.linalg.eigvalsh(_gain("Kd", Kd, n)).min())
    lam_r = 1.0 if R1 is None else float(torch.linalg.eigvalsh(_gain("R1", R1, 2 * n)).max())
    return math.sqrt(a + b**2 / (4 * lam_kd) + 4 * eps**2 * lam_r * C_H)


W_TAYLOR = ("none", "printed", "derived")


class RBFCompensator(JointTracking):
    """RBF compensator ``tau_c = W Phi(V z)`` of friction and gravity (book 8.25) with the
    dead-zone learning laws 8.30 (velocity measured) or 8.50 (velocity from the high-gain
    observer); see the module docstring for the derivation.

    ``N`` >= 1 Gaussian nodes ``Phi_i(zeta) = exp(-|zeta - c_i|^2 / sigma^2)``, centres
    ``centres`` (N, k) (default :func:`default_centres`, k = 2n), ``width`` sigma > 0.
    ``z``: ``rbf_input="state"`` -> ``(x1, v2)`` (the arguments of P(q, q'), book 8.25 and
    8.5.3 ``W Phi(V x)``) or ``"error"`` -> ``s`` (as printed in 8.42). Initial weights
    ``W0`` (n, N) and ``V0`` (k, 2n): scalars fill W and give ``V0 I`` (book: W(0) = V(0) =
    0.7; a full matrix of 0.7 would make every entry of ``V z`` equal, so V0 is read as
    ``0.7 I``). Gains ``Kw``, ``Kv`` > 0 (scalars, 1/s per unit).

    Dead zone (Theorem 8.2, Remark 8.7, on the available error ``s``): ``d_t = 1`` if
    ``|s|_R > dead_zone`` else 0 (``R`` (2n, 2n) SPD weight, default I; ``dead_zone >= 0``
    in the units of s, a fixed band or :func:`remark87_dead_zone` of the bounds): inside
    the band learning stops (the weights are frozen).

    Printed terms of 8.30 (module docstring, decisions 1-2): ``w_taylor`` in
    :data:`W_TAYLOR` (``"printed"``: ``W' = -d Kw xi (Phi + D_sigma V z)^T``,
    ``"derived"``: ``... (Phi - D_sigma V z)^T``, ``"none"``: ``... Phi^T``); ``l >= 0``
    with ``Lambda3`` (scalar x I or (k, k) SPD): ``V' += d l Kv Lambda3 (V z) z^T``.

    ``velocity_free=True`` (8.50): uses ``psi`` instead of ``x~2`` and needs the input
    ``e_obs = x1 - x1_hat`` (the observer's ``e``), the known inertia ``inertia(q)`` (B, n,
    n) (Remark 8.6), the observer's ``eps``, ``K1``, ``K2`` (for P21 of 8.49 with ``Q``)
    and ``d`` in (0, 1) (8.55); or ``P`` (2n, 2n), a given solution of 8.49 (e.g.
    :data:`BOOK_P`), whose symmetric part's lower-left block is used.

    States ``W`` (n, N), ``V`` (k, 2n). Outputs ``tau_c`` (n,), ``d`` (dead-zone factor,
    (B,)), ``Phi`` (N,).
    """

    output_names = ("tau_c", "d", "Phi")

    def __init__(self, n: int = 2, *, N: int = 10, centres=None, width: float = 1.5,
                 W0=0.7, V0=0.7, Kw: float = 20.0, Kv: float = 1.0, dead_zone: float = 0.0,
                 R=None, rbf_input: str = "state", velocity_free: bool = False,
                 inertia: Callable[[Tensor], Tensor] | None = None, eps: float | None = None,
                 K1=2.0, K2=1.0, Q=1.0, P=None, d: float = 0.5, w_taylor: str = "none",
                 l: float = 0.0, Lambda3=1.0):
        super().__init__(n)
        if not (isinstance(N, int) and N >= 1):
            raise ValueError(f"N: expected an int >= 1 RBF nodes, got {N!r}")
        k = 2 * n
        c = default_centres(N, k) if centres is None else torch.as_tensor(centres,
                                                                          dtype=torch.float64)
        if c.shape != (N, k):
            raise ValueError(f"centres: expected shape ({N}, {k}), got {tuple(c.shape)}")
        if not (math.isfinite(width) and width > 0):
            raise ValueError(f"width: expected sigma > 0, got {width}")
        for name, g in (("Kw", Kw), ("Kv", Kv)):
            if not (math.isfinite(g) and g > 0):
                raise ValueError(f"{name}: expected a gain > 0, got {g}")
        if not dead_zone >= 0:
            raise ValueError(f"dead_zone: expected >= 0, got {dead_zone}")
        if rbf_input not in ("state", "error"):
            raise ValueError(f"rbf_input: expected 'state' or 'error', got {rbf_input!r}")
        if w_taylor not in W_TAYLOR:
            raise ValueError(f"w_taylor: expected one of {W_TAYLOR}, got {w_taylor!r}")
        if not (math.isfinite(l) and l >= 0):
            raise ValueError(f"l: expected >= 0 (robustness term of 8.30), got {l}")
        self.w_taylor, self.l = w_taylor, float(l)
        self.register_buffer("Lambda3", _gain("Lambda3", Lambda3, k))
        self.N, self.k, self.width = N, k, float(width)
        self.Kw, self.Kv, self.dead_zone = float(Kw), float(Kv), float(dead_zone)
        self.rbf_input, self.velocity_free = rbf_input, bool(velocity_free)
        self.register_buffer("centres", c)
        self.register_buffer("R", _gain("R", 1.0 if R is None else R, k))
        self.register_buffer("W0", self._init_weight("W0", W0, (n, N), fill=True))
        self.register_buffer("V0", self._init_weight("V0", V0, (k, 2 * n), fill=False))
        self.state_shapes = {"W": (n, N), "V": (k, 2 * n)}
        names = ["x", "v", "x_ref"]
        if self.velocity_free:
            if inertia is None or eps is None:
                raise ValueError("velocity_free: needs the known inertia(q) (Remark 8.6) and "
                                 "the observer's eps")
            if not (math.isfinite(eps) and eps > 0):
                raise ValueError(f"eps: expected > 0, got {eps}")
            if not 0 < d < 1:
                raise ValueError(f"d: expected 0 < d < 1 (book 8.55), got {d}")
            A = torch.zeros(k, k, dtype=torch.float64)
            A[:n, :n], A[:n, n:] = -as_matrix("K1", K1, n), torch.eye(n, dtype=torch.float64)
            A[n:, :n] = -as_matrix("K2", K2, n)
            if bool((torch.linalg.eigvals(A).real >= 0).any()):
                raise ValueError("K1, K2: [[-K1, I], [-K2, 0]] must be Hurwitz")
            if P is None:
                P = solve_lyapunov(A, _gain("Q", Q, k))
            else:
                P = torch.as_tensor(P, dtype=torch.float64)
                if P.shape != (k, k):
                    raise ValueError(f"P: expected shape ({k}, {k}), got {tuple(P.shape)}")
                P = (P + P.T) / 2  # d(z^T P z)/dt = z^T (P + P^T) z'
            self.register_buffer("P21", P[n:, :n].clone())
            self.inertia, self.eps, self.d = inertia, float(eps), float(d)
            names.append("e_obs")
        self.input_names = tuple(names)

    @staticmethod
    def _init_weight(name: str, value, shape: tuple[int, int], *, fill: bool) -> Tensor:
        v = torch.as_tensor(value, dtype=torch.float64)
        if v.dim() == 0:
            if fill:
                return torch.full(shape, float(v), dtype=torch.float64)
            return float(v) * torch.eye(*shape, dtype=torch.float64)
        if v.shape != shape:
            raise ValueError(f"{name}: expected a scalar or shape {shape}, got {tuple(v.shape)}")
        return v.clone()

    def initial_state(self, batch, dtype, device) -> StateDict:
        return {k: getattr(self, f"{k}0").to(dtype=dtype, device=device)
                .expand(batch, *getattr(self, f"{k}0").shape).clone() for k in ("W", "V")}

    # ------------------------------------------------------------------ pieces
    def rbf_argument(self, inputs: Signals, s: Tensor) -> Tensor:
        """``z`` (B, 2n): ``(x1, v2)`` or the tracking error ``s``."""
        if self.rbf_input == "error":
            return s
        return torch.cat([inputs["x"][..., :self.n], inputs["v"][..., self.n:]], -1)

    def basis(self, zeta: Tensor) -> tuple[Tensor, Tensor]:
        """``Phi(zeta)`` (B, N) and ``D_sigma = dPhi/dzeta`` (B, N, k)."""
        diff = zeta.unsqueeze(-2) - self.centres.to(zeta.dtype)
        Phi = torch.exp(-(diff**2).sum(-1) / self.width**2)
        return Phi, -2.0 / self.width**2 * diff * Phi.unsqueeze(-1)

    def dead_zone_factor(self, s: Tensor) -> Tensor:
        """``d_t`` (B,): 1 outside the band ``|s|_R <= dead_zone``, else 0 (Remark 8.7)."""
        norm = (s @ self.R.to(s.dtype) * s).sum(-1).clamp_min(0).sqrt()
        return (norm > self.dead_zone).to(s.dtype)

    def learning_signal(self, inputs: Signals, s: Tensor) -> Tensor:
        """``x~2`` (8.30) or ``psi`` (8.50), (B, n)."""
        xi = s[..., self.n:]
        if not self.velocity_free:
            return xi
        q = inputs["x"][..., :self.n]
        Minv = torch.linalg.inv(self.inertia(q))
        corr = inputs["e_obs"] @ self.P21.to(s.dtype).T  # P21 (x1 - x1_hat)
        gain = 2 * self.d * self.eps / (1 - self.d)
        return xi + gain * (Minv @ corr.unsqueeze(-1)).squeeze(-1)

    # ------------------------------------------------------------------ Component
    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        s = self.tracking_error(inputs)
        zeta = (state["V"] @ self.rbf_argument(inputs, s).unsqueeze(-1)).squeeze(-1)
        Phi, _ = self.basis(zeta)
        tau = (state["W"] @ Phi.unsqueeze(-1)).squeeze(-1)
        return {"tau_c": tau, "d": self.dead_zone_factor(s), "Phi": Phi}

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        s = self.tracking_error(inputs)
        z = self.rbf_argument(inputs, s)
        W, V = state["W"], state["V"]
        Phi, Dsig = self.basis((V @ z.unsqueeze(-1)).squeeze(-1))
        dz = self.dead_zone_factor(s)
        xi = self.learning_signal(inputs, s) * dz.unsqueeze(-1)
        Vz = (V @ z.unsqueeze(-1)).squeeze(-1)
        if self.w_taylor != "none":  # D_sigma V z term of the printed 8.30 (decision 1)
            sign = 1.0 if self.w_taylor == "printed" else -1.0
            Phi = Phi + sign * (Dsig @ Vz.unsqueeze(-1)).squeeze(-1)
        dW = -self.Kw * xi.unsqueeze(-1) * Phi.unsqueeze(-2)
        back = (Dsig.transpose(-1, -2) @ (W.transpose(-1, -2) @ xi.unsqueeze(-1)))  # (B,k,1)
        dV = -self.Kv * back * z.unsqueeze(-2)
        if self.l > 0:  # robustness term +2 d l Kv s s^T V Lambda3 (decision 2)
            grow = (Vz @ self.Lambda3.to(Vz.dtype).T) * (self.l * self.Kv * dz).unsqueeze(-1)
            dV = dV + grow.unsqueeze(-1) * z.unsqueeze(-2)
        return {"W": dW, "V": dV}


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


__all__ = ["JointReference", "SampleSelect", "PDController", "ComputedTorque",
           "RBFCompensator", "JointTracking", "CompositeVariable", "InertiaMap",
           "default_centres", "observer_gain_polynomial", "observer_eps_bound",
           "book_observer_matrices", "remark87_dead_zone", "W_TAYLOR",
           "KP_BOOK", "KD_BOOK", "BOOK_865", "BOOK_P", "BOOK_Q", "BOOK_PQ_K"]
