"""Neuro identification and control of the distillation column (book 10.13-10.25), and
the decentralised PI baseline it is compared with.

Outputs ``y = (x_{15,5}, x_{1,1})``, inputs ``u = (R_L, R_V)`` (book 10.13).

* Identifier (10.14): ``y_hat' = A y_hat + W1 sigma(y_hat) + W2 phi(y_hat) u`` -- the
  library's :class:`~torchdnn.identifiers.DNNIdentifier` with ``input_mode="phi"``,
  ``sigma = phi = 2 / (1 + exp(-2 y)) - 0.5`` (10.15 with the ch. 10 constants),
  ``W2(0) = I``.
* Learning law: the simple law printed in 10.3 (after 10.18), ``W1' = -B D
  sigma(y_hat)^T``, ``W2' = -B D u^T``, ``D = y_hat - y``, ``B = diag(b)`` --
  :class:`ColumnLearningLaw`, the library's :class:`~torchdnn.laws.RiccatiLaw` with
  ``P = B``, ``K1 = K2 = 1`` and the book's regressor ``u`` (instead of
  ``phi(y_hat) u``) for ``W2``. (The 10.4 text says "the same learning algorithm as in
  Chapter 6 (6.45)"; 6.45 is the observer law with output injection, not this one: we
  use the law 10.3 prints.)
* ``A``: the book gives only ``P = 0.84 I`` as the solution of (10.19) with
  ``R = H_Lambda^{-1} = I`` and ``Q = e H + Q0 = 3 I + I``; for ``A = -a I`` that Riccati
  equation reads ``p^2 - 2 a p + 4 = 0``, and ``a = 2.8`` gives ``p = 0.8404``. We take
  ``A = -2.8 I`` (reconstructed; configurable).
* Controller (10.25 + 6.9): ``u = u1 + u*``, ``u1 = [W2 phi(y_hat)]^+ (y*' - A y* -
  W1 sigma(y_hat))`` (:class:`~torchdnn.control.DirectLinearization`) and
  ``u* = -R^{-1} phi(y_hat)^T W2^T P_c D*``, ``D* = y - y*`` (:class:`ColumnLocalOptimal`),
  ``Rc = 0.05 I``, ``P_c = 0.84 I``. **Which R (decision):** 10.24 bounds
  ``J <= (1 + eta) |y_hat - y|^2 + (1 + 1/eta) J+`` with
  ``J+ = |y_hat - y*|^2_Qc + |u|^2_R``, so ``R = Rc / (1 + 1/eta)``, and 10.25
  minimises J+ with that R; with the book's ``eta = 0.1`` (printed next to Rc)
  ``R^-1 = 11 Rc^-1`` (the default here). ``eta=None`` gives ``R = Rc``: what
  ``column-control`` uses (ours), because with the 11x gain its neuro loop drives the
  column infeasible (``D = V_2 - R_L < 0``) at the 20000 s set-point change of the
  reachable schedule (measured; ``--set eta=0.1``; the book schedule did not finish in
  600 s wall).

Every controller choice not in the book: :data:`CONTROLLER_RECONSTRUCTION`.
* Baseline: :class:`DecentralisedPI`, the "LV" pairing (R_L -> top x_{1,1}, R_V -> bottom
  x_{15,5}), PI with the controller's own input limits (default 0.5..30 mol/s) and
  back-calculation anti-windup.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchdnn.identifiers.activations import Sigmoid
from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.laws.riccati import RiccatiLaw
from torchdnn.linalg.matrices import as_matrix
from torchdnn.sim.component import Component, Signals, StateDict

#: Book 10.15 with the ch. 10 constants: sigma(x) = 2 / (1 + e^{-2x}) - 0.5.
BOOK_SIGMOID = {"a": 2.0, "b": 2.0, "c": 0.5}
#: book 10.4: eta of 10.24 ("eta = 0.1", printed with Rc = 0.05 I)
BOOK_ETA = 0.1

#: Controller choices the book leaves open or contradicts (numbered; the plant's are in
#: :data:`torchdnn.plants.distillation.RECONSTRUCTION`).
CONTROLLER_RECONSTRUCTION = {
    "C1 identifier A": "A = -2.8 I: the book gives only P = 0.84 I from 10.19 (R = I, Q = "
                       "4 I); p^2 - 2 a p + 4 = 0 gives a = 2.8",
    "C2 W1(0)": "diagonal, y_hat' = 0 at the start (equilibrium_identifier); book: none",
    "C3 W2(0)": "sign-informed from the open-loop step gains (step_gain_W2); the book's "
                "I has the wrong signs (W2_init=book stops at t ~ 43 s)",
    "C4 learning gain": "B = 0.05 I (the book gives none)",
    "C5 learning law": "the simple law of 10.3 (W1' = -B D sigma^T, W2' = -B D u^T); the "
                       "10.4 text names 6.45",
    "C6 controller R": "10.24 defines R = Rc / (1 + 1/eta), eta = 0.1: R^-1 = 11 Rc^-1 "
                       "(ColumnLocalOptimal's default, column-control --set eta=0.1); with "
                       "it the neuro loop of the reachable schedule turns infeasible (D < 0) at "
                       "the 20000 s set-point change, so column-control uses R = Rc (eta = "
                       "0, ours)",
    "C7 input limits": "u saturated to 0.5..30 mol/s (the book's law has none)",
    "C8 reference": "steps smoothed by sigmoids (200 s; the book's 10.21 suggests it); "
                    "the reference starts at the measured outputs after a 6000 s open-loop "
                    "start-up at R_L = R_V = 6 mol/s",
    "C9 PI baseline": "decentralised LV PI with anti-windup, ours (the book has none)",
}


def column_identifier(y0, *, A: float = -2.8, W1=None, W2=None) -> DNNIdentifier:
    """The DNN identifier 10.14 on the two column outputs (n = m = 2), ``W2(0) = I``.

    ``y0`` (2,): initial ``y_hat`` (the measured outputs at t = 0)."""
    return DNNIdentifier(2, 2, A=A, sigma=Sigmoid(**BOOK_SIGMOID), phi=Sigmoid(**BOOK_SIGMOID),
                         input_mode="phi", W1=W1, W2=W2 if W2 is not None else torch.eye(2),
                         x_hat0=y0, dtype=torch.float64)


def equilibrium_identifier(y0, u0, *, A: float = -2.8, W2=None) -> DNNIdentifier:
    """:func:`column_identifier` with ``W1(0) = diag(w)`` chosen so that ``y_hat' = 0`` at
    ``(y0, u0)``: ``w = (-A y0 - W2 phi(y0) u0) / sigma(y0)`` (the book gives no W1(0);
    ``W1(0) = 0`` makes ``y_hat`` jump to ``phi u / 2.8`` ~ 1.5 at once)."""
    y0 = torch.as_tensor(y0, dtype=torch.float64)
    u0 = torch.as_tensor(u0, dtype=torch.float64)
    W2_0 = torch.eye(2, dtype=torch.float64) if W2 is None else \
        torch.as_tensor(W2, dtype=torch.float64)
    probe = column_identifier(y0, A=A, W2=W2_0)
    w = (-A * y0 - W2_0 @ (probe.phi(y0) * u0)) / probe.sigma(y0)
    return column_identifier(y0, A=A, W1=torch.diag(w), W2=W2_0)


class ColumnLearningLaw(RiccatiLaw):
    """Book ch. 10 law ``W1' = -B D sigma(y_hat)^T``, ``W2' = -B D u^T`` (``D = y_hat - y``).

    ``gain``: ``B = diag(b)`` (2,) or scalar (1/s per unit error). ``regressor``:
    ``"u"`` (the book's ``u^T``) or ``"phi_u"`` (the gradient form ``(phi(y_hat) u)^T`` of
    :class:`RiccatiLaw`). Inputs ``x_hat`` (y_hat), ``x`` (the plant outputs y), ``u``.
    """

    def __init__(self, identifier: DNNIdentifier, *, gain=1.0, regressor: str = "u"):
        if regressor not in ("u", "phi_u"):
            raise ValueError(f"regressor: expected 'u' or 'phi_u', got {regressor!r}")
        Bm = as_matrix("gain", gain, identifier.n)
        if not bool((torch.diag(Bm) > 0).all()) or bool((Bm - torch.diag(torch.diag(Bm))).any()):
            raise ValueError(f"gain: expected a positive scalar or diagonal, got {gain}")
        super().__init__(identifier, K1=1.0, K2=1.0, P=Bm)
        self.regressor = regressor

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        out = super().derivatives(t, state, inputs)
        if self.regressor == "u":
            D = inputs["x_hat"] - inputs["x"]
            BD = D @ self.P.to(D.dtype).T
            u = inputs["u"].expand(D.shape[0], -1)
            out["W2"] = -BD.unsqueeze(-1) * u.unsqueeze(-2)
        return out


class ColumnLocalOptimal(Component):
    """Local optimal part of the column controller (book 10.25):
    ``u* = -R^{-1} phi(y_hat)^T W2^T P_c D*``, ``D* = y - y*``, ``R = Rc / (1 + 1/eta)``
    (10.24; module docstring), ``eta > 0`` or ``None`` (``R = Rc``).

    ``phi(y_hat) = diag(phi_j(y_hat_j))``, so ``phi^T W2^T = (W2 phi)^T = G^T``: the
    tracking error is fed back through the transpose of the identified input gain.
    Inputs ``x_hat`` (y_hat), ``W2``, ``y``, ``y_ref``; output ``u_star`` (2,).
    """

    input_names = ("x_hat", "W2", "y", "y_ref")
    output_names = ("u_star",)

    def __init__(self, identifier: DNNIdentifier, *, Rc=0.05, P_c=0.84,
                 eta: float | None = BOOK_ETA):
        super().__init__()
        self.identifier = identifier
        Rc_ = as_matrix("Rc", Rc, identifier.m)
        if bool((torch.linalg.eigvalsh(0.5 * (Rc_ + Rc_.T)) <= 0).any()):
            raise ValueError("Rc: expected symmetric positive definite")
        if eta is not None and not (math.isfinite(eta) and eta > 0):
            raise ValueError(f"eta: expected > 0 (10.24) or None (R = Rc), got {eta}")
        scale = 1.0 if eta is None else 1.0 + 1.0 / eta  # R^-1 = (1 + 1/eta) Rc^-1
        self.eta = eta
        self.register_buffer("R_inv", scale * torch.linalg.inv(Rc_))
        self.register_buffer("P_c", as_matrix("P_c", P_c, identifier.n))

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        y_hat = inputs["x_hat"]
        D = inputs["y"] - inputs["y_ref"]
        W2 = inputs["W2"]
        G = W2 * self.identifier.phi(y_hat).unsqueeze(-2)  # (B, 2, 2) = W2 diag(phi)
        PD = D @ self.P_c.to(D.dtype).T
        v = (G.transpose(-1, -2) @ PD.unsqueeze(-1)).squeeze(-1)
        return {"u_star": -(v @ self.R_inv.to(D.dtype).T)}


class InputSum(Component):
    """``u = sat(u1 + u_star)`` (the column controller's two parts, book 6.8 / 10.25),
    saturated to the actuator range ``u_min <= u <= u_max`` (mol/s, per input) when
    limits are given (our addition: the book's law has no limits, and without them it
    drives R_L or R_V through zero chasing an unreachable set point; a real reflux or
    boil-up valve saturates). The identifier and its learning law see the saturated
    ``u``, the one the column gets. ``None``: no limit (the book's form)."""

    input_names = ("u1", "u_star")
    output_names = ("u",)

    def __init__(self, u_min=None, u_max=None):
        super().__init__()
        for name, v in (("u_min", u_min), ("u_max", u_max)):
            t = None if v is None else torch.as_tensor(v, dtype=torch.float64)
            if t is not None and (t.shape != (2,) or not bool(torch.isfinite(t).all())):
                raise ValueError(f"{name}: expected 2 finite values (mol/s) or None, got {v}")
            self.register_buffer(name, t)
        if u_min is not None and u_max is not None and bool((self.u_min >= self.u_max).any()):
            raise ValueError(f"u_min, u_max: expected u_min < u_max, got {u_min}, {u_max}")

    def outputs(self, t, state, inputs):
        u = inputs["u1"] + inputs["u_star"]
        if self.u_min is not None:
            u = torch.maximum(u, self.u_min.to(u))
        if self.u_max is not None:
            u = torch.minimum(u, self.u_max.to(u))
        return {"u": u}


def step_gain_W2(K, y0, *, A: float = -2.8) -> Tensor:
    """Sign-informed ``W2(0)`` (2, 2) from open-loop step gains (our choice; the book's
    ``W2(0) = I`` has the wrong sign pattern for this column).

    ``K`` (2, 2): measured steady step gains ``dy_i / du_j`` (mole fraction per mol/s),
    rows ``y = (x_{15,5}, x_{1,1})``, columns ``u = (R_L, R_V)``. The identifier 10.14
    ``y_hat' = A y_hat + W1 sigma + W2 diag(phi(y_hat)) u`` has, at an equilibrium and
    neglecting the slopes of ``sigma`` and ``phi``, the static gain
    ``dy/du = -A^{-1} W2 diag(phi(y0))``; equating it to ``K``:
    ``W2(0) = -A K diag(phi(y0))^{-1}`` (``A = a I``, scalar). Why the sign matters:
    ``W2' = -B D u^T`` moves every column of ``W2`` along the same vector ``B D`` and, with
    both inputs positive, cannot flip the sign of one entry without the others; ``I``
    claims that more reflux enriches the bottom in comp. 5, the opposite of the column
    (more R_L at fixed R_V lowers the cut D/F: x_{1,1} up, x_{15,5} down)."""
    K = torch.as_tensor(K, dtype=torch.float64)
    y0 = torch.as_tensor(y0, dtype=torch.float64)
    if K.shape != (2, 2) or not bool(torch.isfinite(K).all()):
        raise ValueError(f"K: expected a finite (2, 2) step-gain matrix, got {K.tolist()}")
    if y0.shape != (2,):
        raise ValueError(f"y0: expected (2,) = (x155, x11), got {tuple(y0.shape)}")
    if not A < 0:
        raise ValueError(f"A: expected a negative scalar (A = a I, a < 0), got {A}")
    phi = Sigmoid(**BOOK_SIGMOID)(y0)
    return -A * K / phi.unsqueeze(0)


class DecentralisedPI(Component):
    """Two SISO PI loops (LV configuration): ``R_L`` on the top ``x_{1,1}``, ``R_V`` on the
    bottom ``x_{15,5}``.

    ``u = u0 + Kp e + Ki int e`` per loop, ``e = y* - y`` with the pairing
    ``e_top = x11* - x11 -> R_L`` (more reflux purifies the top) and
    ``e_bot = x155* - x155 -> R_V`` (more boil-up purifies the bottom). ``y`` is the column
    output ``(x_{15,5}, x_{1,1})``, ``y_ref`` in the same order. ``u0`` (2,) the operating
    point (R_L, R_V); ``Kp``, ``Ki`` (2,) ordered (R_L loop, R_V loop), mol/s per mole
    fraction and per (mole fraction s). State ``integral`` (2,); output ``u``.
    """

    input_names = ("y", "y_ref")
    output_names = ("u",)
    state_shapes = {"integral": (2,)}
    feedthrough = ("y", "y_ref")

    def __init__(self, *, u0=(4.0, 3.5), Kp=(20.0, 20.0), Ki=(0.02, 0.02),
                 u_min=(0.5, 0.5), u_max=(30.0, 30.0)):
        super().__init__()
        for name, v in (("Kp", Kp), ("Ki", Ki), ("u_min", u_min), ("u_max", u_max)):
            t = torch.as_tensor(v, dtype=torch.float64)
            if t.shape != (2,) or (t < 0).any():
                raise ValueError(f"{name}: expected 2 non-negative values, got {v}")
            self.register_buffer(name, t)
        if bool((self.u_min >= self.u_max).any()):
            raise ValueError(f"u_min, u_max: expected u_min < u_max, got {u_min}, {u_max}")
        self.register_buffer("u0", torch.as_tensor(u0, dtype=torch.float64).reshape(2))

    def error(self, inputs: Signals) -> Tensor:
        e = inputs["y_ref"] - inputs["y"]     # (x155, x11) order
        return torch.stack([e[..., 1], e[..., 0]], -1)  # (top -> R_L, bottom -> R_V)

    def _raw(self, state, e):
        d = e.dtype
        return self.u0.to(d) + self.Kp.to(d) * e + self.Ki.to(d) * state["integral"]

    def outputs(self, t, state, inputs):
        """``u = clamp(u0 + Kp e + Ki int e, u_min, u_max)`` (the controller's own input
        limits, mol/s; the plant itself never clips)."""
        e = self.error(inputs)
        return {"u": torch.minimum(torch.maximum(self._raw(state, e), self.u_min.to(e)),
                                   self.u_max.to(e))}

    def derivatives(self, t, state, inputs):
        """Back-calculation anti-windup: ``int' = e + (u - u_raw) / Kp`` (tracking time
        ``Kp / Ki`` = the integral time), continuous in the state, unlike conditional
        integration, whose switching makes LSODA crawl along a limit."""
        e = self.error(inputs)
        raw = self._raw(state, e)
        u = torch.minimum(torch.maximum(raw, self.u_min.to(e)), self.u_max.to(e))
        kp = self.Kp.to(e).clamp_min(torch.finfo(e.dtype).tiny)
        return {"integral": (e + (u - raw) / kp).expand_as(state["integral"])}
