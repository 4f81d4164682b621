"""Continuous-time least squares with projection (book 9.31).

    Gamma' = -Gamma phi phi^T Gamma,    theta' = Proj[Gamma phi (y - phi^T theta)],
    Gamma(0) = I / eta,

``phi`` (p, q) regressor, ``y`` (q,) measurement of ``phi^T theta*``. ``Proj`` keeps
``theta >= 0`` (book: ``[.]_+``): a component of ``theta'`` that would push a component
already at (or below) zero further down is set to zero. Without projection the solution
is ``theta(t) = Gamma(t) (eta theta0 + int phi y)``, ``Gamma(t)^{-1} = eta I + int phi phi^T``
(because ``(Gamma^{-1} theta)' = phi y``); with ``theta*`` known the Lyapunov function
``V = (theta - theta*)^T Gamma^{-1} (theta - theta*)`` is non-increasing for noise-free
``y`` (``V' = -|phi^T (theta - theta*)|^2``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.sim.component import Component, Signals, StateDict


class LeastSquaresLaw(Component):
    """Generic LS estimator. States ``theta`` (p,), ``Gamma`` (p, p).

    Inputs ``phi`` (B, p) (one output, q = 1) or (B, p, q), and ``y`` (B,), (B, 1) or
    (B, q). Outputs ``theta_plus = [theta]_+`` (projected estimate) and, when
    ``theta_star`` is given, ``V``. ``eta > 0``; ``theta0`` (p,) default zeros.
    """

    input_names = ("phi", "y")
    feedthrough = ()

    def __init__(self, p: int, *, eta: float = 1.0, theta0=None, project: bool = True,
                 theta_star=None):
        super().__init__()
        if p < 1:
            raise ValueError(f"p: expected >= 1 parameters, got {p}")
        if not eta > 0:
            raise ValueError(f"eta: expected > 0 (Gamma0 = I / eta), got {eta}")
        self.p, self.eta, self.project = int(p), float(eta), bool(project)
        th0 = torch.zeros(p, dtype=torch.float64) if theta0 is None else \
            torch.as_tensor(theta0, dtype=torch.float64)
        if th0.shape != (p,):
            raise ValueError(f"theta0: expected shape ({p},), got {tuple(th0.shape)}")
        if project and bool((th0 < 0).any()):
            raise ValueError("theta0: must be >= 0 with project=True")
        self.register_buffer("theta0", th0)
        self.theta_star = None if theta_star is None else \
            torch.as_tensor(theta_star, dtype=torch.float64)
        if self.theta_star is not None and self.theta_star.shape != (p,):
            raise ValueError(f"theta_star: expected shape ({p},)")
        self.state_shapes = {"theta": (p,), "Gamma": (p, p)}
        self.output_names = ("theta_plus",) + (("V",) if theta_star is not None else ())

    def initial_state(self, batch, dtype, device) -> StateDict:
        th = self.theta0.to(dtype=dtype, device=device).expand(batch, self.p).clone()
        G = torch.eye(self.p, dtype=dtype, device=device) / self.eta
        return {"theta": th, "Gamma": G.expand(batch, self.p, self.p).clone()}

    def _regressor(self, inputs: Signals) -> tuple[Tensor, Tensor]:
        phi, y = inputs["phi"], inputs["y"]
        if phi.dim() == 2:
            phi = phi.unsqueeze(-1)
        if phi.shape[1] != self.p:
            raise ValueError(f"phi: expected (B, {self.p}) or (B, {self.p}, q), "
                             f"got {tuple(inputs['phi'].shape)}")
        y = y.reshape(y.shape[0], -1)
        if y.shape[1] != phi.shape[2]:
            raise ValueError(f"y: expected {phi.shape[2]} values per sample, got {y.shape[1]}")
        return phi, y

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        phi, y = self._regressor(inputs)
        theta, G = state["theta"], state["Gamma"]
        Gphi = G @ phi  # (B, p, q)
        err = y - (phi * theta.unsqueeze(-1)).sum(1)  # (B, q)
        dtheta = (Gphi * err.unsqueeze(1)).sum(-1)
        if self.project:
            dtheta = torch.where((theta <= 0) & (dtheta < 0), torch.zeros_like(dtheta), dtheta)
        dG = -Gphi @ Gphi.transpose(-1, -2)
        return {"theta": dtheta, "Gamma": 0.5 * (dG + dG.transpose(-1, -2))}

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        out = {"theta_plus": state["theta"].clamp_min(0.0) if self.project else state["theta"]}
        if self.theta_star is not None:
            e = state["theta"] - self.theta_star.to(state["theta"])
            out["V"] = (e * torch.linalg.solve(state["Gamma"], e.unsqueeze(-1))[..., 0]).sum(-1)
        return out
