"""Multicomponent nonideal distillation column (book ch. 10, eqs. 10.1-10.12, Table 1).

``n = 15`` stages (1 = total condenser, ``n`` = reboiler), ``m = 5`` components, feed on
stage ``f = 8``. The state is the liquid mole fractions ``x_ij`` (75 ODEs, book 10.1/10.8);
everything else is algebraic and solved inside the right-hand side:

* stage temperatures ``T_i`` from the bubble-point equation ``sum_j x_ij p_j(T_i) = P_i``
  (10.6) by batched Newton, warm-started from the last solve (book: "the previous
  temperature as the initial temperature"), to a relative residual below ``newton_tol``
  (default 1e-10), else :class:`BubblePointError` naming stage, time and sample;
* vapour fractions from Raoult's law (10.7), ``y_ij = x_ij p_j(T_i) / P_i``, evaluated as
  ``x_ij p_j / sum_k x_ik p_k`` (equal at the bubble point; exact normalisation keeps
  ``sum_j x_ij = 1`` invariant to rounding instead of to the Newton residual);
* tray holdups ``M_i = CS g(x_i)`` (A9.2), ``g = sum_j x_ij rho_j / sum_j x_ij MW_j`` the
  liquid molar density, ``CS`` the liquid volume on a tray;
* internal flows ``Phi = (V_2, L_2, ..., V_{n-1}, L_{n-1})`` from the energy (10.9) and
  holdup (10.10) balances, the pentadiagonal linear system ``A Phi = B`` (10.11-10.12),
  solved per sample by batched LU (``torch.linalg.solve``).

Condenser and reboiler holdups ``M_D``, ``M_B`` are constant, so ``D = V_2 - R_L`` and
``B = L_{n-1} - R_V`` close their total balances. Inputs ``u = (R_L, R_V)`` (mol/s);
disturbances ``feed = (L_f, V_f)`` (mol/s) and the feed composition ``z_feed`` (5,) as wired
signals. Output ``y = (x_{15,5}, x_{1,1})``. A negative ``D``, ``B`` or internal flow stops the
run with :class:`InfeasibleOperation` naming the balance and the time: nothing is clipped.

Choices the book leaves open (documented in :meth:`DistillationColumn.notes`):

* units: T in degrees Rankine (Table 1 T1 is the normal boiling point: VP1 = 14.7 psia),
  P in psia, enthalpies in Btu/mol (``C*j = HCAP*_j MW_j``), flows in mol/s, holdups mol;
* pressure linear from ``P_top`` on stage 1 to ``P_bottom`` on stage n;
* liquid densities (not in Table 1) ``rho = (0.55, 0.62, 0.70, 0.75, 0.85)`` g/cm^3,
  light to heavy hydrocarbon-like; ``CS`` = tray area (72 in diameter) x weir height
  (0.75 in) = 50.0 l (the Francis crest over the weir neglected, as the book's
  ``M_i = CS_i g(x_i)`` has no flow dependence);
* ``M_D = M_B = 500`` mol;
* feed: liquid ``L_f`` of composition ``z`` at its bubble point at ``P_f``, and vapour
  ``V_f`` in equilibrium with it (``y_F = z p(T_F) / P_f``): a flashed two-phase feed;
  default ``z = (0.15, 0.15, 0.13, 0.12, 0.45)`` (the book gives none), chosen so that
  the book's second set point (x11, x155) = (0.3, 0.9) is attainable:
  ``z1 / 0.3 + z5 / 0.9 = 1`` (:func:`sharp_split_outputs`). No feed makes more than
  one of the three set points attainable: (0.3, 0.8) and (0.3, 0.9) share x11, and the
  attainable curve ``z1 / x11 + z5 / x155 = 1`` meets the line x11 = 0.3 once (README,
  "Column control"; tests/studies/column/test_reachable_set_points.py);
* energy balance 10.9 with the book's ``dh_i/dx_ij = T_i C3_j`` (T frozen over the step,
  ``enthalpy="book"``) or the total derivative including ``dT_i/dx_ij`` of the bubble
  point (``enthalpy="exact"``), or constant molar overflow ``V_i = V_{i+1}`` (+ ``V_f``
  on the feed stage; ``enthalpy="equimolar"``, the book's "ideal case"). With Table 1 the
  book energy balance is infeasible from uniform starts within 15-150 s (the reflux, at
  the condenser's bubble point hundreds of R below stage 2, condenses the vapour there:
  ``D = V_2 - R_L < 0``; HVAP / HCAPL is only ~167 R while the boiling points span
  350 R), so the experiments use ``"equimolar"``. The nonideal-flow variant that runs:
  ``enthalpy="exact"`` with ``vapour_feed="same"`` started from the equimolar steady
  state (20 000 s and on, x11 = 0.273, x155 = 0.9996 at the nominal inputs); every other
  combination of balance, vapour feed and start we tried fails within 0-110 s
  (tests/plants/test_distillation_energy.py, README table);
* ``vapour_feed="same"``: the vapour feed has the liquid's composition ``z`` (used by the
  experiments: the overall feed composition is then ``z``).

Every choice not in the book, in one place: :data:`RECONSTRUCTION` (numbered; in every
column experiment's ``config.json`` under ``notes.reconstruction`` and in the README).

Stiffness: a component that is dilute on a hot stage has a large K value (K_1 ~ 10^3 at
the bottom), which gives modes ``-V K / M`` of order 1-10 1/s, while the compositions
settle in thousands of seconds: the column is stiff (ratio ~10^5). Simulate it with
``method="lsoda"``, ``"bdf"`` or ``"radau"`` (scipy's stiff solvers with the Jacobian
from torch, :mod:`torchdnn.sim.stiff`); the solvers call :meth:`DistillationColumn.solve`
thousands of times, so it is written for few torch operations per call.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchdnn.plants.base import Plant, register_plant
from torchdnn.plants.column_checks import (
    check_flow_solution,
    check_flows,
    check_fractions,
    check_operating_inputs,
)
from torchdnn.plants.column_data import (
    HCAPL,
    HCAPV,
    HVAP,
    IN_TO_DM,
    MW,
    RECONSTRUCTION,
    RHO,
    T1,
    T2,
    VP1,
    VP2,
    BubblePointError,
)
from torchdnn.plants.column_steady import steady_state
from torchdnn.sim.component import Signals, StateDict
from torchdnn.validation import positive


def _t(values, dtype=torch.float64) -> Tensor:
    return torch.as_tensor(values, dtype=dtype)


@register_plant("distillation")
class DistillationColumn(Plant):
    """Multicomponent nonideal distillation column (book 10.1-10.12); see the module doc.

    State ``x`` (75,) = ``x_ij`` stage-major (``x.view(B, 15, 5)``, stage 1 = condenser).
    Inputs ``u`` (2,) = (R_L, R_V) mol/s, ``feed`` (2,) = (L_f, V_f) mol/s, ``z_feed`` (5,);
    unwired inputs take the nominal values ``u_nominal``, ``feed_nominal``, ``z_nominal``.
    Output ``y`` (2,) = (x_{15,5}, x_{1,1}).

    ``enthalpy``: ``"book"`` (10.9 as printed, ``dh/dx_j = T C3_j``) or ``"exact"``.
    ``x0``: (75,), (B, 75) or None (uniform start: every stage at ``z_nominal``).
    """

    A_vp: Tensor
    B_vp: Tensor
    C1: Tensor
    C2: Tensor
    C3: Tensor
    MW: Tensor
    rho_molar: Tensor
    P: Tensor
    u_nominal: Tensor
    feed_nominal: Tensor
    z_nominal: Tensor

    m = 2
    input_names = ("u", "feed", "z_feed")
    output_names = ("y",)
    feedthrough = ()

    def __init__(self, x0=None, *, stages: int = 15, feed_stage: int = 8,
                 P_top: float = 19.7, P_bottom: float = 21.2, weir_height: float = 0.75,
                 column_diameter: float = 72.0, rho=RHO, M_D: float = 500.0,
                 M_B: float = 500.0, u_nominal=(4.0, 3.5), feed_nominal=(2.0, 2.0),
                 z_nominal=(0.15, 0.15, 0.13, 0.12, 0.45), enthalpy: str = "book",
                 vapour_feed: str = "equilibrium",
                 newton_tol: float = 1e-10, newton_max_iter: int = 50):
        if stages < 4:
            raise ValueError(f"stages: expected >= 4 (condenser, reboiler and 2 trays), "
                             f"got {stages}")
        if not 2 <= feed_stage <= stages - 1:
            raise ValueError(f"feed_stage: expected an internal stage in [2, {stages - 1}], "
                             f"got {feed_stage}")
        for name, v in (("P_top", P_top), ("P_bottom", P_bottom), ("weir_height", weir_height),
                        ("column_diameter", column_diameter), ("M_D", M_D), ("M_B", M_B),
                        ("newton_tol", newton_tol)):
            positive(name, v)
        if vapour_feed not in ("equilibrium", "same"):
            raise ValueError(f"vapour_feed: expected 'equilibrium' or 'same', got {vapour_feed!r}")
        self.vapour_feed = vapour_feed
        if enthalpy not in ("book", "exact", "equimolar"):
            raise ValueError(f"enthalpy: expected 'book', 'exact' or 'equimolar', got "
                             f"{enthalpy!r}")
        self.stages, self.nc, self.feed_stage = int(stages), 5, int(feed_stage)
        self.n = self.stages * self.nc
        z = _t(z_nominal)
        if z.shape != (5,) or (z < 0).any() or abs(float(z.sum()) - 1) > 1e-12:
            raise ValueError(f"z_nominal: expected 5 fractions >= 0 summing to 1, got {z_nominal}")
        if x0 is None:
            x0 = z.repeat(self.stages)
        for name, v in (("u_nominal", u_nominal), ("feed_nominal", feed_nominal)):
            check_flows(name, v)
        check_fractions(x0, self.stages)
        super().__init__(x0)
        self.enthalpy, self.newton_tol, self.newton_max_iter = enthalpy, newton_tol, newton_max_iter
        self.M_D, self.M_B = float(M_D), float(M_B)
        self.P_top, self.P_bottom = float(P_top), float(P_bottom)
        self.weir_height, self.column_diameter = float(weir_height), float(column_diameter)
        mw, t1, t2 = _t(MW), _t(T1), _t(T2)
        Bc = torch.log(_t(VP2) / _t(VP1)) / (1 / t2 - 1 / t1)  # ln VP = A + B / T
        Ac = torch.log(_t(VP1)) - Bc / t1
        C2, C3 = _t(HCAPV) * mw, _t(HCAPL) * mw
        C1 = (C3 - C2) * t1 + _t(HVAP) * mw
        rho_t = _t(rho)
        if rho_t.shape != (5,) or (rho_t <= 0).any():
            raise ValueError(f"rho: expected 5 positive densities (g/cm^3), got {rho}")
        P = P_top + (P_bottom - P_top) * torch.arange(self.stages, dtype=torch.float64) \
            / (self.stages - 1)
        for name, val in (("A_vp", Ac), ("B_vp", Bc), ("C1", C1), ("C2", C2), ("C3", C3),
                          ("MW", mw), ("rho_molar", rho_t * 1000.0), ("P", P),
                          ("u_nominal", _t(u_nominal)), ("feed_nominal", _t(feed_nominal)),
                          ("z_nominal", z)):
            self.register_buffer(name, val)
        # tray liquid volume (l): area x weir height, inches -> dm
        self.CS = math.pi * (column_diameter * IN_TO_DM / 2) ** 2 * weir_height * IN_TO_DM
        self._index = self._band_index()
        self._const_cache: dict[tuple, dict[str, Tensor]] = {}
        #: last bubble-point solution ``1/T`` per (batch size, dtype): the stiff solvers
        #: alternate B = 1 right-hand sides with batched Jacobians, and each keeps its own
        self._s_warm: dict[tuple, Tensor] = {}
        self._t_fail = math.nan

    # ------------------------------------------------------------------ layout
    def _band_index(self) -> tuple[Tensor, Tensor]:
        """(row, col) of the nonzeros of A (10.12), in the order ``_band_values`` fills."""
        ni = self.stages - 2
        rows, cols = [], []
        for r in range(ni):  # internal stage r + 2; unknowns V at 2r, L at 2r + 1
            E, H = 2 * r, 2 * r + 1
            if r > 0:
                rows += [E, H]
                cols += [2 * r - 1, 2 * r - 1]        # a_i, d_i on L_{i-1}
            rows += [E, H, H]
            cols += [2 * r, 2 * r, 2 * r + 1]         # -c_i, -f_i on V_i; 1 on L_i
            if r < ni - 1:
                rows += [E, H]
                cols += [2 * r + 2, 2 * r + 2]        # b_i, e_i on V_{i+1}
        return torch.tensor(rows), torch.tensor(cols)

    # ------------------------------------------------------------------ Plant API
    def has_default_input(self, name: str) -> bool:
        return name in ("u", "feed", "z_feed")

    def default_input(self, name, batch, dtype, device) -> Tensor:
        v = {"u": self.u_nominal, "feed": self.feed_nominal, "z_feed": self.z_nominal}[name]
        return v.to(dtype=dtype, device=device).expand(batch, -1)

    def measure(self, x: Tensor) -> Tensor:
        """``y = (x_{n,5}, x_{1,1})`` (B, 2): heavy key at the bottom, light key at the top."""
        return torch.stack([x[..., self.n - 1], x[..., 0]], -1)

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        x = state["x"]
        u, feed, z = (batch_input(inputs[k], x.shape[0], k, s)
                      for k, s in (("u", 2), ("feed", 2), ("z_feed", 5)))
        return {"x": self.solve(t, x, u, feed, z)["dx"]}

    def equations(self, t: Tensor, x: Tensor, u: Tensor) -> Tensor:
        b = x.shape[0]
        feed = self.feed_nominal.to(x).expand(b, -1)
        z = self.z_nominal.to(x).expand(b, -1)
        return self.solve(t, x, u, feed, z)["dx"]

    # ------------------------------------------------------------------ algebra
    def bubble_point(self, X: Tensor, P: Tensor, t: Tensor | float = math.nan,
                     s0: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Batched Newton on ``G(s) = ln sum_j x_j exp(A_j + B_j s) - ln P = 0``, ``s = 1/T``
        (book 10.6). ``G`` is a log-sum-exp of lines in ``s``: convex and decreasing, so
        Newton converges from any start. ``X`` (B, K, 5), ``P`` (K,) psia; ``s0`` (B, K)
        warm start (default: the composition-weighted mean of the pure boiling points).

        Returns ``T`` (B, K) R, ``w = x_j p_j(T)`` (B, K, 5) psia and the relative
        residual ``sum_j x_j p_j / P - 1`` (B, K). Raises :class:`BubblePointError`."""
        const = self._constants(X)
        A, B = const["A_vp"], const["B_vp"]
        lnP = torch.log(P.to(X))
        if s0 is None:
            Tb = B / (lnP.unsqueeze(-1) - A)  # pure-component boiling points at P
            s = (X.clamp_min(0) * Tb).sum(-1).reciprocal()
        else:
            s = s0
        tol = 0.1 * self.newton_tol
        for it in range(self.newton_max_iter + 1):
            w = X * torch.exp(A + B * s.unsqueeze(-1))
            S = w.sum(-1)
            G = torch.log(S) - lnP
            g = float(torch.linalg.vector_norm(G, math.inf))  # max |G|
            if g <= tol:  # False for NaN (S <= 0) too
                break
            if it == self.newton_max_iter or not math.isfinite(g):  # S <= 0 makes g NaN / inf
                if not bool((S > 0).all()):
                    self._bubble_error(~(S > 0), t, "sum_j x_ij p_j <= 0 or not finite "
                                       "(negative fractions)")
                if it == self.newton_max_iter:
                    self._bubble_error(~(G.abs() <= tol), t,
                                       f"no convergence in {it} Newton steps, |ln residual| = "
                                       f"{g:.3g}")
            s = s - G * S / (w * B).sum(-1)
        resid = torch.expm1(G)
        if not float(resid.abs().max()) < self.newton_tol:
            self._bubble_error(resid.abs() >= self.newton_tol, t, "residual above newton_tol")
        return s.reciprocal(), w, resid

    def _bubble_error(self, bad: Tensor, t, why: str):
        sample, k = (int(v) for v in torch.nonzero(bad)[0])
        stage = "feed" if k >= self.stages else k + 1
        raise BubblePointError(
            f"bubble point (book 10.6) failed on stage {stage} of sample {sample} at "
            f"t = {float(t):.6g} s: {why}", stage=k + 1, time=float(t), sample=sample)

    def solve(self, t: Tensor | float, x: Tensor, u: Tensor, feed: Tensor, z: Tensor,
              check: bool = True) -> dict[str, Tensor]:
        """All algebraic quantities and ``dx`` at state ``x`` (B, 75).

        Returns ``dx`` (B, 75), ``T`` (B, n) R, ``y_vap`` (B, n, 5), ``L``, ``V``, ``M``
        (B, n) (``L_1 = R_L``, ``L_n = B``; ``V_1 = 0``, ``V_n = R_V``; ``M_1 = M_D``,
        ``M_n = M_B``), ``D``, ``B`` (B,), ``y_feed`` (B, 5), ``T_feed`` (B,),
        ``bubble_residual`` (B, n + 1) (the last column is the feed).

        Cost: one call is a few hundred small torch operations (the stiff solvers call it
        thousands of times), so the checks take one combined test on the good path and
        the enthalpies are formed only where the energy balance uses them."""
        n, f = self.stages, self.feed_stage - 1
        b = x.shape[0]
        X = x.reshape(b, n, 5)
        RL, RV = u[:, 0], u[:, 1]
        FL, FV = feed[:, 0], feed[:, 1]
        if check and not (float(u.min()) > 0 and float(feed.min()) >= 0):  # NaN fails too
            check_operating_inputs(t, RL, RV, FL, FV)
        const = self._constants(x)
        Xall = torch.cat([X, z.unsqueeze(1)], 1)
        Pall = const["P_all"]
        key = (b, x.dtype, x.device)
        Tall, W, resid = self.bubble_point(Xall, Pall, t, self._s_warm.get(key))
        self._s_warm[key] = Tall.reciprocal().detach()
        Yall = W / W.sum(-1, keepdim=True)  # Raoult 10.7 normalised (= x p / P at the bubble pt)
        T, Y, TF, YF = Tall[:, :n], Yall[:, :n], Tall[:, n], Yall[:, n]
        if self.vapour_feed == "same":
            YF = z
        rho, mw = const["rho_molar"], const["MW"]
        num, den = (X * rho).sum(-1), (X * mw).sum(-1)
        gdens = num / den                               # molar density (mol/l), A9.2
        gM = (rho * den.unsqueeze(-1) - mw * num.unsqueeze(-1)) / (den**2).unsqueeze(-1)
        gM = gM / gdens.unsqueeze(-1)                   # (dg/dx_j) / g = CS (dg/dx_j) / M

        k = slice(1, n - 1)                             # internal stages 2..n-1
        Xk, Xu, Yk, Yd = X[:, k], X[:, 0:n - 2], Y[:, k], Y[:, 2:n]
        gMk, xf, gMf = gM[:, k], X[:, f], gM[:, f]
        a, bb, c, eL, eV = self._energy_rows(X, T, Y, W[:, :n], TF, YF, z, Xk, Xu, Yk, Yd)
        d = (gMk * (Xu - Xk)).sum(-1) - 1.0             # 10.10 / 10.11
        e = (gMk * (Yd - Xk)).sum(-1) - 1.0
        ff = (gMk * (Yk - Xk)).sum(-1) - 1.0
        ni = n - 2
        vals = [a[:, 1:], d[:, 1:], -c, -ff, torch.ones_like(c), bb[:, :-1], e[:, :-1]]
        Amat = self._assemble(vals, b, ni, const["band"])
        mL = (gMf * (z - xf)).sum(-1) - 1.0
        mV = (gMf * (YF - xf)).sum(-1) - 1.0
        # B of 10.12: the known flows R_L (top row), R_V (bottom row) and the feed moved to
        # the right-hand side (rows 0, ni - 1 and f - 1, added in that order)
        known = torch.stack([torch.stack([a[:, 0], d[:, 0]], -1) * RL[:, None],
                             torch.stack([bb[:, -1], e[:, -1]], -1) * RV[:, None],
                             torch.stack([FL * eL + FV * eV, FL * mL + FV * mV], -1)], 1)
        rhs = x.new_zeros(b, ni, 2).index_add_(1, const["rhs_rows"], -known)
        phi, info = torch.linalg.solve_ex(Amat, rhs.reshape(b, 2 * ni))
        Vi, Li = phi[:, 0::2], phi[:, 1::2]
        D = Vi[:, 0] - RL
        Bf = Li[:, -1] - RV
        if check and not (float(phi.min()) > 0 and float(D.min()) > 0 and float(Bf.min()) > 0
                          and not bool(info.any())):
            check_flow_solution(t, info, Vi, Li, D, Bf)
        zero, M_D, M_B = self._end_columns(x)
        RL1, RV1 = RL[:, None], RV[:, None]
        L = torch.cat([RL1, Li, Bf[:, None]], 1)
        V = torch.cat([zero, Vi, RV1], 1)
        M = torch.cat([M_D, self.CS * gdens[:, k], M_B], 1)
        # every stage's balance in one form (10.1/10.8): the condenser has no liquid from
        # above (L_0 = 0) and no vapour of its own (V_1 = 0), the reboiler no vapour from
        # below (V_{n+1} = 0), so the zero flows drop those terms exactly
        Lup = torch.cat([zero, RL1, Li], 1).unsqueeze(-1)
        Vdn = torch.cat([Vi, RV1, zero], 1).unsqueeze(-1)
        Xup = torch.cat([X[:, :1], X[:, :n - 1]], 1)
        Ydn = torch.cat([Y[:, 1:], Y[:, n - 1:]], 1)
        inner = Lup * (Xup - X) + Vdn * (Ydn - X) - V.unsqueeze(-1) * (Y - X)
        inner[:, f] += FL[:, None] * (z - xf) + FV[:, None] * (YF - xf)
        dX = inner / M.unsqueeze(-1)
        return {"dx": dX.reshape(b, self.n), "T": T, "y_vap": Y, "L": L, "V": V, "M": M,
                "D": D, "B": Bf, "y_feed": YF, "T_feed": TF, "bubble_residual": resid}

    def _energy_rows(self, X, T, Y, W, TF, YF, z, Xk, Xu, Yk, Yd):
        """Coefficients of the energy balance (10.9 / 10.11) on the internal stages,
        ``a``, ``b``, ``c`` (B, n - 2), and of the feed, ``eL``, ``eV`` (B,) (``W`` (B, n, 5)
        = ``x_ij p_j(T_i)`` of the bubble point); constant
        molar overflow: ``a = 0``, ``b = c = -1``, ``eL = 0``, ``eV = -1``."""
        n, f = self.stages, self.feed_stage - 1
        if self.enthalpy == "equimolar":  # equal molar latent heats: V_i = V_{i+1} (+ V_f)
            const = self._constants(X)
            key = ("equimolar", X.shape[0])
            if key not in const:  # constants: made once per batch size
                ones = torch.ones_like(T[:, 1:n - 1])
                const[key] = (torch.zeros_like(ones), -ones, -ones, torch.zeros_like(TF),
                              -torch.ones_like(TF))
            return const[key]
        const = self._constants(X)
        C1, C2, C3 = const["C1"], const["C2"], const["C3"]
        cL = (X * C3).sum(-1)
        h = T * cL                                      # 10.4
        H = (Y * (C1 + C2 * T.unsqueeze(-1))).sum(-1)
        hF = TF * (z * C3).sum(-1)
        HF = (YF * (C1 + C2 * TF.unsqueeze(-1))).sum(-1)
        gE = T.unsqueeze(-1) * C3                       # dh_i/dx_ij (book: T frozen)
        if self.enthalpy == "exact":
            Bv = const["B_vp"]
            pp = torch.exp(const["A_vp"] + Bv / T.unsqueeze(-1))  # p_j(T_i)
            dT = pp * (T**2).unsqueeze(-1) / (W * Bv).sum(-1, keepdim=True)
            gE = gE + cL.unsqueeze(-1) * dT
        k = slice(1, n - 1)
        hk, hu, Hk, Hd, gEk = h[:, k], h[:, 0:n - 2], H[:, k], H[:, 2:n], gE[:, k]
        a = (gEk * (Xu - Xk)).sum(-1) - (hu - hk)       # 10.9 / 10.11
        bb = (gEk * (Yd - Xk)).sum(-1) - (Hd - hk)
        c = (gEk * (Yk - Xk)).sum(-1) - (Hk - hk)
        xf, gEf, hf = X[:, f], gE[:, f], h[:, f]
        eL = (gEf * (z - xf)).sum(-1) - (hF - hf)
        eV = (gEf * (YF - xf)).sum(-1) - (HF - hf)
        return a, bb, c, eL, eV

    def _assemble(self, vals: list[Tensor], b: int, ni: int, band: Tensor) -> Tensor:
        """Pentadiagonal ``A`` (B, 2 ni, 2 ni) of 10.12 from the coefficient rows
        ``[a_{3..}, d_{3..}, -c, -f, 1, b_{..n-2}, e_{..n-2}]``: one scatter of their
        concatenation to the flat positions ``band`` (:meth:`_band_positions`)."""
        flat = torch.cat(vals, -1)
        A = flat.new_zeros(b, 4 * ni * ni)
        A[:, band] = flat
        return A.view(b, 2 * ni, 2 * ni)

    def _band_positions(self) -> Tensor:
        """Flat position ``row * 2 ni + col`` in ``A`` of each entry of ``cat(vals)``
        (:meth:`_assemble`), from the (row, col) layout of :meth:`_band_index`."""
        ni = self.stages - 2
        off = {"a": 0, "d": ni - 1, "c": 2 * (ni - 1), "f": 3 * ni - 2, "1": 4 * ni - 2,
               "b": 5 * ni - 2, "e": 6 * ni - 3}
        order = []  # position in cat(vals) of the nonzeros in the order of _band_index
        for r in range(ni):
            if r > 0:
                order += [off["a"] + r - 1, off["d"] + r - 1]
            order += [off["c"] + r, off["f"] + r, off["1"] + r]
            if r < ni - 1:
                order += [off["b"] + r, off["e"] + r]
        rows, cols = self._index
        band = torch.empty(len(order), dtype=torch.long)
        band[torch.tensor(order)] = rows * (2 * ni) + cols
        return band

    def _constants(self, x: Tensor) -> dict[str, Tensor]:
        """The buffers :meth:`solve` uses, in ``x``'s dtype and device, made once per
        dtype/device (``.to()`` of the module clears them): ``A_vp``, ``B_vp``, ``MW``,
        ``rho_molar``, the enthalpy coefficients ``C1``-``C3``, ``P_all`` (the stage
        pressures and the feed's, (n + 1,)), the flat band positions of A and the rows of
        B that take the known flows."""
        key = (x.dtype, x.device)
        got = self._const_cache.get(key)
        if got is None:
            f = self.feed_stage - 1
            got = {name: getattr(self, name).to(x) for name in ("A_vp", "B_vp", "MW",
                                                                  "rho_molar", "C1", "C2",
                                                                  "C3")}
            got["P_all"] = torch.cat([self.P, self.P[f:f + 1]]).to(x)
            got["band"] = self._band_positions().to(x.device)
            got["rhs_rows"] = torch.tensor([0, self.stages - 3, f - 1], device=x.device)
            self._const_cache[key] = got
        return got

    def _end_columns(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(B, 1) columns 0, ``M_D`` and ``M_B`` (mol), made once per batch size and
        holdups (so a holdup set after construction is seen)."""
        const = self._constants(x)
        key = ("ends", x.shape[0], self.M_D, self.M_B)
        if key not in const:
            zero = x.new_zeros(x.shape[0], 1)
            const[key] = (zero, zero + self.M_D, zero + self.M_B)  # type: ignore[index,assignment]  # cached beside
        return const[key]  # type: ignore[index,return-value]  # the named constants

    def _apply(self, fn, *args, **kwargs):
        self._const_cache = {}
        return super()._apply(fn, *args, **kwargs)

    def steady_state(self, u=None, feed=None, z=None, x_guess=None, *, tol: float = 1e-12,
                     max_iter: int = 300) -> Tensor:
        """Steady state ``f(x) = 0`` (75,) at constant inputs:
        :func:`~torchdnn.plants.column_steady.steady_state` of this column."""
        return steady_state(self, u, feed, z, x_guess, tol=tol, max_iter=max_iter)

    def inventory(self, x: Tensor, M: Tensor) -> Tensor:
        """Component holdups ``sum_i M_i x_ij`` (B, 5) mol."""
        return (M.unsqueeze(-1) * x.reshape(*x.shape[:-1], self.stages, 5)).sum(-2)

    def notes(self) -> dict[str, object]:
        return {
            "units": "T in R, P in psia, h/H in Btu/mol (C*j = HCAP*_j MW_j), flows mol/s, "
                     "holdups mol",
            "pressure": f"linear from {self.P_top} psia (stage 1) to {self.P_bottom} psia "
                        f"(stage {self.stages})",
            "holdup": f"M_i = CS g(x_i), g = sum x rho / sum x MW, CS = tray area x weir "
                      f"height = {self.CS:.2f} l, rho = {tuple(self.rho_molar.tolist())} g/l "
                      f"(chosen; not in Table 1); M_D = {self.M_D}, M_B = {self.M_B} mol",
            "feed": "liquid L_f of composition z at its bubble point at P_f plus vapour V_f "
                    "in equilibrium with it (y_F = z p(T_F) / P_f)",
            "enthalpy": {"book": "energy balance 10.9 with dh/dx_j = T C3_j (book, T frozen)",
                         "exact": "energy balance 10.9 with dh/dx_j = T C3_j + cL dT/dx_j",
                         "equimolar": "energy balance replaced by constant molar overflow "
                                      "V_i = V_{i+1} (+ V_f on the feed stage)"}[self.enthalpy],
            "raoult": "y = x p / sum x p (= x p / P at the bubble point): sum y = 1 exactly",
            "flows": "pentadiagonal A Phi = B (10.12), batched LU (torch.linalg.solve_ex)",
            "reconstruction": dict(RECONSTRUCTION),
        }


def batch_input(v: Tensor, b: int, name: str, width: int) -> Tensor:
    """Input ``name`` (width,) or (B, width) expanded to (b, width)."""
    if v.dim() == 1:
        v = v.unsqueeze(0)
    if v.shape[-1] != width:
        raise ValueError(f"DistillationColumn: input {name} has {v.shape[-1]} columns, "
                         f"expected {width}")
    return v.expand(b, width)
