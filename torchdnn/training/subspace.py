"""Linear state-space identification from input-output records: PO-MOESP subspace
method, then ``B``, the offset and each record's initial state by least squares of the
free-run output error, then the continuous-time equivalent.

Discrete model (normalised data, zero-order-hold input)::

    x_{k+1} = Ad x_k + Bd u_k + cd,     y_k = C x_k

* ``Ad``, ``C``: PO-MOESP (Verhaegen 1994): block Hankel matrices of ``i`` past and
  future samples of every record, LQ factorisation of ``[Uf; Up; Yp; Yf]``, the ``n``
  leading left singular vectors of the future-output block projected on the past
  (instrument ``[Up; Yp]``) give the extended observability matrix ``O_i``;
  ``C = O_i[:p]``, ``Ad = pinv(O_i[:-p]) O_i[p:]`` (shift invariance).
* ``Bd``, ``cd``, ``x0`` per record: the free-run output is linear in them given
  ``Ad, C``, so one least-squares problem over all training samples (the output-error
  optimum for the fixed ``Ad, C``).
* Real discrete eigenvalues below 0.05 (no real continuous-time equivalent: a spurious
  mode of a short or noisy record) are moved to ``max(|lambda|, 0.05)`` before ``Bd``
  is estimated (reported as ``adjusted_eigenvalues``).
* Continuous time: ``A, B, c`` of ``x' = A x + B u + c`` whose zero-order-hold
  discretisation is the above (matrix logarithm,
  :func:`torchdnn.training.fit.continuous_linear_model`).
* Coordinates: scaled so that each state of the training records' free run has unit
  standard deviation (the latent models' features ``V1 x`` then see O(1) inputs).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


class SubspaceError(ValueError):
    """The linear model cannot be identified (message names the cause)."""


def _hankel(w: np.ndarray, start: int, rows: int, cols: int) -> np.ndarray:
    """Block Hankel ``(rows * d, cols)`` of ``w`` (T, d) from sample ``start``."""
    return np.concatenate([w[start + r:start + r + cols].T for r in range(rows)], 0)


def moesp(us: Sequence[np.ndarray], ys: Sequence[np.ndarray], n: int, i: int
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(Ad (n, n), C (p, n), singular values)`` by PO-MOESP from records ``us[r]``
    (T_r, m), ``ys[r]`` (T_r, p) with ``i`` block rows."""
    blocks = []
    for u, y in zip(us, ys, strict=True):
        cols = len(y) - 2 * i + 1
        if cols < 1:
            continue
        blocks.append(np.concatenate([_hankel(u, i, i, cols), _hankel(u, 0, i, cols),
                                      _hankel(y, 0, i, cols), _hankel(y, i, i, cols)], 0))
    if not blocks:
        raise SubspaceError(f"linear: the training records are shorter than {2 * i} samples "
                            "(two subspace horizons)")
    H = np.concatenate(blocks, 1) / np.sqrt(sum(b.shape[1] for b in blocks))
    m, p = us[0].shape[1], ys[0].shape[1]
    if H.shape[1] < H.shape[0]:
        raise SubspaceError(f"linear: {H.shape[1]} Hankel columns for {H.shape[0]} rows; "
                            "give longer training records")
    L = np.linalg.qr(H.T, mode="r").T  # type: ignore[attr-defined]  # mode r: R only; H = L Q
    a, b = i * m, i * m + i * (m + p)
    L32 = L[b:, a:b]
    U, s, _ = np.linalg.svd(L32, full_matrices=False)
    if n > len(s) or s[n - 1] <= 1e-12 * s[0]:
        raise SubspaceError(f"linear: order {n} exceeds the rank of the data (singular "
                            f"values {np.round(s[:n + 1], 6).tolist()})")
    O = U[:, :n] * np.sqrt(s[:n])
    C = O[:p]
    Ad = np.linalg.lstsq(O[:-p], O[p:], rcond=None)[0]
    return Ad, C, s


def output_error_ls(Ad: np.ndarray, C: np.ndarray, us: Sequence[np.ndarray],
                    ys: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray, list]:
    """``(Bd (n, m), cd (n,), [x0_r (n,)])`` minimising the free-run output error of
    ``x_{k+1} = Ad x_k + Bd u_k + cd``, ``y = C x`` over the records (linear LS)."""
    n, p, m = Ad.shape[0], C.shape[0], us[0].shape[1]
    R = len(us)
    nb = n * m + n
    rows, rhs = [], []
    for r, (u, y) in enumerate(zip(us, ys, strict=True)):
        T = len(y)
        reg = np.zeros((T, p, nb + n * R))
        # state sensitivities: dx/dBd[a, b], dx/dcd[a], dx/dx0[a]
        sB = np.zeros((n, nb))
        sX = np.eye(n)
        for k in range(T):
            reg[k, :, :nb] = C @ sB
            reg[k, :, nb + n * r:nb + n * (r + 1)] = C @ sX
            drive = np.zeros((n, nb))
            for a in range(n):
                drive[a, a * m:(a + 1) * m] = u[k]
                drive[a, n * m + a] = 1.0
            sB = Ad @ sB + drive
            sX = Ad @ sX
        rows.append(reg.reshape(T * p, -1))
        rhs.append(y.reshape(-1))
    theta = np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)[0]
    Bd = theta[:n * m].reshape(n, m)
    cd = theta[n * m:nb]
    x0 = [theta[nb + n * r:nb + n * (r + 1)] for r in range(R)]
    return Bd, cd, x0


def simulate_discrete(Ad, Bd, cd, x0, u) -> np.ndarray:
    """States (T, n) of the discrete model from ``x0`` under ``u`` (T, m)."""
    x = np.empty((len(u), len(x0)))
    x[0] = x0
    for k in range(len(u) - 1):
        x[k + 1] = Ad @ x[k] + Bd @ u[k] + cd
    return x


def identify_linear(us: Sequence[np.ndarray], ys: Sequence[np.ndarray], n: int,
                    period: float, horizon: int | None = None) -> dict[str, np.ndarray]:
    """Continuous-time ``{A, B, c, C}`` (module docstring) from normalised records."""
    from torchdnn.training.fit import continuous_linear_model

    i = horizon or max(n + 1, 10)
    Ad, C, _ = moesp(us, ys, n, i)
    Ad, adjusted = _positive_real_modes(Ad)
    Bd, cd, x0 = output_error_ls(Ad, C, us, ys)
    xs = np.concatenate([simulate_discrete(Ad, Bd, cd, x0[r], us[r]) for r in range(len(us))])
    scale = xs.std(0).clip(1e-9)
    Ad = Ad * scale[None, :] / scale[:, None]
    Bd, cd, C = Bd / scale[:, None], cd / scale, C * scale[None, :]
    cont = continuous_linear_model(Ad, Bd, cd, period)
    if cont is None:
        ev = np.linalg.eigvals(Ad)
        raise SubspaceError(f"linear: the discrete-time model of order {n} has no real "
                            f"continuous-time equivalent (eigenvalues {np.round(ev, 4).tolist()}"
                            "; one on the negative real axis or at 0): try another --order")
    A, B, c = cont
    return {"A": A, "B": B, "c": c, "C": C, "Ad": Ad, "Bd": Bd, "cd": cd,
            "adjusted_eigenvalues": adjusted}


def _positive_real_modes(Ad: np.ndarray, floor: float = 0.05
                         ) -> tuple[np.ndarray, list[list[float]]]:
    """``Ad`` with each real eigenvalue below ``floor`` (on the negative real axis or
    near 0: no real continuous-time equivalent, a mode that flips sign every sample, or
    one faster than the sampling) replaced by ``max(|lambda|, floor)``; the replaced
    ``[old, new]`` pairs. A noisy or short record gives such a spurious mode; the
    output-error refinement then adjusts the model."""
    ev, V = np.linalg.eig(Ad)
    real = np.abs(ev.imag) <= 1e-9 * max(1.0, np.abs(ev).max())
    bad = real & (ev.real < floor)
    if not bad.any() or np.linalg.cond(V) > 1e8:
        return Ad, []
    new = ev.copy()
    new[bad] = np.maximum(np.abs(ev.real[bad]), floor)
    out = np.real(V @ np.diag(new) @ np.linalg.inv(V))
    return out, [[float(a.real), float(b.real)] for a, b in zip(ev[bad], new[bad],
                                                                  strict=True)]
