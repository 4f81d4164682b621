"""Baselines for the gradient-trained identifiers: a linear state-space model fitted by
least squares and an MLP neural ODE (trained by :class:`IdentifierModule` like the DNN)."""

from __future__ import annotations

import torch
from torch import Tensor, nn


class LinearStateSpace(nn.Module):
    """Discrete-time ``x_{k+1} = A x_k + B u_k + c`` on the sampling grid, fitted by
    (ridge-regularised) least squares on all one-step pairs of the training split.

    Choice: discrete time avoids differentiating noisy samples; free-run simulation
    iterates the map with the recorded input samples.
    """

    A: Tensor
    B: Tensor
    c: Tensor

    def __init__(self, n: int, m: int):
        super().__init__()
        self.n, self.m = n, m
        self.register_buffer("A", torch.eye(n, dtype=torch.float64))
        self.register_buffer("B", torch.zeros(n, m, dtype=torch.float64))
        self.register_buffer("c", torch.zeros(n, dtype=torch.float64))

    @classmethod
    def fit(cls, y: Tensor, u: Tensor, ridge: float = 1e-8) -> LinearStateSpace:
        """``y`` (N, T, n) measured states, ``u`` (N, T, m) inputs."""
        y, u = torch.as_tensor(y, dtype=torch.float64), torch.as_tensor(u, dtype=torch.float64)
        n, m = y.shape[-1], u.shape[-1]
        Z = torch.cat([y[:, :-1], u[:, :-1], torch.ones_like(y[:, :-1, :1])], -1)
        Z = Z.reshape(-1, n + m + 1)
        Yn = y[:, 1:].reshape(-1, n)
        G = Z.T @ Z + ridge * torch.eye(n + m + 1, dtype=torch.float64)
        theta = torch.linalg.solve(G, Z.T @ Yn)  # (n + m + 1, n)
        model = cls(n, m)
        model.A.copy_(theta[:n].T)
        model.B.copy_(theta[n:n + m].T)
        model.c.copy_(theta[-1])
        return model

    def simulate(self, y0: Tensor, u: Tensor) -> Tensor:
        """Free run from ``y0`` (B, n) with inputs ``u`` (B, K, m) -> (B, K, n)."""
        A, B, c = (v.to(y0.dtype) for v in (self.A, self.B, self.c))
        xs = [y0]
        for k in range(u.shape[1] - 1):
            xs.append(xs[-1] @ A.T + u[:, k] @ B.T + c)
        return torch.stack(xs, 1)


class MLPODE(nn.Module):
    """Neural ODE ``x' = s_y * MLP([(z - mu_y) / s_y, (u - mu_u) / s_u])``, ``z = x_hat``
    (free run) or the measured ``x`` (``series_parallel``); tanh hidden layers.

    ``mu_y, s_y, mu_u, s_u``: training-split statistics (:class:`Normalization`); the output
    is scaled by ``s_y`` per second. The last layer starts at zero (``x' = 0``).
    """

    y_mean: Tensor
    y_std: Tensor
    u_mean: Tensor
    u_std: Tensor

    def __init__(self, n: int, m: int, hidden: int = 32, depth: int = 2,
                 series_parallel: bool = False, norm=None):
        super().__init__()
        self.n, self.m, self.series_parallel = n, m, series_parallel
        layers: list[nn.Module] = []
        d = n + m
        for _ in range(depth):
            layers += [nn.Linear(d, hidden, dtype=torch.float64), nn.Tanh()]
            d = hidden
        last = nn.Linear(d, n, dtype=torch.float64)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        self.net = nn.Sequential(*layers, last)
        f64 = torch.float64
        self.register_buffer("y_mean", torch.zeros(n, dtype=f64) if norm is None
                             else norm.y_mean.clone())
        self.register_buffer("y_std", torch.ones(n, dtype=f64) if norm is None
                             else norm.y_std.clone())
        self.register_buffer("u_mean", torch.zeros(m, dtype=f64) if norm is None
                             else norm.u_mean.clone())
        self.register_buffer("u_std", torch.ones(m, dtype=f64) if norm is None
                             else norm.u_std.clone())

    def vector_field(self, x_hat: Tensor, u: Tensor | None = None,
                     x: Tensor | None = None) -> Tensor:
        z = x if self.series_parallel else x_hat
        if z is None:
            raise ValueError("x: a series-parallel MLP needs the measured state")
        dt = x_hat.dtype
        parts = [(z - self.y_mean.to(dt)) / self.y_std.to(dt)]
        if self.m:
            parts.append((u - self.u_mean.to(dt)) / self.u_std.to(dt))  # type: ignore[operator]  # m: u
        return self.net(torch.cat(parts, -1)) * self.y_std.to(dt)

    def forward(self, x_hat: Tensor, u: Tensor) -> Tensor:
        return self.vector_field(x_hat, u)
