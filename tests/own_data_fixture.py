"""Measured records the library did not generate: a two-tank system integrated with
scipy's ``solve_ivp`` (not with torchdnn's plants), written as CSV files.

Plant (levels h1, h2 in m, pump commands u1, u2 in V, cascaded tanks with Torricelli
outflow)::

    h1' = Q1 u1 - A1 sqrt(h1)
    h2' = Q2 u2 + A1 sqrt(h1) - A2 sqrt(h2)

Inputs: sum of three sines per pump around 1 V (random frequencies 0.01-0.2 Hz); 7 runs
of 60 s sampled every 0.1 s; measurement noise 1 % of each level's standard deviation.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

Q1, Q2, A1, A2 = 0.5, 0.3, 0.6, 0.5
COLUMNS = ["time [s]", "h1 [m]", "h2 [m]", "u1 [V]", "u2 [V]"]


def pumps(rng: np.random.Generator):
    """``u(t)`` (2,) V: 1 + sum of three sines per pump (|u - 1| <= 0.6)."""
    a = rng.uniform(0.05, 0.2, (2, 3))
    f = rng.uniform(0.01, 0.2, (2, 3))
    ph = rng.uniform(0, 2 * np.pi, (2, 3))
    return lambda t: 1.0 + (a * np.sin(2 * np.pi * f * np.asarray(t)[..., None, None]
                                       + ph)).sum(-1)


def tanks(t: float, h: np.ndarray, u) -> np.ndarray:
    s = np.sqrt(np.maximum(h, 0.0))
    v = u(t)
    return np.array([Q1 * v[0] - A1 * s[0], Q2 * v[1] + A1 * s[0] - A2 * s[1]])


def simulate_runs(n_runs: int = 7, horizon: float = 60.0, period: float = 0.1,
                  noise: float = 0.01, seed: int = 0, times=None) -> list[dict[str, np.ndarray]]:
    """Runs ``{t, h (T, 2) measured, h_true, u (T, 2)}``; ``times(rng)`` may give the
    sample times of a run (irregular sampling), default a uniform grid."""
    rng = np.random.default_rng(seed)
    runs = []
    for _ in range(n_runs):
        u = pumps(rng)
        h0 = rng.uniform([0.3, 1.0], [1.2, 3.5])
        t = np.arange(0.0, horizon + 1e-9, period) if times is None else times(rng)
        sol = solve_ivp(tanks, (t[0], t[-1]), h0, t_eval=t, args=(u,), rtol=1e-9,
                        atol=1e-11, method="LSODA")
        runs.append({"t": t, "h_true": sol.y.T, "u": u(t)})
    std = np.concatenate([r["h_true"] for r in runs]).std(0)
    for r in runs:
        r["h"] = r["h_true"] + noise * std * rng.standard_normal(r["h_true"].shape)
    return runs


def write_csv(path: Path, rows: list[list], header: list[str] = COLUMNS,
              delimiter: str = ",") -> Path:
    with open(path, "w", newline="") as f:
        w = csv.writer(f, delimiter=delimiter)
        w.writerow(header)
        w.writerows(rows)
    return path


def run_rows(run: dict[str, np.ndarray]) -> list[list]:
    return [[f"{t:.6f}", f"{h[0]:.6f}", f"{h[1]:.6f}", f"{u[0]:.6f}", f"{u[1]:.6f}"]
            for t, h, u in zip(run["t"], run["h"], run["u"], strict=True)]


def write_fixture(folder: Path, **kw) -> list[Path]:
    """One CSV per run (``run0.csv``, ...) in ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    return [write_csv(folder / f"run{i}.csv", run_rows(r))
            for i, r in enumerate(simulate_runs(**kw))]


IMPORT_ARGS = {"time": "time [s]", "states": "h1 [m],h2 [m]", "inputs": "u1 [V],u2 [V]"}


def tank_plant():
    """The same two tanks as a torchdnn plant (the live plant a fitted model controls)."""
    import torch

    from torchdnn.plants.base import Plant

    class TwoTanks(Plant):
        n, m, x0_default = 2, 2, (0.7, 1.8)

        def equations(self, t, x, u):
            s = x.clamp_min(0.0).sqrt()
            return torch.stack([Q1 * u[:, 0] - A1 * s[:, 0],
                                Q2 * u[:, 1] + A1 * s[:, 0] - A2 * s[:, 1]], -1)

    return TwoTanks()
