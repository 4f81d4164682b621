r"""Observer-based neuro tracking (book 6.2.5, 6.69-6.82; ch. 7 Fig. 7.13).

Only ``y = C x`` is measured; a :class:`~torchdnn.observers.DNNObserver`
``x_hat' = A x_hat + W1 sigma(x_hat) + G u + L1 (y - y_hat) + ...`` (``G = W2 diag(phi)``
or a known ``B``) supplies the state. With the reference model ``x_m' = f_m(x_m, t)``
(6.69) and ``Delta_m = x_hat - x_m`` (6.73, the error the controller can compute):

* direct linearisation (6.9 with ``x_hat``): ``G u1 = f_m(x_m, t) - A x_m - W1 sigma(x_hat)``,
  ``u1 = G^+ (...)``; then ``Delta_m' = A Delta_m + G u2 + (observer correction) + ...``;
  for an observer with the measured-output term ``+ Ly y`` (the chain form of
  :mod:`torchdnn.observers.chain`, ours) ``Ly y`` is subtracted too (``y`` is measured),
  which keeps ``Delta_m' = A Delta_m + G u2 + ...``; ``sigma`` acts on ``V1 x_hat`` for a
  multilayer observer (its fixed ``V1``). A tracking-error matrix ``A_c`` other than the
  observer's ``A`` (ours; e.g. the chain-form ``A`` is too fast and non-normal for the
  control Riccati equation 6.75) adds ``(A_c - A) x_hat`` to ``G u1 + A x_m`` ... i.e.
  ``G u1 = f_m - A_c x_m - (A - A_c) x_hat - W1 sigma - Ly y``, so that
  ``Delta_m' = A_c Delta_m + G u2 + ...`` (exact when ``G`` is invertible);
* locally optimal ``u2`` (6.74-6.76): minimise ``Psi_t(u) = 2 (G u)^T P_c Delta_m + u^T Rc u``,
  unconstrained ``u2 = -Rc^{-1} G^T P_c(t) Delta_m`` (6.81), or, with input constraints
  ``A0 (u1 + u2) <= B0``, the gradient scheme 6.77-6.79
  ``u_k = Pi[u_{k-1} - tau_k dPsi/du]``, ``dPsi/du = 2 G^T P_c Delta_m + 2 Rc u`` (6.78),
  ``tau_k = tau0 / (1 + k)`` (``sum tau_k = inf``, ``tau_k -> 0``: 6.79), ``u_0 = 0``;
* ``P_c(t)`` from the differential Riccati equation 6.75 whose coefficients are built
  from the *current* weights (:class:`WeightRiccatiTerms`):
  ``-P_c' = A^T P_c + P_c A + P_c R_t P_c + Q_t``,
  ``R_t = W1 Lam^-1 W1^T + Lam^-1 + G G^T``, ``Q_t = 2 Lam_sigma + Q``,
  started at the algebraic solution for ``R_0, Q_0`` (``riccati="differential"``), or
  frozen at that algebraic solution (``riccati="algebraic"``).

The book prints ``W2 W2^T`` in ``R_t``; for the known-input observer ``W2 diag(phi) = B``
this is ``B B^T``, for ``input_mode="phi"`` we use ``W2 W2^T`` (``|phi| <= 1`` makes it an
upper bound of ``G G^T``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.control.differential_riccati import DifferentialRiccati
from torchdnn.control.linearization import regularized_pinv
from torchdnn.control.qp import box_constraints, lipschitz_step, solve_local_optimal_qp
from torchdnn.linalg.matrices import as_matrix, matvec
from torchdnn.observers.dnn_observer import DNNObserver
from torchdnn.observers.law import activation_slope
from torchdnn.sim.component import Component, Signals, StateDict


def _batched(M: Tensor, batch: int) -> Tensor:
    return M.expand(batch, *M.shape[-2:]) if M.dim() == 2 else M


class WeightRiccatiTerms(Component):
    """``R_t = W1 Lam^-1 W1^T + Lam^-1 + W2 W2^T`` and ``Q_t = 2 Lam_sigma + Q`` (book 6.75)
    from the current weights of a :class:`DNNObserver`.

    Inputs ``W1`` (n, k) (and ``W2`` (n, m) for ``input_mode="phi"``; a known ``B`` is
    used otherwise). ``Lambda`` (n) SPD, ``Q`` (n), ``Lambda_sigma`` (n; default
    ``l_sigma^2 I``, ``l_sigma`` the slope bound of ``sigma``). Outputs ``R`` and ``Q``
    (B, n, n), symmetric; wire them to a :class:`~torchdnn.control.DifferentialRiccati`.
    """

    Lambda_inv: Tensor
    Lambda_w_inv: Tensor
    Q_t: Tensor
    GGt: Tensor

    output_names = ("R", "Q")

    def __init__(self, observer: DNNObserver, *, Lambda=10.0, Q=0.5, Lambda_sigma=None):
        super().__init__()
        n = observer.n
        self.observer = observer
        Lam = as_matrix("Lambda", Lambda, n)
        if bool((torch.linalg.eigvalsh(0.5 * (Lam + Lam.T)) <= 0).any()):
            raise ValueError("Lambda: expected symmetric positive definite")
        self.register_buffer("Lambda_inv", torch.linalg.inv(Lam))
        Lam_w = as_matrix("Lambda", torch.diagonal(Lam)[0] if observer.k != n else Lam,
                          observer.k)
        self.register_buffer("Lambda_w_inv", torch.linalg.inv(Lam_w))
        ls = activation_slope(observer.sigma) ** 2 if Lambda_sigma is None else Lambda_sigma
        self.register_buffer("Q_t", 2.0 * as_matrix("Lambda_sigma", ls, n)
                             + as_matrix("Q", Q, n))
        self.phi_mode = observer.input_mode == "phi"
        if not self.phi_mode:
            G = observer.B if observer.input_mode == "direct" else \
                torch.zeros(n, 1, dtype=torch.float64)
            self.register_buffer("GGt", G @ G.T)
        self.input_names = ("W1", "W2") if self.phi_mode else ("W1",)

    def has_default_input(self, name: str) -> bool:
        return True

    def default_input(self, name, batch, dtype, device) -> Tensor:
        return getattr(self.observer, name).detach().to(dtype=dtype, device=device)

    def terms(self, W1: Tensor, W2: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``(R_t, Q_t)`` for weights ``W1`` (.., n, k), ``W2`` (.., n, m)."""
        R = W1 @ self.Lambda_w_inv.to(W1.dtype) @ W1.transpose(-1, -2) \
            + self.Lambda_inv.to(W1.dtype)
        R = R + (W2 @ W2.transpose(-1, -2) if self.phi_mode else self.GGt.to(W1.dtype))  # type: ignore[operator,union-attr]  # phi: W2
        return 0.5 * (R + R.transpose(-1, -2)), self.Q_t.to(W1.dtype).expand_as(R)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        R, Q = self.terms(inputs["W1"], inputs.get("W2"))
        return {"R": R, "Q": Q}


class WeightedRiccatiTerms(Component):
    """``R_t = R0 + W1 Lambda_w^-1 W1^T``, ``Q_t = Q0``: the weight-dependent part of 6.75
    on top of a given constant ``R0`` (n, n), ``Q0`` (n, n) (e.g. the ch. 7 compensator's
    ``Lambda`` and ``Q``, so that ``P_c(0)`` is its algebraic solution while ``W1(0) = 0``).
    Input ``W1`` (n, k) per sample; outputs ``R``, ``Q`` (B, n, n). ``Lambda_w > 0``."""

    R0: Tensor
    Q0: Tensor

    input_names = ("W1",)
    output_names = ("R", "Q")

    def __init__(self, R0, Q0, *, n: int, Lambda_w: float = 1.0):
        super().__init__()
        self.register_buffer("R0", as_matrix("R0", R0, n))
        self.register_buffer("Q0", as_matrix("Q0", Q0, n))
        if not Lambda_w > 0:
            raise ValueError(f"Lambda_w: expected > 0, got {Lambda_w}")
        self.Lambda_w = float(Lambda_w)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        W1 = inputs["W1"]
        R = self.R0.to(W1.dtype) + W1 @ W1.transpose(-1, -2) / self.Lambda_w
        return {"R": 0.5 * (R + R.transpose(-1, -2)), "Q": self.Q0.to(W1.dtype).expand_as(R)}


class StableDifferentialRiccati(DifferentialRiccati):
    """6.75 with the time direction of its right-hand side reversed,
    ``P' = +(A^T P + P A + P R_t P + Q_t)``: the stabilising algebraic solution is then an
    *attracting* equilibrium (linearisation ``dP' = (A + R P*)^T dP + dP (A + R P*)``,
    eigenvalues ``mu_i + mu_j < 0``), so ``P(t)`` follows the frozen-time solution of
    ``A^T P + P A + P R_t P + Q_t = 0`` with a lag ``~ 1 / (2 |mu|)`` and stays symmetric
    positive definite while that solution exists. Integrated forward, the book's sign is
    repelling (:func:`~torchdnn.linalg.riccati_rhs`): any change of ``R_t`` grows like
    ``exp(2 |mu| t)`` and ``P`` leaves the positive cone in finite time once the weights move.
    This variant is our choice for runs whose weights change; it is not printed in the book.
    """

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        return {"P": -super().derivatives(t, state, inputs)["P"]}


def weight_riccati(observer: DNNObserver, terms: WeightRiccatiTerms, *,
                   stable: bool = False, A_c=None) -> DifferentialRiccati:
    """The differential Riccati equation 6.75 for ``observer`` with ``A`` the observer's,
    started at the algebraic solution for the initial weights (raises
    :class:`~torchdnn.linalg.RiccatiError` when that does not exist). ``stable``: the
    attracting variant :class:`StableDifferentialRiccati`. ``A_c`` (n, n): the tracking-error
    matrix in place of the observer's ``A`` (see :class:`ObserverTracker`)."""
    W2 = observer.W2.detach() if observer.W2 is not None else None
    R0, Q0 = terms.terms(observer.W1.detach().double(), W2)
    cls = StableDifferentialRiccati if stable else DifferentialRiccati
    return cls(observer.A if A_c is None else tracking_matrix(A_c, observer.n), R0, Q0)


def tracking_matrix(A_c, n: int) -> Tensor:
    """The tracking-error matrix ``A_c`` (n, n), Hurwitz (scalar or vector accepted)."""
    from torchdnn.identifiers.base import hurwitz_matrix

    return hurwitz_matrix(A_c, n)


class ObserverTracker(Component):
    """Tracking controller of 6.2.5 driven by the observer state (module docstring).

    Inputs ``x_hat`` (n,), ``W1`` (n, k) (``W2`` for ``input_mode="phi"``), ``x_ref``,
    ``dx_ref`` (n,) (``x_m`` and ``f_m(x_m, t)``) and ``P`` (n, n) (wire to a
    :class:`~torchdnn.control.DifferentialRiccati` output; unwired: the constant ``P``
    given or solved here). ``Rc`` (m) SPD. ``u_bounds = (lo, hi)`` switches on the
    constrained local optimal control by the gradient scheme 6.77-6.79 (``qp_iters``
    iterations, ``tau_k = tau0 / (1 + k)``, ``tau0 = 1 / (2 lambda_max(Rc))``; all
    ``qp_iters`` are run, a fixed sequence of operations that traces).
    ``reg``: relative Tikhonov regularisation of ``G^+``. ``A_c`` (n, n) Hurwitz: the
    tracking-error matrix (default: the observer's ``A``; module docstring).

    Outputs ``u = u1 + u2`` (m,), ``u1``, ``u2``, ``D_m = x_hat - x_ref``. An observer with
    ``Ly != 0`` adds the input ``y`` (p,), the measured output (module docstring).
    """

    Rc: Tensor
    A_c: Tensor
    Rc_inv: Tensor
    P: Tensor
    A0: Tensor
    B0: Tensor

    output_names = ("u", "u1", "u2", "D_m")

    def __init__(self, observer: DNNObserver, *, Rc=1.0, P=None,
                 u_bounds: tuple[float, float] | None = None, qp_iters: int = 100,
                 reg: float = 1e-6, A_c=None):
        super().__init__()
        if observer.input_mode == "none":
            raise ValueError("observer: needs an input term (input_mode 'phi' or 'direct')")
        self.observer = observer
        n, m = observer.n, observer.m
        Rc_ = as_matrix("Rc", Rc, m)
        if bool((torch.linalg.eigvalsh(0.5 * (Rc_ + Rc_.T)) <= 0).any()):
            raise ValueError("Rc: expected symmetric positive definite")
        self.register_buffer("Rc", Rc_)
        self.register_buffer("A_c", observer.A.clone() if A_c is None
                             else tracking_matrix(A_c, n))
        self.register_buffer("Rc_inv", torch.linalg.inv(Rc_))
        self.register_buffer("P", torch.eye(n, dtype=torch.float64) if P is None
                             else as_matrix("P", P, n))
        self.u_bounds = u_bounds
        if u_bounds is not None:
            A0, B0 = box_constraints(u_bounds[0], u_bounds[1], m)
            self.register_buffer("A0", A0)
            self.register_buffer("B0", B0)
            self.tau0 = lipschitz_step(Rc_)
        self.qp_iters, self.reg = int(qp_iters), float(reg)
        names = ["x_hat", "W1"] + (["W2"] if observer.input_mode == "phi" else [])
        self.input_names = (*names, "x_ref", "dx_ref", "P") + (
            ("y",) if observer.output_feedforward else ())

    def has_default_input(self, name: str) -> bool:
        return name in ("W1", "W2", "P")

    def default_input(self, name, batch, dtype, device) -> Tensor:
        if name == "P":
            return self.P.to(dtype=dtype, device=device)
        return getattr(self.observer, name).detach().to(dtype=dtype, device=device)

    def input_gain(self, x_hat: Tensor, W2: Tensor | None) -> Tensor:
        """``G`` (B, n, m): ``W2 diag(phi(x_hat))`` or the known ``B``."""
        obs = self.observer
        if obs.input_mode == "direct":
            return obs.B.to(x_hat.dtype).expand(x_hat.shape[0], -1, -1)
        return _batched(W2, x_hat.shape[0]) * obs.phi(obs.input_hidden(x_hat, None)).unsqueeze(-2)  # type: ignore[arg-type]  # phi: W2

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        obs = self.observer
        x_hat, x_ref, dx_ref = inputs["x_hat"], inputs["x_ref"], inputs["dx_ref"]
        batch = x_hat.shape[0]
        A, A_c = obs.A.to(x_hat.dtype), self.A_c.to(x_hat.dtype)
        V1 = obs.V1.detach().to(x_hat.dtype) if obs.multilayer else None  # type: ignore[union-attr]  # V1
        v1 = dx_ref - matvec(A_c, x_ref) - matvec(A - A_c, x_hat) - matvec(
            inputs["W1"], obs.sigma(obs.hidden(x_hat, V1)))
        if obs.output_feedforward:
            v1 = v1 - matvec(obs.Ly.to(x_hat.dtype), inputs["y"])
        G = self.input_gain(x_hat, inputs.get("W2"))
        Gp, _ = regularized_pinv(G, self.reg)
        u1 = matvec(Gp, v1.expand(batch, -1))
        D = x_hat - x_ref
        P = _batched(inputs["P"].to(x_hat.dtype), batch)
        q = matvec(G.transpose(-1, -2), matvec(P, D))  # G^T P_c Delta_m: Psi = 2 q^T u + ...
        if self.u_bounds is None:
            u2 = -matvec(self.Rc_inv.to(x_hat.dtype), q)  # 6.81
        else:
            A0, B0 = self.A0.to(x_hat.dtype), self.B0.to(x_hat.dtype)
            b = B0 - matvec(A0, u1)
            # all qp_iters iterations, two Dykstra sweeps per box projection (the first
            # exact, the second its check): a fixed sequence of operations, which traces
            u2, _ = solve_local_optimal_qp(q, self.Rc.to(x_hat.dtype), A0, b,
                                           max_iter=self.qp_iters, tol=0.0, tau0=self.tau0,
                                           step_decay=1.0, early_stop=False, sweeps=2,
                                           box=True)
        return {"u": u1 + u2, "u1": u1, "u2": u2, "D_m": D}


def spd_report(P: Tensor) -> dict[str, float]:
    """Symmetry and definiteness of a recorded ``P_c(t)`` (T, B, n, n): the smallest
    eigenvalue over the run, the largest relative asymmetry and the largest eigenvalue."""
    asym = (P - P.transpose(-1, -2)).abs().amax((-2, -1)) / P.abs().amax((-2, -1))
    ev = torch.linalg.eigvalsh(0.5 * (P + P.transpose(-1, -2)))
    return {"min_eigenvalue": float(ev[..., 0].min()), "max_eigenvalue": float(ev[..., -1].max()),
            "max_relative_asymmetry": float(asym.max())}


__all__ = ["ObserverTracker", "StableDifferentialRiccati", "WeightRiccatiTerms",
           "WeightedRiccatiTerms", "weight_riccati", "spd_report"]
