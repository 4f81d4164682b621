r"""Learning laws of the multilayer DNN with full state measurement (Yu & Poznyak).

``form="gradient"`` (default) is a plain gradient (backpropagation) law: the gradient of
``D^T P D`` back-propagated through the network, derived below. It is *not* book 6.45
specialised to ``C = I``: 6.45 adds robustness terms (with ``W - W(0)``) and uses the
nominal weights in the hidden-layer backpropagation. That law is ``form="robust"``
(see the end of this docstring and :mod:`torchdnn.observers.law` for the general ``C``).

Identifier ``x_hat' = A x_hat + W1 s(V1 z) + W2 (p(V2 z) * u)``, exact plant
``x' = A x + W1* s(V1* x) + W2* (p(V2* x) * u)``, ``D = x_hat - x``, tildes
``W~ = W - W*``, ``V~ = V - V*``, ``z = x_hat`` (parallel) or ``x`` (series-parallel).

Derivation. First-order expansion (Taylor in the hidden weights), with
``Ds = diag(s'(V1 z))``: ``s(V1 z) = s(V1* z) + Ds V~1 z + nu1``. Then

    W1 s(V1 z) - W1* s(V1* x)
      = W~1 s(V1 z) + W1* Ds V~1 z + W1* [s(V1* z) - s(V1* x)] + W1* nu1
      = W~1 s(V1 z) + W1 Ds V~1 z + W1* s~ + nu,

where ``W1* Ds V~1 z = W1 Ds V~1 z - W~1 Ds V~1 z`` and the second-order terms are
collected in ``nu``; ``s~ = s(V1* z) - s(V1* x)`` vanishes for series-parallel ``z = x``.
The input channel gives the same with ``Dp = diag(p'(V2 z) * u)``. So

    D' = A D + W~1 s + W1 Ds V~1 z + W~2 (p u) + W2 Dp V~2 z + W1* s~ + (..) + nu.

For ``V = D^T P D + sum_i tr(W~_i^T W~_i)/K_i + sum_i tr(V~_i^T V~_i)/L_i``,

    V' = D^T (A^T P + P A) D + 2 D^T P (W1* s~ + ... + nu)
         + 2 tr(W~1^T [P D s^T + W1'/K1]) + 2 tr(V~1^T [Ds W1^T P D z^T + V1'/L1])
         + (same for W2, V2),

using ``D^T P M y = tr(M^T P D y^T)``. Cancelling the cross terms gives the law

    W1' = -K1 P D s(V1 z)^T,              V1' = -L1 Ds W1^T P D z^T,
    W2' = -K2 P D (p(V2 z) * u)^T,        V2' = -L2 Dp W2^T P D z^T,

(the gradient of ``D^T P D`` back-propagated through the network) and
``V' = D^T (A^T P + P A) D + 2 D^T P (W* s~ + nu) <= -D^T Q0 D + O(|V~|^2 |D|)`` when
``P`` solves the Riccati equation ``A^T P + P A + P R P + Q = 0`` with ``R`` bounding the
``W* s~`` term (book 6.25) -- or simply the Lyapunov equation for series-parallel
identification. ``V`` is therefore non-increasing up to the second-order residual.

Robust form (book 6.45 with ``C = I``, no output noise, no ``P2`` state term): with
``C+ = N_delta = I / (1 + delta)`` the output error is ``e = D`` and ``C+ e = D / (1 + delta)``;
nominal weights ``W* = W(0)``, ``V* = V(0)``; ``M = (delta Lam3 + Lam_xi^-1) / (1 + delta)^2``
(``M`` given directly, default ``(delta + 1) / (1 + delta)^2 I``):

    W1' = -K1 [P C+ e s^T + 1/2 P M P W~1 s s^T],
    V1' = -L1 [Ds W1*^T P C+ e z^T + 1/2 Ds W1*^T P M P W1* Ds V~1 z z^T + l1/2 V~1 z z^T],

and the same for ``W2, V2`` with ``pu = p(V2 z) * u``, ``Dp = diag(p'(V2 z) * u)``. The extra
terms are the "robustness" terms of Remark 6.6 (a leakage towards ``W(0)`` weighted by the
excitation), so the weights stay bounded under bounded unmodelled dynamics; with
``W_star = W(0)`` (exact nominal weights) the Lyapunov function ``V`` decreases like the
gradient law's.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.identifiers.activations import activation_derivative as act_grad
from torchdnn.identifiers.multilayer import MultilayerDNN
from torchdnn.laws.base import LearningLaw
from torchdnn.linalg.matrices import as_matrix
from torchdnn.sim.component import Signals, StateDict
from torchdnn.validation import positive


class MultilayerLaw(LearningLaw):
    """On-line law for a :class:`MultilayerDNN` (module docstring: derivation).

    ``P`` given (n, n) SPD, or solved from ``R``, ``Q`` by ``solve_riccati``.
    Gains ``K1, L1`` (and ``K2, L2`` for ``input_mode='phi'``) positive scalars.
    States: the weights ``W1, V1 (, W2, V2)``, initialised from the identifier's
    parameters. Inputs ``x_hat``, ``x``, ``u``. Outputs ``V_D = D^T P D`` and, given
    ``W_star`` (dict of the true ``W1, V1, ...``), the Lyapunov function ``V``.
    """

    identifier: MultilayerDNN

    P: Tensor
    M: Tensor

    def __init__(self, identifier: MultilayerDNN, *, K1: float = 1.0, L1: float = 1.0,
                 K2: float = 1.0, L2: float = 1.0, P=None, R=None, Q=None,
                 W_star: dict[str, Tensor] | None = None, form: str = "gradient",
                 delta: float = 0.01, M=None, l1: float = 0.0, l2: float = 0.0):
        super().__init__()
        if form not in ("gradient", "robust"):
            raise ValueError(f"form: expected 'gradient' or 'robust' (book 6.45, C = I), "
                             f"got {form!r}")
        self.form = form
        self.delta = positive("delta", delta)
        if l1 < 0 or l2 < 0:
            raise ValueError(f"l1, l2: expected >= 0, got {l1}, {l2}")
        self.l1, self.l2 = float(l1), float(l2)
        if not isinstance(identifier, MultilayerDNN):
            raise TypeError(f"identifier: expected a MultilayerDNN, got {type(identifier)}")
        self.declare_weights(identifier, identifier.weight_names)
        n = identifier.n
        self.gains = {"W1": positive("K1", K1), "V1": positive("L1", L1),
                      "W2": positive("K2", K2), "V2": positive("L2", L2)}
        if P is None:
            from torchdnn.linalg import solve_riccati

            P_ = solve_riccati(identifier.A, as_matrix("R", 1.0 if R is None else R, n),
                               as_matrix("Q", 1.0 if Q is None else Q, n))
        else:
            P_ = as_matrix("P", P, n)
            if not torch.allclose(P_, P_.T) or bool((torch.linalg.eigvalsh(P_) <= 0).any()):
                raise ValueError("P: expected a symmetric positive definite matrix")
        self.register_buffer("P", P_)
        M_ = as_matrix("M", (1.0 + self.delta) / (1.0 + self.delta) ** 2 if M is None else M, n)
        self.register_buffer("M", M_)
        for k in self.weight_names:  # nominal weights W(0) of the robust form
            self.register_buffer(f"{k}_0", getattr(identifier, k).detach().clone())
        self.feedthrough = ("x_hat", "x")
        self.W_star = {}
        for k, v in (W_star or {}).items():
            if k not in self.state_shapes:
                raise ValueError(f"W_star: {k!r} is not a weight; weights are {self.weight_names}")
            v = torch.as_tensor(v, dtype=torch.float64)
            if tuple(v.shape) != self.state_shapes[k]:
                raise ValueError(f"W_star[{k!r}]: expected shape {self.state_shapes[k]}, "
                                 f"got {tuple(v.shape)}")
            self.W_star[k] = v
        self.output_names = ("V_D",) + (("V",) if self.W_star else ())

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        if self.form == "robust":
            return self._robust(state, inputs)
        ident = self.identifier
        x_hat, x = inputs["x_hat"], inputs["x"]
        z = ident._z(x_hat, x)
        PD = (x_hat - x) @ self.P.to(x_hat.dtype)  # (B, n), P symmetric
        W1, V1 = state["W1"], state["V1"]
        h1 = ident.hidden(x_hat, x, V1)
        s = ident.sigma(h1)
        back1 = act_grad(ident.sigma, h1) * (W1.transpose(-1, -2) @ PD.unsqueeze(-1))[..., 0]
        out = {"W1": -self.gains["W1"] * PD.unsqueeze(-1) * s.unsqueeze(-2),
               "V1": -self.gains["V1"] * back1.unsqueeze(-1) * z.unsqueeze(-2)}
        if "W2" in self.weight_names:
            u = inputs["u"]
            W2, V2 = state["W2"], state["V2"]
            h2 = ident.input_hidden(x_hat, x, V2)
            pu = ident.phi(h2) * u
            back2 = act_grad(ident.phi, h2) * u * \
                (W2.transpose(-1, -2) @ PD.unsqueeze(-1))[..., 0]
            out["W2"] = -self.gains["W2"] * PD.unsqueeze(-1) * pu.unsqueeze(-2)
            out["V2"] = -self.gains["V2"] * back2.unsqueeze(-1) * z.unsqueeze(-2)
        return out

    def _robust(self, state: StateDict, inputs: Signals) -> StateDict:
        """Book 6.45 with ``C = I`` (module docstring, robust form)."""
        ident = self.identifier
        x_hat, x = inputs["x_hat"], inputs["x"]
        dt = x_hat.dtype
        z = ident._z(x_hat, x)
        P = self.P.to(dt)
        PCe = (x_hat - x) @ P / (1.0 + self.delta)  # P C+ e (B, n), P symmetric
        PMP = P @ self.M.to(dt) @ P
        zz = z.unsqueeze(-1) * z.unsqueeze(-2)
        out: StateDict = {}
        layers: list[tuple] = [("W1", "V1", ident.hidden, ident.sigma, None, self.l1)]
        if "W2" in self.weight_names:
            layers.append(("W2", "V2", ident.input_hidden, ident.phi, inputs["u"], self.l2))
        for wn, vn, hidden, act, u, lip in layers:
            h = hidden(x_hat, x, state[vn])
            f = act(h) if u is None else act(h) * u
            Wt = state[wn] - getattr(self, f"{wn}_0").to(dt)
            gW = PCe.unsqueeze(-1) * f.unsqueeze(-2) + 0.5 * PMP @ (
                (Wt @ f.unsqueeze(-1)) * f.unsqueeze(-2))
            out[wn] = -self.gains[wn] * gW
            D = act_grad(act, h) if u is None else act_grad(act, h) * u
            W0 = getattr(self, f"{wn}_0").to(dt)
            Vt = state[vn] - getattr(self, f"{vn}_0").to(dt)
            back = D * (PCe @ W0)  # Ds W*^T P C+ e (B, k)
            WD = W0 * D.unsqueeze(-2)  # W* Ds (B, n, k)
            gV = back.unsqueeze(-1) * z.unsqueeze(-2) + 0.5 * (
                WD.transpose(-1, -2) @ PMP @ WD @ Vt @ zz) + 0.5 * lip * Vt @ zz
            out[vn] = -self.gains[vn] * gV
        return out

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        D = inputs["x_hat"] - inputs["x"]
        VD = ((D @ self.P.to(D.dtype)) * D).sum(-1)
        out = {"V_D": VD}
        if self.W_star:
            V = VD
            for k, Ws in self.W_star.items():
                V = V + ((state[k] - Ws.to(D)) ** 2).sum((-2, -1)) / self.gains[k]
            out["V"] = V
        return out
