"""Continuous-time least squares with projection (book 9.30-9.32).

    Gamma' = -Gamma phi phi^T Gamma,    theta' = Proj[Gamma phi (y - phi^T theta)],
    Gamma(0) = diag(1 / eta),

``phi`` (p, q) regressor, ``y`` (q,) measurement of ``phi^T theta*``. ``Proj`` keeps
``theta >= 0`` (book: ``[.]_+``): a component of ``theta'`` that would push a component
already at (or below) zero further down is set to zero. Without projection the solution
is ``theta(t) = Gamma(t) (Gamma0^{-1} theta0 + int phi y)``,
``Gamma(t)^{-1} = Gamma0^{-1} + int phi phi^T`` (because ``(Gamma^{-1} theta)' = phi y``;
:func:`least_squares_closed_form`); with ``theta*`` known the Lyapunov function
``V = (theta - theta*)^T Gamma^{-1} (theta - theta*)`` is non-increasing for noise-free
``y`` (``V' = -|phi^T (theta - theta*)|^2``).

Book 9.31 (rate constants of N ozonation reactions) is N *separate* scalar problems,
``k_i' = Gamma_i (z_i - k_i phi_i) phi_i``, ``Gamma_i' = -Gamma_i^2 phi_i^2``: the matrix
regressor ``phi = diag(phi_1, ..., phi_N)`` (p = q = N) with a diagonal ``Gamma(0)`` keeps
``Gamma`` diagonal and gives exactly these equations (``RateRegressor`` in
``torchdnn.studies.ozonation.observer``). The minimised cost (9.30) is
``int_0^t |z_s - phi_s^T theta|^2 ds + (theta - theta0)^T Gamma0^{-1} (theta - theta0)``.
Scaling: ``eta`` has the units of ``phi^2 s``; scale ``phi`` to O(1) so that ``eta`` is a
sane number (the convergence level at time t is ``eta / (eta + int phi^2)``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.sim.component import Component, Signals, StateDict
from torchdnn.sim.shapes import static_shape


class LeastSquaresLaw(Component):
    """Generic LS estimator. States ``theta`` (p,), ``Gamma`` (p, p).

    Inputs ``phi`` (B, p) (one output, q = 1) or (B, p, q), and ``y`` (B,), (B, 1) or
    (B, q). Outputs ``theta_plus = [theta]_+`` (projected estimate, book 9.32) and, when
    ``theta_star`` is given, ``V``. ``eta > 0``: a scalar (``Gamma0 = I / eta``) or (p,)
    (``Gamma0 = diag(1 / eta)``); ``theta0`` (p,) default zeros, ``>= 0`` with projection.

    ``form``:

    * ``"covariance"`` (default): the ODEs above; projection on the derivative (a component
      at the bound stops) and on the output. With a small ``eta`` the start is stiff
      (rate ``phi^T Gamma0 phi = |phi|^2 / eta``): an explicit step ``dt`` needs about
      ``dt |phi|^2 / eta < 2.8`` (RK4).
    * ``"information"``: states ``S = Gamma^{-1}`` (p, p) and ``b = S theta`` (p,), with
      ``S' = phi phi^T``, ``b' = phi y`` (the same LS estimate, exactly its closed form, and
      not stiff for any ``eta``); outputs ``theta = S^{-1} b`` (the unconstrained (9.30)
      minimiser), ``Gamma = S^{-1}`` and ``theta_plus = [theta]_+`` (projection 9.32 as
      the clipping of the estimate). The two forms agree while no projection is active.
    """

    gamma0: Tensor
    theta0: Tensor

    input_names = ("phi", "y")
    feedthrough = ()

    def __init__(self, p: int, *, eta: float = 1.0, theta0=None, project: bool = True,
                 theta_star=None, form: str = "covariance"):
        super().__init__()
        if p < 1:
            raise ValueError(f"p: expected >= 1 parameters, got {p}")
        eta_t = torch.as_tensor(eta, dtype=torch.float64)
        if eta_t.dim() == 0:
            eta_t = eta_t.expand(int(p)).clone()
        if eta_t.shape != (p,) or not bool((torch.isfinite(eta_t) & (eta_t > 0)).all()):
            raise ValueError(f"eta: expected a finite number > 0 or ({p},) of them "
                             f"(Gamma0 = diag(1 / eta)), got {eta_t.tolist()}")
        self.p, self.project = int(p), bool(project)
        self.eta = float(eta_t[0]) if bool((eta_t == eta_t[0]).all()) else eta_t.tolist()
        self.register_buffer("gamma0", torch.diag(1.0 / eta_t))
        th0 = torch.zeros(p, dtype=torch.float64) if theta0 is None else \
            torch.as_tensor(theta0, dtype=torch.float64)
        if th0.shape != (p,) or not bool(torch.isfinite(th0).all()):
            raise ValueError(f"theta0: expected ({p},) finite values, got {th0.tolist()}")
        if project and bool((th0 < 0).any()):
            raise ValueError(f"theta0: must be >= 0 with project=True (book 9.32), got "
                             f"{th0.tolist()}")
        self.register_buffer("theta0", th0)
        self.theta_star = None if theta_star is None else \
            torch.as_tensor(theta_star, dtype=torch.float64)
        if self.theta_star is not None and self.theta_star.shape != (p,):
            raise ValueError(f"theta_star: expected shape ({p},)")
        if form not in ("covariance", "information"):
            raise ValueError(f"form: expected 'covariance' or 'information', got {form!r}")
        self.form = form
        self.state_shapes = {"theta": (p,), "Gamma": (p, p)}
        self.output_names = ("theta_plus",) + (("V",) if theta_star is not None else ())
        if form == "information":
            self.state_shapes = {"S": (p, p), "b": (p,)}
            self.output_names = ("theta_plus", "theta", "Gamma") + self.output_names[1:]

    def initial_state(self, batch, dtype, device) -> StateDict:
        th = self.theta0.to(dtype=dtype, device=device).expand(batch, self.p).clone()
        G = self.gamma0.to(dtype=dtype, device=device)
        if self.form == "information":
            S = torch.linalg.inv(G)
            return {"S": S.expand(batch, self.p, self.p).clone(), "b": th @ S}
        return {"theta": th, "Gamma": G.expand(batch, self.p, self.p).clone()}

    def _regressor(self, inputs: Signals) -> tuple[Tensor, Tensor]:
        phi, y = inputs["phi"], inputs["y"]
        if phi.dim() == 2:
            phi = phi.unsqueeze(-1)
        if static_shape(phi)[1] != self.p:
            raise ValueError(f"phi: expected (B, {self.p}) or (B, {self.p}, q), "
                             f"got {tuple(inputs['phi'].shape)}")
        y = y.reshape(y.shape[0], -1)
        q, got = static_shape(phi)[2], static_shape(y)[1]
        if got != q:
            raise ValueError(f"y: expected {q} values per sample, got {got}")
        return phi, y

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        phi, y = self._regressor(inputs)
        if self.form == "information":
            dS = phi @ phi.transpose(-1, -2)
            return {"S": 0.5 * (dS + dS.transpose(-1, -2)),
                    "b": (phi @ y.unsqueeze(-1))[..., 0]}
        theta, G = state["theta"], state["Gamma"]
        Gphi = G @ phi  # (B, p, q)
        err = y - (phi * theta.unsqueeze(-1)).sum(1)  # (B, q)
        dtheta = (Gphi * err.unsqueeze(1)).sum(-1)
        if self.project:
            dtheta = torch.where((theta <= 0) & (dtheta < 0), torch.zeros_like(dtheta), dtheta)
        dG = -Gphi @ Gphi.transpose(-1, -2)
        return {"theta": dtheta, "Gamma": 0.5 * (dG + dG.transpose(-1, -2))}

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        if self.form == "information":
            theta = torch.linalg.solve(state["S"], state["b"].unsqueeze(-1))[..., 0]
            state = {"theta": theta, "Gamma": torch.linalg.inv(state["S"])}
        out = {"theta_plus": state["theta"].clamp_min(0.0) if self.project else state["theta"]}
        if self.form == "information":
            out.update(state)
        if self.theta_star is not None:
            e = state["theta"] - self.theta_star.to(state["theta"])
            out["V"] = (e * torch.linalg.solve(state["Gamma"], e.unsqueeze(-1))[..., 0]).sum(-1)
        return out


def least_squares_closed_form(t: Tensor, phi: Tensor, y: Tensor, eta, theta0) -> Tensor:
    """Unprojected LS estimate ``theta(t) = (Gamma0^{-1} + int phi phi^T)^{-1}
    (Gamma0^{-1} theta0 + int phi y)`` by the trapezoidal rule on samples.

    ``t`` (T,) s; ``phi`` (T, p) or (T, p, q); ``y`` (T,) or (T, q); ``eta`` scalar or (p,);
    ``theta0`` (p,). Returns (T, p). For p = q = 1 this is
    ``(eta theta0 + int phi y) / (eta + int phi^2)``.
    """
    t = torch.as_tensor(t, dtype=torch.float64).reshape(-1)
    phi = torch.as_tensor(phi, dtype=torch.float64)
    if phi.dim() == 2:
        phi = phi.unsqueeze(-1)
    if phi.dim() != 3 or phi.shape[0] != t.shape[0]:
        raise ValueError(f"phi: expected (T, p) or (T, p, q) with T = {t.shape[0]}, got "
                         f"{tuple(phi.shape)}")
    T, p, q = phi.shape
    y = torch.as_tensor(y, dtype=torch.float64).reshape(T, -1)
    if y.shape[1] != q:
        raise ValueError(f"y: expected (T, {q}), got {tuple(y.shape)}")
    eta_t = torch.as_tensor(eta, dtype=torch.float64).expand(p)
    th0 = torch.as_tensor(theta0, dtype=torch.float64).reshape(p)
    dt = torch.diff(t)

    def cumtrapz(f: Tensor) -> Tensor:
        h = dt.reshape(-1, *[1] * (f.dim() - 1))
        return torch.cat([f.new_zeros(1, *f.shape[1:]),
                          torch.cumsum(0.5 * (f[1:] + f[:-1]) * h, 0)])

    info = torch.diag(eta_t) + cumtrapz(phi @ phi.transpose(-1, -2))
    rhs = eta_t * th0 + cumtrapz((phi @ y.unsqueeze(-1))[..., 0])
    return torch.linalg.solve(info, rhs.unsqueeze(-1))[..., 0]
