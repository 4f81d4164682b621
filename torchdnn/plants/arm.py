"""Two-link planar robot manipulator with uncertain, time-varying friction (book 8.1-8.5)."""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.linalg.matrices import batched_matvec, cast
from torchdnn.plants.base import Plant, register_plant
from torchdnn.validation import positive

#: book 8.5: nominal friction coefficients kappa0 (2, 4) acting on v = (q1', sgn q1', q2', sgn q2');
#: the last entry prints illegibly ("0.8 O.i"): 0.8 is our assumption (KAPPA0_LAST_ASSUMED)
KAPPA0 = ((0.8, 0.8, 0.0, 0.0), (0.0, 0.0, 0.8, 0.8))
#: the assumed value of kappa0[1, 3] (Coulomb coefficient of joint 2), see KAPPA0
KAPPA0_LAST_ASSUMED = 0.8
#: book 8.5: "v1 = v2 = 0.4", the viscous coefficients of 8.1's friction matrix (option)
VISCOUS_BOOK = (0.4, 0.4)
#: book 8.5: dkappa(t) = w (KAPPA_SIN sin(w t) + KAPPA_COS cos(w t)); the book prints every
#: entry with the factor w ("0.5 w sin wt, 0.9 w cos wt, 0.2 w sin wt, 0.6 w cos wt")
KAPPA_SIN = ((0.5, 0.0, 0.0, 0.0), (0.0, 0.0, 0.2, 0.0))
KAPPA_COS = ((0.0, 0.9, 0.0, 0.0), (0.0, 0.0, 0.0, 0.6))
#: ``variation`` presets: ``"book"`` multiplies dkappa by w (book 8.5, default); ``"no-w"``
#: is the earlier form of this library without it (half the variation for w = 2)
VARIATIONS = ("book", "no-w")


@register_plant("two-link-arm")
class TwoLinkArm(Plant):
    """Two-link manipulator ``M(q) q'' + W1(q, q') + W2(t, q') = tau`` (book 8.1).

    State ``x = (q1, q2, q1', q2')`` (rad, rad/s), input ``u = tau`` (B, 2) in N m,
    output ``y = x``. Point masses at the link tips (the M of book 8.1):
    ``M11 = (m1+m2) a1^2 + m2 a2^2 + 2 m2 a1 a2 c2``, ``M12 = m2 a2^2 + m2 a1 a2 c2``,
    ``M22 = m2 a2^2``; ``W1 = C(q, q') q' + g(q)`` with the Christoffel form
    ``C = m2 a1 a2 s2 [[-q2', -(q1'+q2')], [q1', 0]]`` (so ``M' - 2C`` is skew, Property 2)
    and ``g = ((m1+m2) g a1 c1 + m2 g a2 c12, m2 g a2 c12)`` (angles from the horizontal);
    friction ``W2 = kappa(t) v``, ``v = (q1', sgn q1', q2', sgn q2')``,
    ``kappa(t) = kappa0 + dkappa(t)``,
    ``dkappa = w [[0.5 sin wt, 0.9 cos wt, 0, 0], [0, 0, 0.2 sin wt, 0.6 cos wt]]``
    (book 8.5, w = 2 rad/s; ``variation="book"``, the default). With the factor w the
    coefficients change sign part of the time: the Coulomb coefficient of joint 1,
    ``0.8 + 1.8 cos 2t``, is negative whenever ``cos 2t < -4/9`` (35 % of the time), that
    of joint 2, ``0.8 + 1.2 cos 2t``, when ``cos 2t < -2/3`` (27 %), and the viscous one of
    joint 1, ``0.8 + sin 2t``, when ``sin 2t < -0.8`` (20 %): the "friction" then feeds
    energy in. ``variation="no-w"`` is the earlier form without the factor w (the preset
    :meth:`without_w_factor`).

    ``friction``: ``"exact"`` (sign), ``"tanh"`` (``sgn s ~ tanh(s / eps)``) or ``"none"``.
    Defaults m1 = m2 = 1.53 kg, l1 = l2 = 0.365 m, g = 9.81 m/s^2 (book 8.5; the book's
    r1 = r2 = 0.1 enters no equation and is left out). x(0) = 0.

    Decisions on the printed friction data:

    1. **Assumed entry.** The last entry of kappa0 (joint 2's Coulomb coefficient) prints
       illegibly ("0.8 O.i"); ``KAPPA0_LAST_ASSUMED = 0.8`` (as its three neighbours) is
       our assumption (``--show-config`` of the arm experiments says so).
    2. **Viscous v1 = v2 = 0.4.** 8.1 writes the friction matrix as
       ``kappa = [[v1, k1, 0, 0], [0, 0, v2, k2]]`` on ``v = (q1', sgn q1', q2',
       sgn q2')``, so v1, v2 are the viscous entries of kappa; 8.5 prints
       ``v1 = v2 = 0.4`` and, for the same entries, ``kappa0[0, 0] = kappa0[1, 2] =
       0.8``. The text supports either number for those entries, not both: the default
       keeps the printed kappa0 (the matrix is the fuller statement and the reproduced
       results use it); ``viscous=VISCOUS_BOOK`` (or any (v1, v2)) puts v1, v2 in place
       of kappa0's viscous entries (dkappa unchanged).
    """

    kappa0: Tensor
    kappa_sin: Tensor
    kappa_cos: Tensor
    _dg0: Tensor
    _dgc: Tensor
    _Cv: Tensor
    _Ga: Tensor
    _gv: Tensor
    _Gs: Tensor
    _e1: Tensor
    _neg_e1: Tensor
    _e2: Tensor
    _m22: Tensor

    n, m = 4, 2
    x0_default = (0.0, 0.0, 0.0, 0.0)

    def __init__(self, m1: float = 1.53, m2: float = 1.53, l1: float = 0.365,
                 l2: float = 0.365, g: float = 9.81, friction: str = "exact",
                 eps: float = 0.01, w: float = 2.0, kappa0=KAPPA0, kappa_sin=KAPPA_SIN,
                 kappa_cos=KAPPA_COS, variation: str = "book", viscous=None, x0=None):
        super().__init__(x0)
        # read-only (properties below): the model constants are made from them once
        self._params = {"m1": positive("m1", m1), "m2": positive("m2", m2),
                        "a1": positive("l1", l1), "a2": positive("l2", l2), "g": float(g)}
        if friction not in ("exact", "tanh", "none"):
            raise ValueError(f"friction: expected 'exact', 'tanh' or 'none', got {friction!r}")
        self.friction_mode = friction
        self.eps, self.w = positive("eps", eps), float(w)
        if variation not in VARIATIONS:
            raise ValueError(f"variation: expected one of {VARIATIONS}, got {variation!r}")
        self.variation = variation
        for name, k in (("kappa0", kappa0), ("kappa_sin", kappa_sin), ("kappa_cos", kappa_cos)):
            k = torch.as_tensor(k, dtype=torch.float64)
            if k.shape != (2, 4):
                raise ValueError(f"{name}: expected shape (2, 4), got {tuple(k.shape)}")
            self.register_buffer(name, k)
        if viscous is not None:  # decision 2: v1, v2 in kappa0's viscous entries
            v = torch.as_tensor(viscous, dtype=torch.float64).reshape(-1)
            if v.shape != (2,) or not bool(torch.isfinite(v).all()):
                raise ValueError(f"viscous: expected (v1, v2) finite (N m s/rad), got "
                                 f"{viscous!r}")
            self.kappa0 = self.kappa0.clone()
            self.kappa0[0, 0], self.kappa0[1, 2] = v[0], v[1]
        self._register_model_constants()

    m1 = property(lambda self: self._params["m1"], doc="link 1 mass (kg), read-only")
    m2 = property(lambda self: self._params["m2"], doc="link 2 mass (kg), read-only")
    a1 = property(lambda self: self._params["a1"], doc="link 1 length (m), read-only")
    a2 = property(lambda self: self._params["a2"], doc="link 2 length (m), read-only")
    g = property(lambda self: self._params["g"], doc="gravity (m/s^2), read-only")

    @classmethod
    def without_w_factor(cls, **kwargs) -> TwoLinkArm:
        """Preset: the earlier friction variation ``dkappa = KAPPA_SIN sin wt + KAPPA_COS
        cos wt`` without the book's factor w (``variation="no-w"``)."""
        return cls(variation="no-w", **kwargs)

    # ------------------------------------------------------------------ model terms
    def _register_model_constants(self) -> None:
        """The constant matrices of the model terms (non-persistent buffers, so that
        ``to(dtype)`` casts them), so that each term is a few whole-tensor operations
        (a traced step runs every operation with a fixed cost) with the same
        floating-point operations per entry as the formulas: ``C = h(q2) (q' Cv)``
        reshaped, ``g = (cos(q Ga) * gv) Gs``, the diagonal of ``M`` as ``dg0 + dgc cos q2``.
        Made once: the masses, lengths and g are read-only properties."""
        m1, m2, a1, a2, g = self.m1, self.m2, self.a1, self.a2, self.g
        kd = m2 * a2**2
        consts = {
            # (M22, M11) = dg0 + dgc cos q2: the diagonal of M, swapped, for the 2x2 solve
            "_dg0": [kd, (m1 + m2) * a1**2 + kd],
            "_dgc": [0.0, 2 * m2 * a1 * a2],
            # q' Cv = (-q2', -(q1' + q2'), q1', 0): the rows of C / h
            "_Cv": [[0.0, -1.0, 1.0, 0.0], [-1.0, -1.0, 0.0, 0.0]],
            # q Ga = (q1, q1 + q2); gv: the gravity coefficients; Gs: g1 = p1 + p2, g2 = p2
            "_Ga": [[1.0, 1.0], [0.0, 1.0]],
            "_gv": [(m1 + m2) * g * a1, m2 * g * a2],
            "_Gs": [[1.0, 0.0], [1.0, 1.0]],
            "_e1": [1.0, 0.0],
            "_neg_e1": [-1.0, 0.0],
            "_e2": [0.0, 1.0],
            "_m22": [kd],
        }
        for name, value in consts.items():
            self.register_buffer(name, torch.tensor(value, dtype=torch.float64),
                                 persistent=False)
        # M11 > |M12| for all q (both linear in cos q2: checked at cos q2 = -1, 1): the LU
        # of M needs no row exchange (inverse_inertia)
        m11 = [(m1 + m2) * a1**2 + kd + 2 * m2 * a1 * a2 * c for c in (-1.0, 1.0)]
        m12 = [kd + m2 * a1 * a2 * c for c in (-1.0, 1.0)]
        self._lu_keeps_rows = all(x > abs(y) for x, y in zip(m11, m12, strict=True))

    def inertia(self, q: Tensor) -> Tensor:
        """Inertia matrix ``M(q)`` (book 8.1), ``q`` (B, 2) -> (B, 2, 2), kg m^2."""
        c2 = torch.cos(q[..., 1:2])
        m1, m2, a1, a2 = self.m1, self.m2, self.a1, self.a2
        m11 = (m1 + m2) * a1**2 + m2 * a2**2 + 2 * m2 * a1 * a2 * c2
        m12 = m2 * a2**2 + m2 * a1 * a2 * c2
        m22 = torch.full_like(c2, m2 * a2**2)
        return torch.cat([m11, m12, m12, m22], -1).reshape(*q.shape[:-1], 2, 2)

    def inverse_inertia(self, q: Tensor) -> Tensor:
        """``M(q)^-1`` (B, 2, 2), 1/(kg m^2), equal to ``torch.linalg.inv(inertia(q))``.

        Where ``M11 > |M12|`` for every q (checked once from the masses and lengths; true
        for the book's arm) LAPACK's LU factorisation keeps the row order, and its
        operations are written out: ``l = M12 / M11``, ``u = M22 - l M12``, second row
        ``(-l, 1) / u``, first row ``((1, 0) - M12 row2) / M11`` (the reciprocals as
        LAPACK forms them): a dozen elementwise operations instead of a batched LU (~50 us
        per call in a traced step). Otherwise ``torch.linalg.inv``."""
        if not self._lu_keeps_rows:
            return torch.linalg.inv(self.inertia(q))
        c2 = torch.cos(q[..., 1:2])
        m1, m2, a1, a2 = self.m1, self.m2, self.a1, self.a2
        m11 = (m1 + m2) * a1**2 + m2 * a2**2 + 2 * m2 * a1 * a2 * c2  # as in inertia
        m12 = m2 * a2**2 + m2 * a1 * a2 * c2
        ell = m12 / m11
        inv_u = 1 / (cast(self._m22, q) - ell * m12)
        row2 = (ell * cast(self._neg_e1, q) + cast(self._e2, q)) * inv_u  # (-l, 1) / u
        row1 = (cast(self._e1, q) - m12 * row2) * (1 / m11)
        return torch.cat([row1, row2], -1).reshape(*q.shape[:-1], 2, 2)

    def coriolis(self, q: Tensor, qd: Tensor) -> Tensor:
        """Coriolis/centrifugal matrix ``C(q, q')`` (B, 2, 2) with ``C q'`` the velocity part
        of ``W1`` (book 8.1) and ``M' - 2C`` skew-symmetric."""
        h = self.m2 * self.a1 * self.a2 * torch.sin(q[..., 1:2])
        return (h * (qd @ cast(self._Cv, qd))).reshape(*qd.shape[:-1], 2, 2)

    def gravity(self, q: Tensor) -> Tensor:
        """Gravity torques (the ``g`` part of ``W1``, book 8.1), (B, 2) N m:
        ``g2 = m2 g a2 c12``, ``g1 = (m1 + m2) g a1 c1 + g2``."""
        return (torch.cos(q @ cast(self._Ga, q)) * cast(self._gv, q)) @ cast(self._Gs, q)

    def potential(self, q: Tensor) -> Tensor:
        """Potential energy with ``gravity = dP/dq``, (B,) J."""
        s1, s12 = torch.sin(q[..., 0]), torch.sin(q[..., 0] + q[..., 1])
        return self.g * ((self.m1 + self.m2) * self.a1 * s1 + self.m2 * self.a2 * s12)

    def kappa(self, t: Tensor | float) -> Tensor:
        """``kappa(t) = kappa0 + dkappa(t)`` (book 8.5), (2, 4); ``dkappa`` carries the
        factor ``w`` unless ``variation="no-w"``."""
        t = cast(t, self.kappa0) if isinstance(t, torch.Tensor) else \
            torch.as_tensor(t, dtype=self.kappa0.dtype)
        amp = self.w if self.variation == "book" else 1.0
        return self.kappa0 + amp * (self.kappa_sin * torch.sin(self.w * t)
                                    + self.kappa_cos * torch.cos(self.w * t))

    def friction(self, t: Tensor | float, qd: Tensor) -> Tensor:
        """Friction torques ``W2 = kappa(t) v`` (book 8.1, 8.5), ``qd`` (B, 2) -> (B, 2)."""
        if self.friction_mode == "none":
            return torch.zeros_like(qd)
        sgn = torch.sign(qd) if self.friction_mode == "exact" else torch.tanh(qd / self.eps)
        v = torch.stack([qd, sgn], -1).reshape(*qd.shape[:-1], 4)
        k = cast(self.kappa(t), qd)
        return v @ k.T

    def energy(self, x: Tensor) -> Tensor:
        """Total mechanical energy ``q'^T M q' / 2 + P(q)`` (B,) J, ``x`` (B, 4)."""
        q, qd = x[..., :2], x[..., 2:]
        kin = 0.5 * torch.einsum("...i,...ij,...j->...", qd, self.inertia(q), qd)
        return kin + self.potential(q)

    def equations(self, t: Tensor, x: Tensor, u: Tensor) -> Tensor:
        """``q'' = M^{-1} (tau - C q' - g - W2)`` (book 8.1)."""
        q, qd = x[..., :2], x[..., 2:]
        rhs = (u - batched_matvec(self.coriolis(q, qd), qd) - self.gravity(q)
               - self.friction(t, qd))
        # closed-form 2x2 solve (faster than torch.linalg.solve for tiny batched systems):
        # q'' = ((M22, M11) rhs - M12 (rhs2, rhs1)) / (M11 M22 - M12^2)
        c2 = torch.cos(q[..., 1:2])
        dg = c2 * cast(self._dgc, x) + cast(self._dg0, x)
        m12 = self.m2 * self.a1 * self.a2 * c2 + self.m2 * self.a2**2
        det = dg.prod(-1, keepdim=True) - m12 * m12
        return torch.cat([qd, (dg * rhs - m12 * rhs.flip(-1)) / det], -1)

    def extra_repr(self) -> str:
        return f"n=4, m=2, friction={self.friction_mode!r}, variation={self.variation!r}"
