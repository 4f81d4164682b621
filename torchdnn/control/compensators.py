"""Compensators ``u2`` of the unmodelled dynamics ``d`` in ``D*' = A D* + u2 + d`` (book 6.10).

All act in state space (n,), with ``D* = x - x*``; :class:`~torchdnn.control.linearization.
CompensatedInput` maps ``u2`` to the plant input through ``G^+``.

1. :class:`ExactCompensator` (6.11), plant derivative measured (:class:`PlantDrift`);
2. :class:`SlidingModeCompensator` (6.13-6.16), optional boundary layer;
3. :class:`DerivativeEstimateCompensator` (6.17-6.18), finite difference over ``tau``;
4. :class:`LocalOptimalCompensator` (6.21-6.28, appendix C), P from the algebraic Riccati
   equation or :class:`DifferentialRiccati` (6.75); optional input constraints
   ``A0 (u1 + u2) <= B0`` solved by projected gradient (:mod:`torchdnn.control.qp`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.control.qp import (
    check_constraint_rows,
    constraint_violation,
    lipschitz_step,
    one_sweep_exact,
    project_polyhedron,
    solve_local_optimal_qp,
)
from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.linalg import solve_lyapunov, solve_riccati
from torchdnn.linalg.matrices import as_matrix
from torchdnn.plants.base import Plant
from torchdnn.sim.component import Component, Signals, StateDict


class PlantDrift(Component):
    """Derivative sensor: ``dx = f(t, x, 0)``, the measured plant derivative ``x'`` minus
    the known input action (for plants ``x' = f(t, x) + B u``). Input ``x``, output ``dx``.

    Measuring the drift instead of ``x'`` itself avoids an algebraic loop through ``u``; the
    input terms of plant and identifier cancel in ``x' - x_hat'`` when they coincide.
    """

    input_names = ("x",)
    output_names = ("dx",)

    def __init__(self, plant: Plant):
        super().__init__()
        self.plant = plant

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        x = inputs["x"]
        u = torch.zeros(x.shape[0], self.plant.m, dtype=x.dtype, device=x.device)
        return {"dx": self.plant.equations(t, x, u)}


def _tracking_error(inputs: Signals) -> Tensor:
    return inputs["x"] - inputs["x_ref"]


class ExactCompensator(Component):
    """Exact compensation (book 6.11): ``u2 = -d = A (x - x_hat) - (x' - x_hat')``.

    Inputs ``x``, ``x_hat``, ``dx`` (plant drift, :class:`PlantDrift`), ``W1`` (``W2``).
    ``x' - x_hat'`` is evaluated at zero input on both sides (``dx`` and the identifier's
    vector field with ``u = 0``), which equals its value at the applied input when the
    identifier's input term equals the plant's (ch. 7 identifier ``... + u`` with the true
    B). Then ``D*' = A D*`` exactly (6.12). Output ``u2`` (n,) and ``d_hat = -u2``.
    """

    output_names = ("u2", "d_hat")

    def __init__(self, identifier: DNNIdentifier):
        super().__init__()
        self.identifier = identifier
        names = ["x", "x_hat", "dx", "W1"] + (["W2"] if identifier.input_mode == "phi" else [])
        self.input_names = tuple(names)

    def has_default_input(self, name: str) -> bool:
        return name in ("W1", "W2")

    def default_input(self, name, batch, dtype, device) -> Tensor:
        return getattr(self.identifier, name).detach().to(dtype=dtype, device=device)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        ident = self.identifier
        x, x_hat = inputs["x"], inputs["x_hat"]
        u0 = torch.zeros(x.shape[0], max(ident.m, 1), dtype=x.dtype, device=x.device)
        u0 = u0[:, : ident.m] if ident.m else None  # type: ignore[assignment]  # m = 0: no input
        dx_hat = ident.vector_field(x_hat, u0, x, inputs["W1"], inputs.get("W2"))
        A = ident.A.to(x.dtype)
        u2 = (x - x_hat) @ A.T - (inputs["dx"] - dx_hat)
        return {"u2": u2, "d_hat": -u2}


class SlidingModeCompensator(Component):
    """Sliding-mode compensation (book 6.13-6.16): ``u2 = -k P^{-1} sign(D*)``,
    ``A^T P + P A = -I`` (6.14), ``k > lambda_max(P) dbar`` for ``|d| <= dbar``.

    ``boundary > 0`` replaces ``sign(D)`` by ``sat(D / boundary)`` (boundary layer, removes
    the chattering at the price of an O(boundary) error). Inputs ``x``, ``x_ref``; output
    ``u2`` (n,).
    """

    P: Tensor
    P_inv: Tensor

    input_names = ("x", "x_ref")
    output_names = ("u2",)

    def __init__(self, A, k: float, *, boundary: float = 0.0, n: int | None = None):
        super().__init__()
        A_ = torch.as_tensor(A, dtype=torch.float64)
        n = n if n is not None else (A_.shape[-1] if A_.dim() else 1)
        A_ = as_matrix("A", A_, n)
        if not k > 0:
            raise ValueError(f"k: expected > 0, got {k}")
        if boundary < 0:
            raise ValueError(f"boundary: expected >= 0, got {boundary}")
        P = solve_lyapunov(A_, torch.eye(n, dtype=torch.float64))
        self.register_buffer("P", P)
        self.register_buffer("P_inv", torch.linalg.inv(P))
        self.k, self.boundary = float(k), float(boundary)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        D = _tracking_error(inputs)
        s = torch.sign(D) if self.boundary == 0 else (D / self.boundary).clamp(-1.0, 1.0)
        return {"u2": -self.k * s @ self.P_inv.to(D.dtype).T}


class DerivativeEstimateCompensator(Component):
    """Exact compensation with an estimated derivative (book 6.17-6.18).

    ``u2 = A e - (e_t - e_{t-tau}) / tau`` with ``e = x - x_hat``: the identifier's
    derivative is differenced like the plant's (rather than evaluated exactly as printed)
    so both contain the same, applied input and the input terms cancel. ``x`` and
    ``x_hat`` must be wired to state signals (they are read through the history buffer;
    needs a fixed-step method). Output ``u2`` (n,), ``d_hat = -u2``.
    """

    A: Tensor

    input_names = ("x", "x_hat")
    output_names = ("u2", "d_hat")

    def __init__(self, A, tau: float, *, n: int | None = None):
        super().__init__()
        A_ = torch.as_tensor(A, dtype=torch.float64)
        n = n if n is not None else (A_.shape[-1] if A_.dim() else 1)
        self.register_buffer("A", as_matrix("A", A_, n))
        if not tau > 0:
            raise ValueError(f"tau: expected > 0 s, got {tau}")
        self.tau = float(tau)
        self.delays = {"x": self.tau, "x_hat": self.tau}

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        e = inputs["x"] - inputs["x_hat"]
        e_old = inputs.delayed("x", self.tau) - inputs.delayed("x_hat", self.tau)
        u2 = e @ self.A.to(e.dtype).T - (e - e_old) / self.tau
        return {"u2": u2, "d_hat": -u2}


class LocalOptimalCompensator(Component):
    """Locally optimal compensation (book 6.21-6.28, appendix C).

    Minimises ``Psi(u) = 2 g D*^T P u + u^T R u`` with ``D* = x - x*``: unconstrained
    ``u2 = -g R^{-1} P D*``. The book prints ``u2 = -2 R^{-1} P D*`` (6.28) although the
    minimiser of its own ``Psi`` (``g = 1``) is ``-R^{-1} P D*``; the default ``gain = 1``
    uses the true minimiser, ``gain = 2`` reproduces the printed law.

    ``P``: given (n, n), else solved from ``A^T P + P A + P Lambda P + Q = 0`` (6.25);
    or wire the input ``P`` to a :class:`DifferentialRiccati` state (6.75).
    Constraints ``A0 (u1 + u2) <= B0`` (``A0`` (k, n), ``B0`` (k,)), with ``u1`` the
    state-space linearisation ``v1`` wired to input ``u1``, are solved by the
    projected-gradient QP of :func:`torchdnn.control.qp.solve_local_optimal_qp`, started
    at the projection of the unconstrained ``u2``: ``u2`` is a function of the inputs only
    (no warm start carried between evaluations). With ``R = r I``,
    ``Psi = r |u - u_free|^2 + const``, so the minimiser is that projection itself and no
    iteration is needed (a projected-gradient step of ``1 / (2 r)`` returns it). Otherwise
    exactly ``qp_iters`` iterations run. When the rows of ``A0`` are pairwise orthogonal
    or parallel (a box, :func:`~torchdnn.control.qp.one_sweep_exact`) each projection is
    one exact Dykstra sweep and the whole solve is a fixed sequence of operations (the
    step traces); other polyhedra iterate each projection to its tolerance (eager).
    Outputs ``u2`` (n,), ``violation`` (max of ``A0 (u1 + u2) - B0``, 0 unconstrained) and
    ``qp_converged`` (1 when the last iteration changed ``u2`` by at most ``qp_tol``
    (1 + max |u2|), else 0: ``u2`` is then feasible but not optimal). ``step_decay``
    defaults to 0, a constant step ``1 / (2 lambda_max(R))``: for this strongly convex QP
    projected gradient converges linearly with it, while the book's diminishing steps
    (6.79, e.g. ``step_decay=0.5``) need thousands of iterations for a general ``R``.
    """

    P: Tensor
    R: Tensor
    R_inv: Tensor
    A0: Tensor
    B0: Tensor

    output_names = ("u2", "violation", "qp_converged")

    def __init__(self, *, R, P=None, A=None, Lambda=None, Q=None, gain: float = 1.0,
                 A0=None, B0=None, n: int | None = None, qp_iters: int = 200,
                 qp_tol: float = 1e-10, step_decay: float = 0.0):
        super().__init__()
        if P is None and A is None:
            raise ValueError("P or (A, Lambda, Q) must be given; or wire the input P")
        ref = P if P is not None else A
        ref_t = torch.as_tensor(ref, dtype=torch.float64)
        n = n if n is not None else ref_t.shape[-1]
        if P is None:
            P_ = solve_riccati(as_matrix("A", A, n), as_matrix("Lambda", Lambda, n),
                               as_matrix("Q", Q, n))
        else:
            P_ = as_matrix("P", P, n)
        self.register_buffer("P", P_)
        R_ = as_matrix("R", R, n)
        if bool((torch.linalg.eigvalsh(0.5 * (R_ + R_.T)) <= 0).any()):
            raise ValueError("R: expected symmetric positive definite")
        self.register_buffer("R", R_)
        self.register_buffer("R_inv", torch.linalg.inv(R_))
        self.gain = float(gain)
        self.constrained = A0 is not None
        names = ["x", "x_ref", "P"]
        if self.constrained:
            A0_ = torch.as_tensor(A0, dtype=torch.float64)
            B0_ = torch.as_tensor(B0, dtype=torch.float64)
            if A0_.dim() != 2 or A0_.shape[1] != n or B0_.shape != (A0_.shape[0],):
                raise ValueError(f"A0, B0: expected (k, {n}) and (k,), got "
                                 f"{tuple(A0_.shape)} and {tuple(B0_.shape)}")
            check_constraint_rows(A0_)
            self.register_buffer("A0", A0_)
            self.register_buffer("B0", B0_)
            names.append("u1")
            # fixed work per evaluation (see the class docstring)
            self.sweeps = 1 if one_sweep_exact(A0_) else None
            Rs = 0.5 * (R_ + R_.T)
            self.isotropic = bool((Rs == Rs[0, 0] * torch.eye(n, dtype=Rs.dtype)).all())
            self.tau0 = lipschitz_step(R_)
        self.input_names = tuple(names)
        self.qp_iters, self.qp_tol, self.step_decay = int(qp_iters), float(qp_tol), step_decay

    def has_default_input(self, name: str) -> bool:
        return name == "P"

    def default_input(self, name, batch, dtype, device) -> Tensor:
        return self.P.to(dtype=dtype, device=device)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        D = _tracking_error(inputs)
        P = inputs["P"].to(D.dtype)
        PD = (P @ D.unsqueeze(-1)).squeeze(-1) if P.dim() == 3 else D @ P.T
        q = self.gain * PD  # Psi(u) = 2 q^T u + u^T R u
        u_free = -q @ self.R_inv.to(D.dtype).T
        if not self.constrained:
            zeros = torch.zeros(D.shape[0], dtype=D.dtype, device=D.device)
            return {"u2": u_free, "violation": zeros, "qp_converged": zeros + 1}
        A0, B0 = self.A0.to(D.dtype), self.B0.to(D.dtype)
        u1 = inputs["u1"]
        b = B0 - u1 @ A0.T  # A0 u2 <= B0 - A0 u1
        if self.isotropic:  # the projection of u_free is the minimiser
            u2 = project_polyhedron(u_free, A0, b, sweeps=self.sweeps)
            converged = torch.ones(D.shape[0], dtype=D.dtype, device=D.device)
        else:  # started at the projection of u_free
            u2, info = solve_local_optimal_qp(
                q, self.R.to(D.dtype), A0, b, u0=u_free, max_iter=self.qp_iters, tol=self.qp_tol,
                tau0=self.tau0, step_decay=self.step_decay, early_stop=False,
                sweeps=self.sweeps)
            converged = info["converged"].to(D).expand(D.shape[0])
        return {"u2": u2, "violation": constraint_violation(u2, A0, b),
                "qp_converged": converged}
