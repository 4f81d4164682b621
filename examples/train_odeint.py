"""Train a DNN identifier in your own loop, through ``torchdiffeq.odeint``.

The data: a Van der Pol oscillator driven by a known input, integrated here with plain
torchdiffeq. The model: ``x_hat' = A x_hat + W1 sigma(x_hat) + B u`` (book 6.2), an
ordinary ``nn.Module`` called as ``model(x, u)``; ``torchdnn.odefunc`` turns it and the
input (here samples, linear between them; a callable of t works too) into the ``func``
of ``odeint``. Prints the
free-run loss before and after training.

Run: ``python examples/train_odeint.py``.
"""

from __future__ import annotations

import torch
from torchdiffeq import odeint

import torchdnn


def main(steps: int = 30) -> dict[str, float]:
    torchdnn.set_threads()  # one intra-op thread: tiny tensors
    f64 = torch.float64
    t = torch.linspace(0.0, 4.0, 41, dtype=f64)  # s, sampled every 0.1 s
    u = 0.5 * torch.sin(1.3 * t).unsqueeze(-1)  # (K, m) = (41, 1)
    x0 = torch.tensor([[1.0, 0.0], [-0.5, 1.0]], dtype=f64)  # (B, n): two runs

    def van_der_pol(s, x):  # the "unknown" plant, mu = 1, input on the second state
        us = 0.5 * torch.sin(1.3 * s)
        return torch.stack([x[:, 1], (1 - x[:, 0] ** 2) * x[:, 1] - x[:, 0] + us], -1)

    with torch.no_grad():
        x = odeint(van_der_pol, x0, t, method="rk4", options={"step_size": 0.05})

    model = torchdnn.DNNIdentifier(2, 1, A=-1.0, input_matrix=[[0.0], [1.0]], dtype=f64)
    f = torchdnn.odefunc(model, u, t)
    opt = torch.optim.Adam(model.parameters(), lr=0.1)
    losses = []
    for _ in range(steps):
        opt.zero_grad()
        pred = odeint(f, x0, t, method="rk4", options={"step_size": 0.1})  # (K, B, n)
        loss = (pred - x).pow(2).mean()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    print(f"free-run MSE: {losses[0]:.4f} before, {losses[-1]:.4f} after {steps} Adam steps")
    return {"first": losses[0], "last": losses[-1]}


if __name__ == "__main__":
    main()
