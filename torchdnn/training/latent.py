"""Continuous-time models with a latent state for input-output records, their
integration (fixed-step RK4, substeps per sample) and the initial-state encoder.

All three act on normalised signals inside the model (``u_n = (u - u_mean) / u_std``,
``y = y_mean + y_std * y_n``; the statistics of the training records)::

    linear  x' = A x + B u_n + c
    dnn     x' = A x + W1 tanh(V1 x + b) + B u_n + c      (book eq. 6.36, latent state)
    mlp     x' = MLP([x, u_n])                            (neural ODE, two tanh layers)
    y_n = C x

  The parameters of the right-hand side are stored per sample period (``A`` holds
  ``A T``, ``W1`` holds ``W1 T``, the MLP's output is divided by ``T``): Adam's steps
  are then relative to the dynamics of one sample whatever the time unit.
* Input interpolation: zero-order hold (the sample ``u_k`` held over ``[t_k, t_k+1)``,
  as a sample-and-hold actuator and the importer's default resampling); ``substeps``
  RK4 steps of ``period / substeps`` per sample.
* Initial state: ``x(t_0) = E [y_n(t_0..t_{K-1}); u_n(t_0..t_{K-1})] + e``, a linear
  encoder of the first ``K = init_samples`` samples. For the linear model ``E``, ``e``
  are the least-squares estimate (the model's free-run output over those K samples is
  affine in ``x(t_0)``: ``y = O x0 + G u + g``, so ``x0 = O^+ (y - G u - g)``,
  :func:`least_squares_encoder`); the dnn and the mlp start from the linear model's and
  train it with the dynamics.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from torch import nn

KINDS = ("linear", "dnn", "mlp")
#: |lambda| h of the fastest mode allowed per RK4 substep (RK4's stability region
#: contains the left half-disc of radius ~2.6; 2.0 leaves a margin)
RK4_LIMIT = 2.0
MAX_SUBSTEPS = 64


class LatentModel(nn.Module):
    """Latent-state model (module docstring); float64. ``norm``: ``u_mean, u_std``
    (m,), ``y_mean, y_std`` (p,)."""

    u_mean: torch.Tensor
    u_std: torch.Tensor
    y_mean: torch.Tensor
    y_std: torch.Tensor

    def __init__(self, kind: str, n: int, m: int, p: int, *, period: float, substeps: int,
                 init_samples: int, norm: dict[str, list[float]], hidden: int = 32,
                 seed: int = 0) -> None:
        super().__init__()
        if kind not in KINDS:
            raise ValueError(f"kind: expected one of {KINDS}, got {kind!r}")
        self.kind, self.n, self.m, self.p, self.hidden = kind, n, m, p, hidden
        self.period, self.substeps, self.init_samples = float(period), int(substeps), \
            int(init_samples)
        g = torch.Generator().manual_seed(int(seed))
        dd: dict[str, Any] = {"dtype": torch.float64}
        for k in ("u_mean", "u_std", "y_mean", "y_std"):
            self.register_buffer(k, torch.as_tensor(norm[k], **dd))
        self.C = nn.Parameter(torch.zeros(p, n, **dd))
        K = self.init_samples
        self.E = nn.Parameter(torch.zeros(n, K * (p + m), **dd))
        self.e = nn.Parameter(torch.zeros(n, **dd))
        if kind in ("linear", "dnn"):
            self.A = nn.Parameter(-torch.eye(n, **dd))
            self.B = nn.Parameter(torch.zeros(n, m, **dd))
            self.c = nn.Parameter(torch.zeros(n, **dd))
        if kind == "dnn":
            self.V1 = nn.Parameter(torch.randn(hidden, n, generator=g, **dd) / n ** 0.5)
            self.b = nn.Parameter(torch.randn(hidden, generator=g, **dd) * 0.5)
            self.W1 = nn.Parameter(torch.zeros(n, hidden, **dd))
        if kind == "mlp":
            torch.manual_seed(int(seed))
            self.net = nn.Sequential(nn.Linear(n + m, hidden), nn.Tanh(),
                                     nn.Linear(hidden, hidden), nn.Tanh(),
                                     nn.Linear(hidden, n)).double()
            with torch.no_grad():
                self.net[-1].weight.mul_(0.1)  # type: ignore[operator]  # an nn.Linear
                self.net[-1].bias.zero_()  # type: ignore[operator]  # an nn.Linear

    def settings(self) -> dict[str, Any]:
        """What :func:`load_latent` needs to rebuild the model (and how it integrates)."""
        return {"latent": True, "kind": self.kind, "n": self.n, "m": self.m, "p": self.p,
                "hidden": self.hidden, "period": self.period, "substeps": self.substeps,
                "init_samples": self.init_samples, "method": "rk4",
                "input_interpolation": "zoh",
                "norm": {k: getattr(self, k).tolist()
                         for k in ("u_mean", "u_std", "y_mean", "y_std")}}

    def set_linear(self, lin: dict[str, Any]) -> None:
        """``A, B, c, C`` (1/s) from the linear model's (numpy or tensors); the mlp
        takes ``C`` only (its dynamics are its own)."""
        with torch.no_grad():
            self.C.copy_(torch.as_tensor(lin["C"]))
            if self.kind != "mlp":
                self.A.copy_(torch.as_tensor(lin["A"]) * self.period)
                self.B.copy_(torch.as_tensor(lin["B"]) * self.period)
                self.c.copy_(torch.as_tensor(lin["c"]) * self.period)

    def f(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``x'`` (B, n) at state ``x`` (B, n), normalised input ``u`` (B, m)."""
        if self.kind == "mlp":
            return self.net(torch.cat([x, u], -1)) / self.period
        dx = x @ self.A.T + u @ self.B.T + self.c
        if self.kind == "dnn":
            dx = dx + torch.tanh(x @ self.V1.T + self.b) @ self.W1.T
        return dx / self.period

    def jacobian_radius(self, x: torch.Tensor, u: torch.Tensor) -> float:
        """Largest ``|lambda|`` of ``df/dx`` over the rows of ``x`` (B, n), ``u`` (B, m)."""
        with torch.no_grad():
            if self.kind == "linear":
                return float(torch.linalg.eigvals(self.A).abs().max()) / self.period
            J = torch.func.vmap(torch.func.jacrev(self.f, argnums=0))(x, u)
            return float(torch.linalg.eigvals(J).abs().max())

    def normalise(self, u: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return (u - self.u_mean) / self.u_std, (y - self.y_mean) / self.y_std

    def encode(self, un: torch.Tensor, yn: torch.Tensor) -> torch.Tensor:
        """``x(t_0)`` (B, n) from the first K normalised samples ``un`` (B, >=K, m),
        ``yn`` (B, >=K, p)."""
        K = self.init_samples
        z = torch.cat([yn[:, :K].reshape(len(yn), -1), un[:, :K].reshape(len(un), -1)], -1)
        return z @ self.E.T + self.e

    def drive(self, u: torch.Tensor) -> torch.Tensor:
        """The input's part ``B u_n + c`` (B, n) of the per-sample right-hand side (the
        dnn and linear models; constant over a sample under zero-order hold)."""
        return torch.addmm(self.c, u, self.B.T)

    def rhs(self, x: torch.Tensor, d: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``T x'`` (B, n): the right-hand side per sample period, ``d = drive(u)``."""
        if self.kind == "mlp":
            return self.net(torch.cat([x, u], -1))
        dx = torch.addmm(d, x, self.A.T)
        if self.kind == "dnn":
            dx = dx + torch.tanh(torch.addmm(self.b, x, self.V1.T)) @ self.W1.T
        return dx

    def states(self, un: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
        """Free-run states (B, T, n) from ``x0`` (B, n) under ``un`` (B, T, m): RK4,
        ``substeps`` steps per sample, zero-order-hold input."""
        a = 1.0 / self.substeps  # step in sample periods
        x, xs = x0, [x0]
        for k in range(un.shape[1] - 1):
            uk = un[:, k]
            d = self.drive(uk) if self.kind != "mlp" else uk
            for _ in range(self.substeps):
                k1 = self.rhs(x, d, uk)
                k2 = self.rhs(torch.add(x, k1, alpha=0.5 * a), d, uk)
                k3 = self.rhs(torch.add(x, k2, alpha=0.5 * a), d, uk)
                k4 = self.rhs(torch.add(x, k3, alpha=a), d, uk)
                x = torch.add(x, (k1 + k4).add_(k2 + k3, alpha=2.0), alpha=a / 6.0)
            xs.append(x)
        return torch.stack(xs, 1)

    def simulate_normalised(self, un: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
        """Free-run ``y_n`` (B, T, p) from ``x0`` (B, n) under ``un`` (B, T, m) (ZOH)."""
        return self.states(un, x0) @ self.C.T

    def forward(self, u: torch.Tensor, y_init: torch.Tensor) -> torch.Tensor:
        """Free-run output ``y`` (B, T, p) in the data's units under ``u`` (B, T, m), the
        initial state encoded from ``y_init`` (B, >=K, p) (the first K measured outputs)
        and ``u``'s first K samples."""
        un, yn = self.normalise(u, y_init)
        return self.y_mean + self.y_std * self.simulate_normalised(un, self.encode(un, yn))


def least_squares_encoder(model: LatentModel) -> None:
    """Set ``E``, ``e`` of ``model`` to the least-squares initial state of its own
    free-run output over the first K samples (module docstring; exact for the linear
    model, whose output is affine in ``x0`` and ``u``)."""
    n, m, p, K = model.n, model.m, model.p, model.init_samples
    dd: dict[str, Any] = {"dtype": torch.float64}
    with torch.no_grad():
        zero_u = torch.zeros(1, K, m, **dd)
        g = model.simulate_normalised(zero_u, torch.zeros(1, n, **dd)).reshape(-1)
        O = torch.stack([model.simulate_normalised(zero_u, torch.eye(n, **dd)[j:j + 1])
                         .reshape(-1) - g for j in range(n)], 1)  # (K p, n)
        G = torch.zeros(K * p, K * m, **dd)
        for j in range(K * m):
            uj = torch.zeros(1, K * m, **dd)
            uj[0, j] = 1.0
            G[:, j] = model.simulate_normalised(uj.reshape(1, K, m),
                                                torch.zeros(1, n, **dd)).reshape(-1) - g
        Op = torch.linalg.pinv(O)  # (n, K p)
        # encode() stacks y as (K, p) row-major then u as (K, m): same order as here
        model.E.copy_(torch.cat([Op, -Op @ G], 1))
        model.e.copy_(-Op @ g)


def save_latent(model: LatentModel, folder: Path, extra: dict[str, Any]) -> None:
    """``folder/model.pt`` (state dict) and ``folder/model.json`` (settings + ``extra``)."""
    import io

    from torchdnn.io import atomic_write_bytes, atomic_write_json

    folder.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    atomic_write_bytes(folder / "model.pt", buf.getvalue())
    atomic_write_json(folder / "model.json", model.settings() | extra)


def load_latent(folder: str | Path) -> LatentModel:
    """The model :func:`save_latent` wrote (eval mode), with its substeps, ZOH input and
    initial-state encoder: ``model(u, y_init)`` reproduces the fit's score."""
    folder = Path(folder)
    meta = json.loads((folder / "model.json").read_text())
    model = LatentModel(meta["kind"], meta["n"], meta["m"], meta["p"], period=meta["period"],
                        substeps=meta["substeps"], init_samples=meta["init_samples"],
                        norm=meta["norm"], hidden=meta["hidden"])
    model.load_state_dict(torch.load(folder / "model.pt", weights_only=True))
    return model.eval()
