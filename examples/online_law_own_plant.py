"""An on-line learning law identifying your own plant class.

A damped pendulum written as a ``torchdnn.Plant`` (a ``Component``: state ``x``, input
``u``), identified on line by a DNN ``x_hat' = A x_hat + W1 sigma(x_hat)`` whose weights
``W1`` follow the book's Riccati learning law (book ch. 2, eq. 2.25). Prints the RMS of
the identification error ``x_hat - x`` over the first and the last 2 s.

Run: ``python examples/online_law_own_plant.py``.
"""

from __future__ import annotations

import torch

import torchdnn


class Pendulum(torchdnn.Plant):
    """``x1' = x2``, ``x2' = -(g / l) sin(x1) - c x2 + u`` (rad, rad/s; u in rad/s^2)."""

    n, m = 2, 1
    x0_default = (1.5, 0.0)

    def __init__(self, g_over_l: float = 9.81, c: float = 0.3, x0=None):
        super().__init__(x0)
        self.g_over_l, self.c = g_over_l, c

    def equations(self, t, x, u):
        x1, x2 = x.unbind(-1)
        return torch.stack([x2, -self.g_over_l * torch.sin(x1) - self.c * x2 + u[..., 0]], -1)


def main() -> dict[str, float]:
    torchdnn.set_threads()  # one intra-op thread: tiny tensors
    f64 = torch.float64
    plant = Pendulum()
    # the pendulum is driven by a sum of sines, so the identifier sees rich data
    drive = torchdnn.SumOfSines(amplitude=[[2.0, 1.0]], frequency=[[0.3, 1.1]],
                                phase=[[0.0, 1.0]])  # (m, K) = (1, 2), Hz
    dnn = torchdnn.DNNIdentifier(2, 1, A=-5.0, input_matrix=[[0.0], [1.0]], dtype=f64)
    law = torchdnn.RiccatiLaw(dnn, K1=200.0)
    wiring = torchdnn.identifier_wiring(u="drive.value") | {"plant.u": "drive.value"}
    loop = torchdnn.ClosedLoop({"plant": plant, "drive": drive, "dnn": dnn, "law": law},
                               wiring)
    tr = torchdnn.simulate(loop, (0.0, 20.0), 1e-3, record_every=10)
    err = (tr["dnn.x_hat"] - tr["plant.x"]).pow(2).sum(-1)  # (T, B)
    first = float(err[tr.t <= 2.0].mean().sqrt())
    last = float(err[tr.t >= 18.0].mean().sqrt())
    print(f"RMS |x_hat - x|: first 2 s {first:.4f}, last 2 s {last:.4f}")
    return {"first": first, "last": last}


if __name__ == "__main__":
    main()
