"""PD + RBF compensation of the two-link arm (book 8.5.3, 8.30-8.65): the RBF network's
learning law with the observer's error (Remark 8.7 dead zone), and the book's observer
matrices (see :mod:`torchdnn.studies.robot.controllers`)."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from torchdnn.linalg import solve_lyapunov
from torchdnn.linalg.matrices import as_matrix, batched_matvec, cast, spd_matrix
from torchdnn.sim.component import Signals, StateDict
from torchdnn.studies.robot.joint_tracking import JointTracking

#: book 8.5.3 "P and Q are selected as" (4 x 4, n = 2), read row by row from the garbled
#: print; see :func:`book_observer_matrices`
BOOK_P = ((5.0, 0.0, -0.5, 0.0), (0.0, 5.0, 0.0, -0.5), (-5.0, 0.0, 1.0, 0.0),
          (0.0, -5.0, 0.0, 1.0))
BOOK_Q = ((45.0, 0.0, 0.0, 0.0), (0.0, 45.0, 0.0, 0.0), (-45.0, 0.0, 5.5, 0.0),
          (0.0, -45.0, 0.0, 5.5))
#: the observer gains K1 = K2 for which the printed P, Q solve 8.49 exactly
BOOK_PQ_K = 10.0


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
    lam_kd = float(torch.linalg.eigvalsh(spd_matrix("Kd", Kd, n)).min())
    lam_r = 1.0 if R1 is None else float(torch.linalg.eigvalsh(spd_matrix("R1", R1, 2 * n)).max())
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
    n) (Remark 8.6; or its inverse ``inverse_inertia(q)``, default
    ``torch.linalg.inv`` of it), the observer's ``eps``, ``K1``, ``K2`` (for P21 of 8.49 with ``Q``)
    and ``d`` in (0, 1) (8.55); or ``P`` (2n, 2n), a given solution of 8.49 (e.g.
    :data:`BOOK_P`), whose symmetric part's lower-left block is used.

    States ``W`` (n, N), ``V`` (k, 2n). Outputs ``tau_c`` (n,), ``d`` (dead-zone factor,
    (B,)), ``Phi`` (N,).
    """

    Lambda3: Tensor
    centres: Tensor
    R: Tensor
    W0: Tensor
    V0: Tensor
    P21: Tensor

    output_names = ("tau_c", "d", "Phi")

    def __init__(self, n: int = 2, *, N: int = 10, centres=None, width: float = 1.5,
                 W0=0.7, V0=0.7, Kw: float = 20.0, Kv: float = 1.0, dead_zone: float = 0.0,
                 R=None, rbf_input: str = "state", velocity_free: bool = False,
                 inertia: Callable[[Tensor], Tensor] | None = None,
                 inverse_inertia: Callable[[Tensor], Tensor] | None = None,
                 eps: float | None = None,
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
        self.register_buffer("Lambda3", spd_matrix("Lambda3", Lambda3, k))
        self.N, self.k, self.width = N, k, float(width)
        self.Kw, self.Kv, self.dead_zone = float(Kw), float(Kv), float(dead_zone)
        self.rbf_input, self.velocity_free = rbf_input, bool(velocity_free)
        self.register_buffer("centres", c)
        self.register_buffer("R", spd_matrix("R", 1.0 if R is None else R, k))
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
                P = solve_lyapunov(A, spd_matrix("Q", Q, k))
            else:
                P = torch.as_tensor(P, dtype=torch.float64)
                if P.shape != (k, k):
                    raise ValueError(f"P: expected shape ({k}, {k}), got {tuple(P.shape)}")
                P = (P + P.T) / 2  # d(z^T P z)/dt = z^T (P + P^T) z'
            self.register_buffer("P21", P[n:, :n].clone())
            self.inertia, self.eps, self.d = inertia, float(eps), float(d)
            self.inverse_inertia = inverse_inertia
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
        return self.joint_state(inputs)

    def basis(self, zeta: Tensor) -> tuple[Tensor, Tensor]:
        """``Phi(zeta)`` (B, N) and ``D_sigma = dPhi/dzeta`` (B, N, k)."""
        diff = zeta.unsqueeze(-2) - cast(self.centres, zeta)
        Phi = torch.exp((diff**2).sum(-1) / -self.width**2)
        return Phi, -2.0 / self.width**2 * diff * Phi.unsqueeze(-1)

    def dead_zone_factor(self, s: Tensor) -> Tensor:
        """``d_t`` (B,): 1 outside the band ``|s|_R <= dead_zone``, else 0 (Remark 8.7)."""
        norm = (s @ cast(self.R, s) * s).sum(-1).clamp_min(0).sqrt()
        return (norm > self.dead_zone).to(s.dtype)

    def learning_signal(self, inputs: Signals, s: Tensor) -> Tensor:
        """``x~2`` (8.30) or ``psi`` (8.50), (B, n)."""
        xi = s[..., self.n:]
        if not self.velocity_free:
            return xi
        q = inputs["x"][..., :self.n]
        Minv = torch.linalg.inv(self.inertia(q)) if self.inverse_inertia is None \
            else self.inverse_inertia(q)
        corr = inputs["e_obs"] @ cast(self.P21, s).T  # P21 (x1 - x1_hat)
        gain = 2 * self.d * self.eps / (1 - self.d)
        return xi + gain * batched_matvec(Minv, corr)

    # ------------------------------------------------------------------ Component
    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        s = self.tracking_error(inputs)
        Phi, _ = self.basis(batched_matvec(state["V"], self.rbf_argument(inputs, s)))
        tau = batched_matvec(state["W"], Phi)
        return {"tau_c": tau, "d": self.dead_zone_factor(s), "Phi": Phi}

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        s = self.tracking_error(inputs)
        z = self.rbf_argument(inputs, s)
        W, V = state["W"], state["V"]
        Phi, Dsig = self.basis(batched_matvec(V, z))
        dz = self.dead_zone_factor(s)
        xi = self.learning_signal(inputs, s) * dz.unsqueeze(-1)
        # V z again (merged in a traced step): the autograd Jacobian of the step check
        # (arm_step_factor) then sums its two paths as before, to the last bit
        Vz = batched_matvec(V, z)
        if self.w_taylor != "none":  # D_sigma V z term of the printed 8.30 (decision 1)
            sign = 1.0 if self.w_taylor == "printed" else -1.0
            Phi = Phi + sign * batched_matvec(Dsig, Vz)
        dW = -self.Kw * xi.unsqueeze(-1) * Phi.unsqueeze(-2)
        back = torch.bmm(Dsig.mT, torch.bmm(W.mT, xi.unsqueeze(-1)))  # (B, k, 1)
        dV = -self.Kv * back * z.unsqueeze(-2)
        if self.l > 0:  # robustness term +2 d l Kv s s^T V Lambda3 (decision 2)
            grow = (Vz @ cast(self.Lambda3, Vz).T) * (self.l * self.Kv * dz).unsqueeze(-1)
            dV = dV + grow.unsqueeze(-1) * z.unsqueeze(-2)
        return {"W": dW, "V": dV}
