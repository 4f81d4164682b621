r"""The two Riccati equations (book 6.43-6.44, A6.6) and the learning law (6.45) of the
DNN observer (6.36), with the Lyapunov-Krasovskii function of Theorem 6.1 (6.48).

Notation (book 6.38-6.41): ``Delta = x_hat - x``, ``e = y_hat - y = C Delta - xi2``,
``C+ = (C^T C + delta I)^{-1} C^T``, ``N_delta = (C^T C + delta I)^{-1}`` so that
``Delta = C+ e + delta N_delta Delta + C+ xi2`` (6.39); nominal weights ``W* = W(0)``,
``V* = V(0)`` (the book's initial conditions), ``W~ = W - W*``, ``V~ = V - V*``;
``Lh = L1 + L2 / h``.

Sign convention. The book writes ``A1 = A + (L1 + L2 h^-1) C`` (6.44), i.e. its gains
multiply ``y_hat - y``; here (and in :class:`~torchdnn.observers.DNNObserver`) they multiply
``y - y_hat`` as in 6.36, so the error matrix is ``A1 = A - Lh C`` and the delay enters
``Delta' = A1 Delta + (L2 / h) C Delta_{t-h} + ...``.

Riccati pair (source convention ``A^T P + P A + P R P + Q = 0``, solved by
:func:`~torchdnn.linalg.solve_riccati`), reconstructed term by term from the proof
(6.52-6.64) because the printed 6.44 is garbled; every term is the matrix of one
inequality ``X^T Y + Y^T X <= X^T Lam X + Y^T Lam^-1 Y`` (6.53) of the proof:

    P  : A1^T P + P A1 + P R1 P + Q1 = 0,
         R1 = c W1* Lam1^-1 W1*^T + c W2* Lam2^-1 W2*^T + Lam_f^-1 + Lam_xi1^-1
              + Lh Lam_xi2^-1 Lh^T + h^-1 L2 (Lam_xi2^-1 + Lam_d^-1) L2^T,
         Q1 = Lam_sigma + ubar Lam_phi + n_w delta Lam3^-1 + Lam4 + P1 + Q0,
         P1 = (2 / h) C^T Lam_d C      (the Krasovskii weight; 0 when L2 = 0),
         (with the ``+ Ly y`` term of the chain form, ours, ``Lh + Ly`` in place of
         ``Lh`` in the noise term ``Lh Lam_xi2^-1 Lh^T`` of R1: the noise enters through
         both; the x_hat part of the proof (P2) would need ``A + Ly C``, which is not
         Hurwitz in the chain form, so the P2 term has no support there),
    P2 : A^T P2 + P2 A + P2 R2 P2 + Q2 = 0,
         R2 = W1* Lam1^-1 W1*^T + W2* Lam2^-1 W2*^T
              + Lh (C Lam4^-1 C^T + Lam_xi2^-1) Lh^T + h^-1 L2 (Lam_xi2^-1 + Lam_d^-1) L2^T,
         Q2 = c V1*^T Lam_sigma V1* + lam_max(Lam2) phibar v1 I + Q0,

with ``c = 2`` for the multilayer network (``W*`` appears twice: 6.54 and 6.56) and
``c = 1`` for the single layer; ``Lam_sigma`` bounds ``sigma~^T Lam1 sigma~ <= Delta^T
Lam_sigma Delta`` (default ``l_sigma^2 lam_max(Lam1) I``, ``l_sigma`` the slope bound of the
activation), ``Lam_phi`` likewise for ``phi``, with ``|u|^2 <= ubar``.
``n_w delta Lam3^-1`` collects the ``delta N_delta Delta`` part of 6.39, once per learned
weight matrix (``n_w`` of them; the book prints ``(1 + delta) Lam3^-1``); ``Lam4`` /
``Lam4^-1`` split the ``x_hat^T P2 Lh C Delta`` cross term of 6.64 (the book uses ``Lam3``
for it too; a separate normaliser is what makes both equations solvable for realistic
gains); ``Lam_d`` splits ``C Delta_{t-h}``.

Learning law (6.45), from ``tr{L_W W~} + tr{(2 sigma x_hat^T P2) W~} = 0`` etc.
(6.63-6.66), with ``M = delta N_delta Lam3 N_delta^T + C+ Lam_xi2^-1 C+^T``:

    W1' = -K1 [ P C+ e s^T                              (backpropagation, Remark 6.6)
              + 1/2 P M P W1~ s s^T                     (robustness, with W1 - W1(0))
              + P2 x_hat s^T ],                         (the P2 / state term)
    W2' = -K2 [ P C+ e (pu)^T + 1/2 P M P W2~ pu pu^T + P2 x_hat pu^T ],
    V1' = -K3 [ Ds W1*^T P C+ e x_hat^T                 (backprop. with the nominal W1*)
              + 1/2 Ds W1*^T P M P W1* Ds V1~ x_hat x_hat^T
              + (l1 / 2) Lam1 V1~ x_hat x_hat^T + Lam1 V1~ x_hat x_hat^T ],
    V2' = -K4 [ Dp W2*^T P C+ e x_hat^T + 1/2 Dp W2*^T P M P W2* Dp V2~ x_hat x_hat^T
              + (l2 / 2) Lam2 V2~ x_hat x_hat^T ],

``s = sigma(V1 x_hat)``, ``pu = phi(V2 x_hat) * u``, ``Ds = diag(sigma'(V1 x_hat))``,
``Dp = diag(phi'(V2 x_hat) * u)``. Theorem 6.1 then gives
``V' <= -alpha (Delta^T P Delta + x_hat^T P2 x_hat) + beta`` for

    V = Delta^T P Delta + sum tr(W~^T K^-1 W~) + sum tr(V~^T K^-1 V~)
        + x_hat^T P2 x_hat + int_{t-h}^t Delta^T P1 Delta,        (6.48, without V0)

``alpha = min(lam_min(P^-1/2 Q0 P^-1/2), lam_min(P2^-1/2 Q0 P2^-1/2))`` and
``[sqrt(V) - mu]_+ -> 0``, ``mu = sqrt(beta / alpha)`` (6.66-6.68). The ``P2`` term pulls
``x_hat`` to 0: the theorem assumes a closed loop that is stable (A6.1), so with a plant
kept away from 0 by its input this term biases the weights; ``state_term=False`` drops it
(then ``x_hat^T P2 x_hat`` is not part of V). Note that ``e`` (not ``Delta``) drives the
law: the plant state ``x`` is read only to *monitor* V.

Remark 6.6's second term ``K1 P C+ e x_hat^T V1~^T D_sigma`` (printed ``V1``) is not part of
6.45 as implemented, by this derivation. The proof needs the weight error of the output
layer split into one term per learned matrix. Two exact splits exist (``nu`` the
second-order residual, ``sigma(V1 x) - sigma(V1* x) = D_sigma V1~ x + nu``):

    (a)  W1 sigma(V1 x) - W1* sigma(V1* x) = W1~ sigma(V1 x) + W1* D_sigma V1~ x + W1* nu,
    (b)  ...                               = W1~ (sigma(V1 x) - D_sigma V1~ x)
                                             + W1 D_sigma V1~ x + W1 nu - W1~ nu.

(a) puts the nominal ``W1*`` in front of ``V1~``: the cross terms are cancelled by
``W1' = -K1 P C+ e sigma^T`` and ``V1' = -K3 D_sigma W1*^T P C+ e x^T``; this is the split
behind the printed ``L_V1`` (it carries ``(W1*)^T``) and what this module implements.
(b) puts the current ``W1`` there: then ``W1~`` multiplies ``sigma - D_sigma V1~ x`` and
the W1 law gains exactly Remark 6.6's ``+K1 P C+ e x^T V1~^T D_sigma``, with ``W1`` (not
``W1*``) in the V1 law (Yu & Poznyak's multilayer identifier). Mixing the two (the
Remark's term with the printed ``W1*`` V1 law) leaves an uncancelled
``+2 Delta^T P W1~ D_sigma V1~ x`` in V'. So the term belongs to split (b), not to 6.45 as
printed; the single layer (``V1 = I``, ``V1~ = 0``) has it identically zero.

Ours, not the book's (used by the chain-form observer of ``observer-estimation``):
``DNNObserver(network_rows=...)`` masks the output-layer laws to the rows the network
drives (the others keep ``W*``), and ``ObserverLaw(error_map="quasi_static")`` replaces
``C+`` by :func:`quasi_static_inverse` (``C_qs e`` is the state error that a slowly varying
residual of those rows produces; ``C+ e`` assumes the error of the unmeasured states is
zero, and with ``P21 < 0``, as the Riccati solutions of both designs here have, it moves
the unmeasured row's weights against their error). ``M`` keeps ``C+`` in both maps.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from torchdnn.identifiers.activations import activation_derivative as act_grad
from torchdnn.laws.base import LearningLaw
from torchdnn.linalg import RiccatiError, solve_riccati
from torchdnn.linalg.matrices import as_matrix, matvec
from torchdnn.observers.dnn_observer import DNNObserver
from torchdnn.sim.component import Signals, StateDict


def pseudo_inverse(C: Tensor, delta: float) -> tuple[Tensor, Tensor]:
    """``C+ = (C^T C + delta I)^-1 C^T`` (n, p) and ``N_delta = (C^T C + delta I)^-1``
    (n, n) (book 6.39); ``delta > 0``."""
    if not (isinstance(delta, (int, float)) and delta > 0):
        raise ValueError(f"delta: expected a small positive scalar, got {delta}")
    n = C.shape[1]
    N = torch.linalg.inv(C.T @ C + float(delta) * torch.eye(n, dtype=C.dtype))
    return N @ C.T, N


def activation_slope(act) -> float:
    """Upper bound of ``|act'|`` (``a b / 4`` for the book's sigmoid, else sampled)."""
    if hasattr(act, "a") and hasattr(act, "b"):
        return float(act.a) * float(act.b) / 4.0
    x = torch.linspace(-20, 20, 4001, dtype=torch.float64, requires_grad=True)
    (g,) = torch.autograd.grad(act(x).sum(), x)
    return float(g.abs().max())


def _spd(name: str, M: Tensor) -> Tensor:
    Ms = 0.5 * (M + M.T)
    if bool((torch.linalg.eigvalsh(Ms) <= 0).any()):
        raise ValueError(f"{name}: expected symmetric positive definite, got {M.tolist()}")
    return Ms


@dataclass
class ObserverDesign:
    """Solutions and matrices of A6.6 (book 6.43-6.44); see the module docstring."""

    P: Tensor
    P2: Tensor
    P1: Tensor
    A1: Tensor
    R1: Tensor
    Q1: Tensor
    R2: Tensor
    Q2: Tensor
    Q0: Tensor
    C_plus: Tensor
    N_delta: Tensor
    M: Tensor
    Lambda1: Tensor
    Lambda2: Tensor | None
    delta: float

    @property
    def alpha(self) -> float:
        """``min(lam_min(P^-1/2 Q0 P^-1/2), lam_min(P2^-1/2 Q0 P2^-1/2))`` (6.66)."""
        out = []
        for P in (self.P, self.P2):
            ev, U = torch.linalg.eigh(P)
            Pm = (U * ev.rsqrt()) @ U.T
            out.append(float(torch.linalg.eigvalsh(Pm @ self.Q0 @ Pm).min()))
        return min(out)

    def radius(self, beta: float) -> float:
        """``mu = sqrt(beta / alpha)``: the bound ``[sqrt(V) - mu]_+ -> 0`` of 6.47."""
        if not beta >= 0:
            raise ValueError(f"beta: expected >= 0, got {beta}")
        return (beta / self.alpha) ** 0.5


def observer_riccati(observer: DNNObserver, *, delta: float = 0.01, Q0=0.1, Lambda1=1.0,
                     Lambda2=1.0, Lambda3=None, Lambda4=10.0, Lambda_f=1e4, Lambda_xi1=1e4,
                     Lambda_xi2=100.0, Lambda_d=1.0, Lambda_sigma=None, Lambda_phi=None,
                     ubar: float = 0.0, phibar_v1: float = 0.0,
                     R_floor: float = 1e-6) -> ObserverDesign:
    """Solve the Riccati pair of A6.6 for ``observer`` (module docstring: every term).

    Matrices accept a scalar (times I), a vector (diagonal) or the matrix: ``Q0`` (n),
    ``Lambda1`` (k), ``Lambda2`` (m), ``Lambda3``, ``Lambda4``, ``Lambda_f``, ``Lambda_xi1`` (n),
    ``Lambda_xi2``, ``Lambda_d`` (p; default ``Lambda_xi2``). The normalisers of absent
    disturbances (``Lambda_f``, ``Lambda_xi1``: unmodelled dynamics and state noise) are
    large by default so that their ``Lam^-1`` terms are small; their price is a larger
    ``beta``. ``ubar`` bounds ``|u|^2``; ``phibar_v1`` is ``phibar v1`` of A6.3.
    ``Lambda3`` defaults to ``delta``: then ``M`` stays O(1) in the unmeasured directions
    (``N_delta ~ 1/delta`` there), which keeps the robustness term of 6.45 from making the
    law stiff, and ``Q1`` gets ``n_w I``. ``R_floor * I`` is added to ``R1`` and ``R2``
    (they are only positive semi-definite when e.g. ``W* = 0`` and ``p < n``); the proof
    needs only
    ``A^T P + P A + P R P + Q <= 0``, which a solution for a larger ``R`` satisfies.

    Raises :class:`~torchdnn.linalg.RiccatiError` naming the equation (``P`` of 6.43 with
    ``A1 = A - Lh C``, or ``P2``) and the failed condition.
    """
    n, p, k = observer.n, observer.p, observer.k
    C = observer.C
    L1, L2 = observer.L1, observer.L2
    h = observer.h
    Lh = L1 + (L2 / h if observer.delay_term else 0.0)  # type: ignore[operator]  # h: a float
    C_plus, N = pseudo_inverse(C, delta)
    c = 2.0 if observer.multilayer else 1.0
    Lam1 = _spd("Lambda1", as_matrix("Lambda1", Lambda1, k))
    Lam3 = _spd("Lambda3", as_matrix("Lambda3", delta if Lambda3 is None else Lambda3, n))
    Lam4 = _spd("Lambda4", as_matrix("Lambda4", Lambda4, n))
    Lam_f = _spd("Lambda_f", as_matrix("Lambda_f", Lambda_f, n))
    Lam_xi1 = _spd("Lambda_xi1", as_matrix("Lambda_xi1", Lambda_xi1, n))
    Lam_xi2 = _spd("Lambda_xi2", as_matrix("Lambda_xi2", Lambda_xi2, p))
    Lam_d = Lam_xi2 if Lambda_d is None else _spd("Lambda_d", as_matrix("Lambda_d", Lambda_d, p))
    Q0_ = _spd("Q0", as_matrix("Q0", Q0, n))
    inv = torch.linalg.inv
    W1s = observer.W1.detach().to(torch.float64)
    Wbar = W1s @ inv(Lam1) @ W1s.T
    l_sigma = activation_slope(observer.sigma)
    V1s = (observer.V1.detach().to(torch.float64)  # type: ignore[union-attr]  # multilayer: V1
           if observer.multilayer else torch.eye(n, dtype=torch.float64))
    if Lambda_sigma is None:
        # |sigma(V1* x_hat) - sigma(V1* x)|^2_{Lam1} <= l^2 lam_max(Lam1) |V1*|^2 |Delta|^2
        Lam_sigma = (l_sigma**2 * float(torch.linalg.eigvalsh(Lam1).max())
                     * float(torch.linalg.matrix_norm(V1s, 2)) ** 2) * torch.eye(n).double()
    else:
        Lam_sigma = as_matrix("Lambda_sigma", Lambda_sigma, n)
    Lam2 = None
    Wbar2 = torch.zeros(n, n, dtype=torch.float64)
    Lam_phi = torch.zeros(n, n, dtype=torch.float64)
    if observer.input_mode == "phi":
        Lam2 = _spd("Lambda2", as_matrix("Lambda2", Lambda2, observer.m))
        W2s = observer.W2.detach().to(torch.float64)  # type: ignore[union-attr]  # phi: W2
        Wbar2 = W2s @ inv(Lam2) @ W2s.T
        if Lambda_phi is None:
            V2s = observer.V2.detach().double() if observer.multilayer else torch.eye(n).double()  # type: ignore[union-attr]  # V2
            Lam_phi = (activation_slope(observer.phi) ** 2
                       * float(torch.linalg.eigvalsh(Lam2).max())
                       * float(torch.linalg.matrix_norm(V2s, 2)) ** 2) * torch.eye(n).double()
        else:
            Lam_phi = as_matrix("Lambda_phi", Lambda_phi, n)
    if not ubar >= 0:
        raise ValueError(f"ubar: expected a bound >= 0 of |u|^2, got {ubar}")
    delay = h is not None and observer.delay_term
    L2term = (L2 @ (inv(Lam_xi2) + inv(Lam_d)) @ L2.T / h) if delay else torch.zeros(n, n).double()
    P1 = (2.0 / h) * C.T @ Lam_d @ C if delay else torch.zeros(n, n, dtype=torch.float64)  # type: ignore[operator]  # h
    A1 = observer.A - Lh @ C
    Lxi = Lh + observer.Ly  # the output noise enters through every output gain
    R1 = c * Wbar + c * Wbar2 + inv(Lam_f) + inv(Lam_xi1) + Lxi @ inv(Lam_xi2) @ Lxi.T + L2term
    n_w = len(observer.weight_names)
    Q1 = Lam_sigma + ubar * Lam_phi + n_w * delta * inv(Lam3) + Lam4 + P1 + Q0_
    R2 = Wbar + Wbar2 + Lh @ (C @ inv(Lam4) @ C.T + inv(Lam_xi2)) @ Lh.T + L2term
    lam2max = float(torch.linalg.eigvalsh(Lam2).max()) if Lam2 is not None else 0.0
    # hidden-space bound |sigma(V1* a) - sigma(V1* b)|^2_{Lam1} <= |V1* (a - b)|^2_{l^2 Lam1}
    Q2 = c * V1s.T @ (l_sigma**2 * Lam1) @ V1s if observer.multilayer else c * Lam_sigma
    Q2 = Q2 + lam2max * float(phibar_v1) * torch.eye(n, dtype=torch.float64) + Q0_
    if not R_floor >= 0:
        raise ValueError(f"R_floor: expected >= 0, got {R_floor}")
    eye = torch.eye(n, dtype=torch.float64)
    R1, R2 = R1 + R_floor * eye, R2 + R_floor * eye
    sym = [0.5 * (M + M.T) for M in (R1, Q1, R2, Q2)]
    R1, Q1, R2, Q2 = sym
    try:
        P = solve_riccati(A1, R1, Q1)
    except RiccatiError as exc:
        raise RiccatiError(f"observer Riccati equation for P (6.43, A1 = A - (L1 + L2/h) C): "
                           f"{exc}", exc.conditions, exc.indices) from exc
    try:
        P2 = solve_riccati(observer.A, R2, Q2)
    except RiccatiError as exc:
        raise RiccatiError(f"observer Riccati equation for P2 (6.44, A2 = A): {exc}",
                           exc.conditions, exc.indices) from exc
    M = delta * N @ Lam3 @ N.T + C_plus @ inv(Lam_xi2) @ C_plus.T
    return ObserverDesign(P=P, P2=P2, P1=P1, A1=A1, R1=R1, Q1=Q1, R2=R2, Q2=Q2, Q0=Q0_,
                          C_plus=C_plus, N_delta=N, M=0.5 * (M + M.T), Lambda1=Lam1,
                          Lambda2=Lam2, delta=float(delta))


#: how the law maps the output error e to a state-error estimate: the book's C+ e (6.39)
#: or the quasi-static error direction (ours, :func:`quasi_static_inverse`)
ERROR_MAPS = ("pseudo_inverse", "quasi_static")


def quasi_static_inverse(A1: Tensor, C: Tensor, row_mask: Tensor) -> Tensor:
    """``C_qs = A1^-1 B_w (C A1^-1 B_w)^+`` (n, p), ours: the state error that a slowly
    varying residual ``B_w d`` of the network rows produces, per unit output error.

    ``B_w`` (n, r) selects the rows the network drives (``row_mask``). With the weights
    frozen, ``Delta' = A1 Delta - B_w d`` settles at ``Delta = A1^-1 B_w d`` and
    ``e = C Delta``, so ``Delta = C_qs e`` on that manifold (``C C_qs = I`` when
    ``C A1^-1 B_w`` has full row rank). Replacing ``C+ e`` by ``C_qs e`` in 6.45 gives the
    gradient direction ``B_w^T P Delta`` of the cross term ``2 Delta^T P W~ sigma`` of the
    proof (6.52) on that manifold. ``C+`` assumes ``Delta`` orthogonal to ker C, which the
    unmeasured state's error is not: for the chain form ``A1 = [[-l1, 1], [-l2, 0]]``,
    ``C = (1, 0)``, ``B_w = (0, 1)^T``, ``C_qs = (1, l1)^T`` while ``C+ ~ (1, 0)^T``.
    """
    Bw = torch.eye(A1.shape[0], dtype=A1.dtype)[:, row_mask[:, 0] > 0]
    X = torch.linalg.solve(A1, Bw)  # A1^-1 B_w (n, r)
    return X @ torch.linalg.pinv(C.to(A1.dtype) @ X)


def _gain(name: str, value, size: int) -> Tensor:
    G = as_matrix(name, value, size)
    if bool((torch.linalg.eigvalsh(0.5 * (G + G.T)) <= 0).any()):
        raise ValueError(f"{name}: expected a positive gain (scalar or SPD matrix)")
    return G


class ObserverLaw(LearningLaw):
    """The learning law 6.45 of a :class:`DNNObserver` (module docstring).

    States: the weights ``W1`` (``W2``, ``V1``, ``V2`` as the observer has them),
    initialised at the observer's parameters (the nominal ``W*``), and ``Z`` (scalar,
    ``Z' = Delta^T P1 Delta``, so that ``Z_t - Z_{t-h}`` is the Krasovskii integral of 6.48;
    monitoring only). Inputs ``x_hat``, ``e`` (the observer's outputs), ``u``, ``x`` (plant
    state: *monitoring only*, for V) and ``Z`` (wire to its own state).
    Outputs ``V`` (6.48 without the constant V0) and ``V_D = Delta^T P Delta``.

    ``K1, K2`` (n, n) and ``K3`` (k, k), ``K4`` (m, m): positive gains (scalars accepted);
    ``l1``, ``l2 >= 0``: the Lipschitz constants of the second-order residuals
    ``|nu_sigma|^2_{Lam1} <= l1 |V1~ x_hat|^2`` (6.40). ``robust``/``state_term`` switch the
    robustness and the ``P2`` terms (both on: the law as printed). ``learn_hidden=False``
    keeps ``V1, V2`` fixed. ``error_map``: ``"pseudo_inverse"`` (the book's ``C+ e``) or
    ``"quasi_static"`` (ours, :func:`quasi_static_inverse`); the output-layer updates are
    masked to the observer's ``network_rows``. ``t_on`` (s, ours): the weights stay at
    ``W*`` before ``t_on`` (the quasi-static map holds only after the observer's own
    transient from ``x_hat(0)``, ~4 / bandwidth; learning on that transient's error
    overshoots the weights).
    """

    Lambda2: Tensor
    observer: DNNObserver
    P: Tensor
    P2: Tensor
    P1: Tensor
    C_plus: Tensor
    M: Tensor
    Lambda1: Tensor
    W1_star: Tensor
    W2_star: Tensor

    model_attr = "observer"

    def __init__(self, observer: DNNObserver, design: ObserverDesign, *, K1=1.0, K2=1.0,
                 K3=1.0, K4=1.0, l1: float = 0.0, l2: float = 0.0, robust: bool = True,
                 state_term: bool = True, learn_hidden: bool = True,
                 error_map: str = "pseudo_inverse", t_on: float = 0.0):
        super().__init__()
        if not isinstance(observer, DNNObserver):
            raise TypeError(f"observer: expected a DNNObserver, got {type(observer)}")
        self.declare_weights(observer, observer.weight_names, reads_u=False)
        n, k, m = observer.n, observer.k, observer.m
        for name in ("P", "P2", "P1", "C_plus", "M", "Lambda1"):
            self.register_buffer(name, getattr(design, name).clone())
        if error_map not in ERROR_MAPS:
            raise ValueError(f"error_map: expected one of {ERROR_MAPS}, got {error_map!r}")
        self.error_map = error_map
        if not (isinstance(t_on, (int, float)) and t_on >= 0):
            raise ValueError(f"t_on: expected a switch-on time >= 0 (s), got {t_on!r}")
        self.t_on = float(t_on)
        if error_map == "quasi_static":
            self.C_plus = quasi_static_inverse(design.A1, observer.C, observer.row_mask)
        if design.Lambda2 is not None:
            self.register_buffer("Lambda2", design.Lambda2.clone())
        self.gains = {"W1": _gain("K1", K1, n)}
        if "W2" in observer.weight_names:
            self.gains["W2"] = _gain("K2", K2, n)
        if "V1" in observer.weight_names:
            self.gains["V1"] = _gain("K3", K3, k)
        if "V2" in observer.weight_names:
            self.gains["V2"] = _gain("K4", K4, m)
        for name, g in self.gains.items():
            self.register_buffer(f"K_{name}", g)
            self.register_buffer(f"Kinv_{name}", torch.linalg.inv(g))
        for name in observer.weight_names:
            self.register_buffer(f"{name}_star", getattr(observer, name).detach().clone())
        if l1 < 0 or l2 < 0:
            raise ValueError(f"l1, l2: expected >= 0, got {l1}, {l2}")
        self.l1, self.l2 = float(l1), float(l2)
        self.robust, self.state_term = bool(robust), bool(state_term)
        self.learn_hidden = bool(learn_hidden)
        self.state_shapes["Z"] = ()
        self.input_names = ("x_hat", "e", "x", "Z") + (("u",) if observer.m else ())
        self.output_names = ("V", "V_D")
        self.feedthrough = ("x_hat", "x", "Z")
        self.delays = {"Z": observer.h} if observer.delay_term else {}  # type: ignore[dict-item]  # h

    def initial_weight(self, name: str) -> Tensor:
        """The nominal ``W*``: the observer's parameter when the law was built."""
        return getattr(self, f"{name}_star")

    def initial_state(self, batch, dtype, device) -> StateDict:
        out = super().initial_state(batch, dtype, device)
        out["Z"] = torch.zeros(batch, dtype=dtype, device=device)
        return out

    def _tilde(self, state: StateDict, name: str) -> Tensor:
        return state[name] - getattr(self, f"{name}_star").to(state[name].dtype)

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        obs = self.observer
        x_hat, e = inputs["x_hat"], inputs["e"]
        dt = x_hat.dtype
        P, P2, M = self.P.to(dt), self.P2.to(dt), self.M.to(dt)
        Ce = matvec(self.C_plus.to(dt), e)  # C+ e (B, n)
        PCe = matvec(P, Ce)
        P2x = matvec(P2, x_hat)
        PMP = P @ M @ P
        V1 = state.get("V1")
        h1 = obs.hidden(x_hat, V1)
        s = obs.sigma(h1)
        out: StateDict = {}

        def output_layer(name: str, feat: Tensor) -> Tensor:
            G = PCe.unsqueeze(-1) * feat.unsqueeze(-2)
            if self.robust:
                Wt = self._tilde(state, name)
                G = G + 0.5 * PMP @ (matvec(Wt, feat).unsqueeze(-1) * feat.unsqueeze(-2))
            if self.state_term:
                G = G + P2x.unsqueeze(-1) * feat.unsqueeze(-2)
            return -self.observer.row_mask.to(dt) * (getattr(self, f"K_{name}").to(dt) @ G)

        out["W1"] = output_layer("W1", s)
        pu = None
        if "W2" in self.weight_names:
            u = inputs["u"]
            h2 = obs.input_hidden(x_hat, state.get("V2"))
            pu = obs.phi(h2) * u
            out["W2"] = output_layer("W2", pu)
        xx = x_hat.unsqueeze(-1) * x_hat.unsqueeze(-2)  # (B, n, n)

        def hidden_layer(name: str, Wstar: Tensor, D: Tensor, lam: Tensor, l_: float,
                         extra: bool) -> Tensor:
            Vt = self._tilde(state, name)
            back = D * matvec(Wstar.T, PCe)  # Ds W*^T P C+ e (B, k)
            G = back.unsqueeze(-1) * x_hat.unsqueeze(-2)
            if self.robust:
                WD = Wstar.unsqueeze(0) * D.unsqueeze(-2)  # W* Ds (B, n, k)
                G = G + 0.5 * WD.transpose(-1, -2) @ PMP @ WD @ Vt @ xx
            G = G + 0.5 * l_ * lam @ Vt @ xx
            if extra:
                G = G + lam @ Vt @ xx
            if not self.learn_hidden:
                return torch.zeros_like(Vt)
            return -getattr(self, f"K_{name}").to(dt) @ G

        if "V1" in self.weight_names:
            Ds = act_grad(obs.sigma, h1)
            out["V1"] = hidden_layer("V1", self.W1_star.to(dt), Ds, self.Lambda1.to(dt),
                                     self.l1, True)
        if "V2" in self.weight_names:
            Dp = act_grad(obs.phi, obs.input_hidden(x_hat, state["V2"])) * inputs["u"]
            out["V2"] = hidden_layer("V2", self.W2_star.to(dt), Dp, self.Lambda2.to(dt),
                                     self.l2, False)
        if self.t_on > 0:  # no learning before t_on (the observer's own transient)
            on = (t >= self.t_on).to(dt)
            out = {k: on * v for k, v in out.items()}
        D = x_hat - inputs["x"]
        out["Z"] = (matvec(self.P1.to(dt), D) * D).sum(-1)
        return out

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        x_hat = inputs["x_hat"]
        D = x_hat - inputs["x"]
        VD = (matvec(self.P.to(D.dtype), D) * D).sum(-1)
        V = VD
        for name in self.weight_names:
            Wt = self._tilde(state, name)
            V = V + (Wt * (getattr(self, f"Kinv_{name}").to(D.dtype) @ Wt)).sum((-2, -1))
        if self.state_term:
            V = V + (matvec(self.P2.to(D.dtype), x_hat) * x_hat).sum(-1)
        if self.observer.delay_term:
            V = V + inputs["Z"] - inputs.delayed("Z", self.observer.h)  # type: ignore[arg-type]  # h
        return {"V": V, "V_D": VD}


__all__ = ["ObserverDesign", "ObserverLaw", "observer_riccati", "pseudo_inverse",
           "activation_slope", "quasi_static_inverse", "ERROR_MAPS"]
