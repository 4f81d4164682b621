r"""DNN observer with a Luenberger and a delay term (book 6.36, Remark 6.4-6.5).

    x_hat' = A x_hat + W1 sigma(V1 x_hat) + W2 (phi(V2 x_hat) * u)
             + L1 (y - y_hat) + (L2 / h) [(y_t - y_{t-h}) - (y_hat_t - y_hat_{t-h})],
    y_hat = C x_hat,   y = C x + xi          (book 6.29, measured output with noise xi).

Shapes: ``x_hat`` (n,), ``y`` (p,), ``C`` (p, n), ``L1, L2`` (n, p), ``h > 0`` (s).
Single layer (Remark 6.4): no hidden weights, ``V1 = V2 = I`` (``sigma`` acts on ``x_hat``
elementwise, ``W1`` (n, n)); multilayer (``k`` hidden units): ``V1`` (k, n), ``W1`` (n, k),
``V2`` (m, n), ``W2`` (n, m). ``L2 = 0`` is the plain Luenberger DNN observer (no delay).

How the delayed output is read (the simulator keeps a history only of *state* signals):
the measured output ``y = C x + xi`` is an algebraic signal, so the observer does not
read ``y`` itself. It reads the plant state ``x`` and applies the known ``C`` itself, and it
reads the noise ``xi`` as the state of a :class:`MeasurementNoise` component (a bounded,
band-limited noise carried as a state). Both are then delayed by the loop's history buffer,
``y_{t-h} = C x_{t-h} + xi_{t-h}``, exactly the output the sensor delivered at ``t - h``.
The observer's own past ``x_hat_{t-h}`` is read the same way: wire its input ``x_hat`` to
its own state (``"obs.x_hat": "obs.x_hat"``; :func:`observer_wiring` does all of it).
The observer never uses ``x`` other than through ``C x``. Sign convention: the output error
passed to the learning law is ``e = y_hat - y = C Delta - xi`` with ``Delta = x_hat - x``
(book 6.38-6.39).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from torchdnn.identifiers.activations import Sigmoid, make_activation
from torchdnn.identifiers.base import (
    Identifier,
    hurwitz_matrix,
    init_weight,
    initial_vector,
    input_matrix_of,
)
from torchdnn.linalg.matrices import matvec
from torchdnn.sim.component import Component, Signals, StateDict
from torchdnn.validation import finite_tensor


def output_matrix(C, n: int) -> Tensor:
    """``C`` as a (p, n) float64 matrix (a (n,) vector is one output row)."""
    C_ = finite_tensor("C", torch.as_tensor(C, dtype=torch.float64))
    if C_.dim() == 1:
        C_ = C_.unsqueeze(0)
    if C_.dim() != 2 or C_.shape[1] != n or C_.shape[0] < 1:
        raise ValueError(f"C: expected shape (p, {n}) (p outputs of the n = {n} states), "
                         f"got {tuple(torch.as_tensor(C).shape)}")
    return C_


def gain_matrix(name: str, value, n: int, p: int) -> Tensor:
    """An observer gain (n, p): ``None`` -> zeros, a scalar ``l`` -> ``l C^T``-shaped
    ``l * eye(n, p)``, a (n,) vector for ``p = 1``, or the (n, p) matrix; finite values
    only."""
    if value is None:
        return torch.zeros(n, p, dtype=torch.float64)
    v = torch.as_tensor(value, dtype=torch.float64)
    if not bool(torch.isfinite(v).all()):  # a NaN would silently turn its term off
        raise ValueError(f"{name}: expected finite gains, got {v.tolist()}")
    if v.dim() == 0:
        return v * torch.eye(n, p, dtype=torch.float64)
    if v.shape == (n,) and p == 1:
        return v.reshape(n, 1).clone()
    if v.shape == (n, p):
        return v.clone()
    raise ValueError(f"{name}: expected a scalar, ({n},) for one output, or ({n}, {p}), "
                     f"got {tuple(v.shape)}")


class MeasurementNoise(Component):
    """Bounded measurement noise carried as a state (so its past can be delayed).

    ``xi' = (r(t) - xi) / T_f`` with ``r`` an input signal (e.g. a
    :class:`~torchdnn.sim.signals.RandomSteps` in ``[-d, d]``) and ``xi(0) = 0``: ``xi``
    is a convex combination of past values of ``r``, hence ``|xi_i| <= max |r_i| = d``
    (book A6.2: bounded disturbance ``xi_2``). ``T_f`` (s) sets its bandwidth. State ``xi``
    (p,); input ``r``.
    """

    input_names = ("r",)

    def __init__(self, p: int, T_f: float = 0.02):
        super().__init__()
        if p < 1:
            raise ValueError(f"p: expected >= 1 outputs, got {p}")
        if not T_f > 0:
            raise ValueError(f"T_f: expected a positive filter time constant (s), got {T_f}")
        self.p, self.T_f = int(p), float(T_f)
        self.state_shapes = {"xi": (self.p,)}

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        xi = state["xi"]
        return {"xi": (inputs["r"].expand_as(xi) - xi) / self.T_f}


class DNNObserver(Identifier):
    """The DNN observer (book 6.36) as a loop component; see the module docstring.

    Arguments: ``n`` states, ``C`` (p, n), ``m`` inputs; ``A`` (n, n) Hurwitz (scalar or
    vector accepted); ``L1``, ``L2`` (n, p) gains (default 0); ``h`` (s) the delay of the
    second-order term, needed (``> 0``) when ``L2 != 0``; ``k`` hidden units (``None``:
    single layer, ``V = I``); ``sigma``, ``phi`` activations (default ``tanh``-like
    ``2/(1+e^{-2x}) - 1``: book 6.40 needs ``sigma(0) = 0``); ``input_mode`` ``"phi"``
    (``W2 (phi(V2 x_hat) * u)``, m = n for the single layer), ``"direct"`` (known ``B u``)
    or ``"none"``; initial weights ``W1, W2, V1, V2`` (the nominal ``W*`` of 6.41);
    ``x_hat0`` (n,); ``noise``: whether an input ``xi`` (a :class:`MeasurementNoise`
    state) is added to ``C x``.

    State ``x_hat`` (n,). Inputs ``x`` (plant state), ``x_hat`` (its own state, for the
    delayed ``y_hat``), ``xi`` (if ``noise``), ``u`` (zero when unwired) and the weights
    (unwired: the module's own parameters). Outputs ``y = C x + xi``, ``y_hat = C x_hat``,
    ``e = y_hat - y`` and, when ``P`` (n, n) SPD is given (e.g. ``observer_riccati(...).P``),
    ``V = Delta^T P Delta``: the Lyapunov function of the observer with fixed weights
    ``W = W*`` and ``L2 = 0`` (the proof of 6.43 without the weight terms; a monitoring
    output, it uses the plant state). With learning or ``L2 != 0`` the full function of
    Theorem 6.1 is the ``V`` output of :class:`~torchdnn.observers.law.ObserverLaw`.

    Ours (not in 6.36), for the chain form of :mod:`torchdnn.observers.chain`: ``Ly`` (n, p)
    adds ``+ Ly y`` (the measured output as a known input; with ``A = A0 - Ly C`` the
    observer is ``A0 x_hat + Ly (y - y_hat) + ...``); ``network_rows`` (state indices) are
    the rows whose output-layer weights learn (default all; the others stay at ``W1(0)``).
    """

    C: Tensor
    A: Tensor
    L1: Tensor
    L2: Tensor
    Ly: Tensor
    row_mask: Tensor
    x_hat0: Tensor
    B: Tensor
    P: Tensor | None

    series_parallel = False  # the network reads x_hat (Identifier convention)

    def __init__(self, n: int, C, m: int = 0, *, A=-1.0, L1=None, L2=None,
                 h: float | None = None, k: int | None = None,
                 sigma: nn.Module | str | dict | None = None,
                 phi: nn.Module | str | dict | None = None, input_mode: str = "phi",
                 input_matrix=None, W1=None, W2=None, V1=None, V2=None, x_hat0=None,
                 noise: bool = False, P=None, Ly=None, network_rows=None):
        super().__init__()
        if n < 1:
            raise ValueError(f"n: expected >= 1, got {n}")
        if input_mode not in ("phi", "direct", "none"):
            raise ValueError(f"input_mode: expected 'phi', 'direct' or 'none', got {input_mode!r}")
        if input_mode == "none":
            m = 0
        elif m < 1:
            raise ValueError(f"m: input_mode={input_mode!r} needs m >= 1 inputs")
        self.multilayer = k is not None
        if input_mode == "phi" and not self.multilayer and m != n:
            raise ValueError(f"m: the single-layer input term diag(phi(x_hat)) u needs m = n = "
                             f"{n}, got m={m}")
        self.n, self.m, self.input_mode = int(n), int(m), input_mode
        self.register_buffer("C", output_matrix(C, n))
        p = self.p = self.C.shape[0]
        self.register_buffer("A", hurwitz_matrix(A, n))
        self.register_buffer("L1", gain_matrix("L1", L1, n, p))
        self.register_buffer("L2", gain_matrix("L2", L2, n, p))
        self.register_buffer("Ly", gain_matrix("Ly", Ly, n, p))
        self.output_feedforward = bool(self.Ly.abs().max() > 0)
        self.delay_term = bool(self.L2.abs().max() > 0)
        if h is not None:
            h = float(h)
            if not h > 0:
                raise ValueError(f"h: expected a positive delay (s), got {h}")
        elif self.delay_term:
            raise ValueError("h: the delay term (L2 != 0) needs a delay h > 0 (s)")
        self.h = h
        self.sigma = make_activation(sigma if sigma is not None else Sigmoid(2.0, 2.0, 1.0))
        self.phi = make_activation(phi if phi is not None else Sigmoid(2.0, 2.0, 1.0))
        kk = n if k is None else int(k)
        if kk < 1:
            raise ValueError(f"k: expected >= 1 hidden units, got {k}")
        self.k = kk
        self.W1 = nn.Parameter(init_weight("W1", W1, (n, kk)))
        self.W2 = self.V1 = self.V2 = None
        names = ["W1"]
        if self.multilayer:
            self.V1 = nn.Parameter(init_weight("V1", V1, (kk, n), eye=True))
            names.append("V1")
        if input_mode == "phi":
            self.W2 = nn.Parameter(init_weight("W2", W2, (n, m), eye=True))
            names.append("W2")
            if self.multilayer:
                self.V2 = nn.Parameter(init_weight("V2", V2, (m, n), eye=True))
                names.append("V2")
        if input_mode == "direct":
            self.register_buffer("B", input_matrix_of(input_matrix, n, m))
        self.weight_names = tuple(names)
        rows = torch.zeros(n, dtype=torch.float64)
        if network_rows is None:
            rows[:] = 1.0
        else:
            idx = [int(i) for i in network_rows]
            if not idx or any(i < 0 or i >= n for i in idx) or len(set(idx)) != len(idx):
                raise ValueError(f"network_rows: expected distinct state indices in [0, {n}), "
                                 f"got {network_rows}")
            rows[idx] = 1.0
        # (n, 1): rows of W1, W2 that learn; the others stay at their initial values
        self.register_buffer("row_mask", rows.unsqueeze(-1))
        self.register_buffer("x_hat0", initial_vector("x_hat0", x_hat0, n))
        self.noise = bool(noise)
        self.state_shapes = {"x_hat": (n,)}
        ins = ["x", "x_hat"] + (["xi"] if self.noise else []) + (["u"] if m else [])
        self.input_names = tuple(ins + names)
        self.output_names = ("y", "y_hat", "e")
        if P is not None:
            from torchdnn.linalg.matrices import as_matrix

            P_ = as_matrix("P", P, n)
            if not torch.allclose(P_, P_.T) or bool((torch.linalg.eigvalsh(P_) <= 0).any()):
                raise ValueError("P: expected a symmetric positive definite (n, n) matrix")
            self.register_buffer("P", P_)
            self.output_names = ("y", "y_hat", "e", "V")
        else:
            self.P = None
        self.feedthrough = ("x", "xi") if self.noise else ("x",)
        if self.delay_term:
            assert self.h is not None  # checked above: the delay term needs h
            self.delays = {"x": self.h, "x_hat": self.h} | ({"xi": self.h} if self.noise else {})  # type: ignore[dict-item]  # floats
        else:
            self.delays = {}

    # the observer reads the plant state and weights besides (x_hat, u): called as any
    # component, ``obs(t, {"x_hat": ...}, {"x": ..., "u": ...})`` -> (derivatives, outputs
    # ``y``, ``y_hat``, ``e``)
    forward = Component.forward  # type: ignore[assignment]  # the component call, above

    # -- checks -------------------------------------------------------------------------
    def check_step(self, dt: float) -> None:
        """Raise if the delay ``h`` is shorter than one integration step ``dt`` (s)."""
        if self.delay_term and self.h < dt * (1 - 1e-9):  # type: ignore[operator]  # h: a float
            raise ValueError(f"h={self.h}: the delay of the L2 term is shorter than one step "
                             f"dt={dt} s; choose h >= dt")

    # -- pieces the learning law reuses -----------------------------------------------------
    def hidden(self, x_hat: Tensor, V1: Tensor | None) -> Tensor:
        """``V1 x_hat`` (B, k) (``x_hat`` itself for the single layer)."""
        return x_hat if V1 is None else matvec(V1, x_hat)

    def input_hidden(self, x_hat: Tensor, V2: Tensor | None) -> Tensor:
        return x_hat if V2 is None else matvec(V2, x_hat)

    def output(self, x: Tensor, xi: Tensor | None) -> Tensor:
        """Measured ``y = C x + xi`` (B, p)."""
        y = matvec(self.C.to(x.dtype), x)
        return y if xi is None else y + xi

    def vector_field(self, x_hat: Tensor, u: Tensor | None, W: dict[str, Tensor]  # type: ignore[override]  # the weights W, not x
                     ) -> Tensor:
        """The network part ``A x_hat + W1 sigma(V1 x_hat) + input term`` (B, n)."""
        out = matvec(self.A.to(x_hat.dtype), x_hat) + matvec(
            W["W1"], self.sigma(self.hidden(x_hat, W.get("V1"))))
        if self.input_mode == "phi":
            out = out + matvec(W["W2"], self.phi(self.input_hidden(x_hat, W.get("V2"))) * u)
        elif self.input_mode == "direct":
            assert u is not None  # m >= 1: u is an input (zero when unwired)
            out = out + matvec(self.B.to(u.dtype), u)
        return out

    # -- Component (initial state and unwired u / weights from Identifier) -------------------
    def default_input(self, name, batch, dtype, device) -> Tensor:
        # unwired weights are constants of the loop: ObserverLaw learns them as states
        return super().default_input(name, batch, dtype, device).detach()

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        y = self.output(inputs["x"], inputs.get("xi"))
        y_hat = matvec(self.C.to(y.dtype), state["x_hat"])
        out = {"y": y, "y_hat": y_hat, "e": y_hat - y}
        if self.P is not None:
            D = state["x_hat"] - inputs["x"]
            out["V"] = (matvec(self.P.to(D.dtype), D) * D).sum(-1)
        return out

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        x_hat = state["x_hat"]
        C = self.C.to(x_hat.dtype)
        y = self.output(inputs["x"], inputs.get("xi"))
        W = {k: inputs[k] for k in self.weight_names}
        dx = self.vector_field(x_hat, inputs.get("u"), W) + matvec(
            self.L1.to(x_hat.dtype), y - matvec(C, x_hat))
        if self.output_feedforward:
            dx = dx + matvec(self.Ly.to(x_hat.dtype), y)
        if self.delay_term:
            assert self.h is not None  # the delay term needs h (__init__)
            xi_h = inputs.delayed("xi", self.h) if self.noise else None
            y_h = self.output(inputs.delayed("x", self.h), xi_h)
            y_hat_h = matvec(C, inputs.delayed("x_hat", self.h))
            innov = (y - y_h) - (matvec(C, x_hat) - y_hat_h)
            dx = dx + matvec(self.L2.to(x_hat.dtype), innov) / self.h
        return {"x_hat": dx}


def observer_wiring(obs: str = "obs", plant: str = "plant", *, noise: str | None = None,
                    u: str | None = None, law: str | None = None,
                    weights: tuple[str, ...] = ()) -> dict[str, str]:
    """Wiring of a :class:`DNNObserver` named ``obs``: plant state, its own state, the
    noise state ``noise`` (a :class:`MeasurementNoise` component name), the input signal
    ``u`` and, with a learning ``law`` (an :class:`~torchdnn.observers.law.ObserverLaw`),
    the weights both ways and the law's own Krasovskii integral ``Z``."""
    w = {f"{obs}.x": f"{plant}.x", f"{obs}.x_hat": f"{obs}.x_hat"}
    if noise is not None:
        w[f"{obs}.xi"] = f"{noise}.xi"
    if u is not None:
        w[f"{obs}.u"] = u
    if law is not None:
        for k in weights:
            w[f"{obs}.{k}"] = f"{law}.{k}"
        w |= {f"{law}.x_hat": f"{obs}.x_hat", f"{law}.e": f"{obs}.e",
              f"{law}.x": f"{plant}.x", f"{law}.Z": f"{law}.Z"}
        if u is not None:
            w[f"{law}.u"] = u
    return w


__all__ = ["DNNObserver", "MeasurementNoise", "observer_wiring", "output_matrix", "gain_matrix"]
