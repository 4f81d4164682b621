"""Input-output records with unmeasured states, integrated with scipy's ``solve_ivp``
(not with torchdnn's plants) and written as CSV files.

* Cascaded tanks with Torricelli outflows and overflow (levels in V as a level sensor
  gives them, pump voltage u in V)::

      x1' = -k1 sqrt(x1) + k4 u,   x2' = k2 sqrt(x1) - k3 sqrt(x2),   0 <= x <= X_MAX

  a level at ``X_MAX`` stops rising (the excess overflows and is lost); only ``y = x2``
  is measured, with white noise of std ``TANK_NOISE`` V. Input: a random-phase multisine
  (harmonics 1..``TANK_HARMONICS`` of 1 / (N Ts)) around 5 V, held over each sample
  (zero-order hold); Ts = 4 s; an estimation and a validation record of 1024 samples
  (different phase realisations and initial levels).
* Oscillator with a hardening spring (Duffing), only the position measured::

      p' = v,   v' = -c v - k p - k3 p^3 + u

  with noise std ``OSC_NOISE`` m on ``y = p``; random-phase multisine force (zero-order
  hold), Ts = 0.1 s, an estimation and a validation record of 1000 samples.

Each record integrates sample interval by sample interval with the input constant
(RK45, rtol 1e-8), so the zero-order hold is exact.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

K1, K2, K3, K4, X_MAX = 0.06, 0.05, 0.05, 0.03, 10.0
TANK_TS, TANK_N, TANK_HARMONICS, TANK_NOISE = 4.0, 1024, 15, 0.02
TANK_COLUMNS = ["time [s]", "pump [V]", "level [V]"]
OSC_C, OSC_K, OSC_K3 = 0.6, 1.0, 2.0
OSC_TS, OSC_N, OSC_HARMONICS, OSC_NOISE = 0.1, 1000, 60, 0.005
OSC_COLUMNS = ["time [s]", "force [N]", "position [m]"]
TANK_IMPORT = {"time": "time [s]", "inputs": "pump [V]", "outputs": "level [V]", "order": 2}
OSC_IMPORT = {"time": "time [s]", "inputs": "force [N]", "outputs": "position [m]",
              "order": 2}


def multisine(rng: np.random.Generator, n: int, harmonics: int, mean: float,
              rms: float) -> np.ndarray:
    """``u`` (n,): random-phase multisine of equal-amplitude harmonics 1..harmonics of
    the record's base frequency, scaled to ``rms`` around ``mean``."""
    k = np.arange(n)[:, None]
    h = np.arange(1, harmonics + 1)[None, :]
    ph = rng.uniform(0.0, 2.0 * np.pi, harmonics)[None, :]
    s = np.cos(2.0 * np.pi * h * k / n + ph).sum(1)
    return mean + rms * s / s.std()


def _zoh(f, x0: np.ndarray, u: np.ndarray, ts: float, clip=None) -> np.ndarray:
    """States (n_samples, n) at the sample times, input ``u[k]`` held over interval k."""
    xs = [np.asarray(x0, dtype=float)]
    for k in range(len(u) - 1):
        sol = solve_ivp(f, (0.0, ts), xs[-1], args=(u[k],), rtol=1e-8, atol=1e-10,
                        method="RK45")
        x = sol.y[:, -1]
        xs.append(np.clip(x, *clip) if clip else x)
    return np.stack(xs)


def tanks(t: float, x: np.ndarray, u: float) -> np.ndarray:
    """Cascaded tanks (module docstring); a full tank does not rise."""
    s = np.sqrt(np.clip(x, 0.0, None))
    d = np.array([-K1 * s[0] + K4 * u, K2 * s[0] - K3 * s[1]])
    return np.where((x >= X_MAX) & (d > 0), 0.0, d)


def duffing(t: float, x: np.ndarray, u: float) -> np.ndarray:
    """Hardening-spring oscillator (module docstring)."""
    return np.array([x[1], -OSC_C * x[1] - OSC_K * x[0] - OSC_K3 * x[0] ** 3 + u])


def tank_record(seed: int) -> dict[str, np.ndarray]:
    """One record ``{t, u, y (measured), x (true states, (T, 2))}``."""
    rng = np.random.default_rng(seed)
    u = np.clip(multisine(rng, TANK_N, TANK_HARMONICS, 4.5, 2.0), 0.0, 10.0)
    x0 = rng.uniform([3.0, 3.0], [7.0, 7.0])
    x = _zoh(tanks, x0, u, TANK_TS, clip=(0.0, X_MAX))
    y = x[:, 1] + TANK_NOISE * rng.standard_normal(TANK_N)
    return {"t": np.arange(TANK_N) * TANK_TS, "u": u, "y": y, "x": x}


def oscillator_record(seed: int) -> dict[str, np.ndarray]:
    """One record ``{t, u, y (measured position), x (true states, (T, 2))}``."""
    rng = np.random.default_rng(seed)
    u = multisine(rng, OSC_N, OSC_HARMONICS, 0.0, 2.0)
    x0 = rng.uniform([-0.5, -0.5], [0.5, 0.5])
    x = _zoh(duffing, x0, u, OSC_TS)
    y = x[:, 0] + OSC_NOISE * rng.standard_normal(OSC_N)
    return {"t": np.arange(OSC_N) * OSC_TS, "u": u, "y": y, "x": x}


def write_record(path: Path, rec: dict[str, np.ndarray], header: list[str]) -> Path:
    """CSV ``time, input, output`` with a header row."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for t, u, y in zip(rec["t"], rec["u"], rec["y"], strict=True):
            w.writerow([f"{t:.6f}", f"{u:.8f}", f"{y:.8f}"])
    return path


def write_tanks(folder: Path) -> tuple[Path, Path]:
    """``est.csv`` (seed 4) and ``val.csv`` (seed 5) of the cascaded tanks (seeds whose
    estimation record spans the validation record's levels, 0.24-9.3 V against
    0.65-9.1 V: a model is validated inside the range it was estimated on)."""
    folder.mkdir(parents=True, exist_ok=True)
    return (write_record(folder / "est.csv", tank_record(4), TANK_COLUMNS),
            write_record(folder / "val.csv", tank_record(5), TANK_COLUMNS))


def write_oscillator(folder: Path) -> tuple[Path, Path]:
    """``est.csv`` (seed 1) and ``val.csv`` (seed 2) of the hardening oscillator."""
    folder.mkdir(parents=True, exist_ok=True)
    return (write_record(folder / "est.csv", oscillator_record(1), OSC_COLUMNS),
            write_record(folder / "val.csv", oscillator_record(2), OSC_COLUMNS))


if __name__ == "__main__":  # python tests/io_fixtures.py DIR: write both fixtures
    import sys

    root = Path(sys.argv[1] if len(sys.argv) > 1 else ".")
    write_tanks(root / "tanks")
    write_oscillator(root / "oscillator")
