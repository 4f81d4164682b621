"""The closed loops of the neuro-tracking experiments (book ch. 6-7): identifier + law +
direct linearisation + compensator, and the PID / LQR baselines; see
:mod:`torchdnn.studies.tracking.experiments` for the controller."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch

from torchdnn.control.baselines import LQRController, PIDController
from torchdnn.control.compensators import (
    DerivativeEstimateCompensator,
    ExactCompensator,
    LocalOptimalCompensator,
    PlantDrift,
    SlidingModeCompensator,
)
from torchdnn.control.linearization import CompensatedInput, DirectLinearization, InputAverage
from torchdnn.control.performance import PerformanceIndex
from torchdnn.control.qp import box_constraints
from torchdnn.control.reference import (
    FilteredErrorReference,
)
from torchdnn.control.saturation import Saturation
from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.laws.base import identifier_wiring
from torchdnn.laws.riccati import RiccatiLaw
from torchdnn.sim import ClosedLoop
from torchdnn.sim.blocks import SampleSelect

LAMBDA_CH7 = (0.84, 0.74, 0.84)  # book ch. 7 (as printed)


def plant_input_matrix(plant) -> torch.Tensor:
    """``B = df/du`` (n, m) of a plant ``x' = f(t, x) + B u`` at its initial state (the
    identifier of ch. 7, ``... + u``, shares the plant's known input channel: I for Lorenz,
    ``e_2`` for Duffing, ``diag(1/C1, 1/C2, 1/L)`` for Chua)."""
    x0 = plant.x0.to(torch.float64).reshape(1, plant.n)
    u0 = torch.zeros(1, plant.m, dtype=torch.float64)
    t0 = torch.tensor(0.0, dtype=torch.float64)
    J = torch.autograd.functional.jacobian(lambda u: plant.equations(t0, x0, u), u0)
    return J.reshape(plant.n, plant.m).detach()


def neuro_tracking_loop(plant, ref, *, A: float = -8.0, x_hat0=None, law: str = "sliding",
                        law_P: float = 20.0, tau: float = 0.01, law_boundary: float = 0.0,
                        K1: float = 5000.0, compensator: str = "local-optimal",
                        R: float = 0.3, Lambda=LAMBDA_CH7, Q: float = 1.0, gain: float = 1.0,
                        k_sliding: float = 10.0, boundary: float = 0.0, comp_tau=None,
                        u_bounds: tuple[float, float] | None = None, Rc: float = 0.3,
                        chain: tuple | None = None, riccati: str = "algebraic",
                        riccati_Lambda_w: float = 1e4) -> ClosedLoop:
    """Plant + reference (outputs/states ``x``, ``dx``) + identifier + law + controller.

    ``compensator``: ``"none"``, ``"exact"``, ``"sliding"``, ``"derivative"``,
    ``"local-optimal"``; ``u_bounds = (lo, hi)``: the local-optimal QP with the box
    constraint ``lo <= u1 + u2 <= hi`` (A0 = [I; -I]), and the plant input is also
    saturated to the box (a :class:`Saturation` block; inactive when the QP holds).
    ``chain = (pairs, c)``: under-actuated plants track through a
    :class:`FilteredErrorReference` (Duffing: ``([(0, 1)], c)``). ``comp_tau``: the
    derivative-estimate window (default ``tau``). The identifier's input matrix is the
    plant's (:func:`plant_input_matrix`).

    ``riccati`` (local optimal only): ``"algebraic"`` (P of 6.25, constant), or ``P_c(t)``
    from 6.75 with ``R_t = Lambda + W1 W1^T / riccati_Lambda_w``, ``Q_t = Q`` (the
    weight-independent part kept at the ch. 7 values, so ``P_c(0)`` is the algebraic P):
    ``"differential"`` integrates the book's ``-P' = A^T P + P A + P R_t P + Q_t`` forward
    (its solution repels: with the fast ch. 7 weights it leaves the positive cone),
    ``"differential_stable"`` the same right-hand side with reversed sign
    (:class:`~torchdnn.control.observer_tracking.StableDifferentialRiccati`).
    """
    comp = {"compensator": compensator, "k_sliding": k_sliding, "boundary": boundary,
            "comp_tau": comp_tau, "u_bounds": u_bounds}
    return compensator_variants_loop(
        plant, ref, {"": comp}, A=A, x_hat0=x_hat0, law=law, law_P=law_P, tau=tau,
        law_boundary=law_boundary, K1=K1, R=R, Lambda=Lambda, Q=Q, gain=gain, Rc=Rc,
        chain=chain, riccati=riccati, riccati_Lambda_w=riccati_Lambda_w)


def compensator_variants_loop(plant, ref, variants: Mapping[str, Mapping], *,
                              A: float = -8.0, x_hat0=None, law: str = "sliding",
                              law_P: float = 20.0, tau: float = 0.01,
                              law_boundary: float = 0.0, K1: float = 5000.0, R: float = 0.3,
                              Lambda=LAMBDA_CH7, Q: float = 1.0, gain: float = 1.0,
                              Rc: float = 0.3, chain: tuple | None = None,
                              riccati: str = "algebraic",
                              riccati_Lambda_w: float = 1e4) -> ClosedLoop:
    """The loop of :func:`neuro_tracking_loop` with several compensators as one batch:
    sample b runs the compensator of the b-th entry of ``variants`` (``tag -> {"compensator",
    "k_sliding", "boundary", "comp_tau", "u_bounds"}``, as in :func:`neuro_tracking_loop`;
    simulate with ``batch = len(variants)``).

    Every sample carries the same identifier, law and blocks; a variant's compensator
    ``comp_<tag>`` (and ``drift_<tag>``, ``sat_<tag>``, ...) is evaluated for every sample,
    and :class:`~torchdnn.sim.blocks.SampleSelect` chains (``u2_<tag>``, ``usat_<tag>``) pick
    per sample its ``u2`` (zero for ``"none"``) and, for a ``u_bounds`` variant, the
    saturated input. The applied input is ``u.value`` (``sat.u`` or ``ctl.u`` of a single
    variant). A single variant with tag ``""`` is :func:`neuro_tracking_loop` itself, with
    its block names (``comp``, ``drift``, ``sat``, ``dre``, ...) and no select blocks.
    """
    if not variants:
        raise ValueError("variants: expected at least one compensator variant")
    single = len(variants) == 1
    tags = list(variants)
    if single and tags != [""]:
        raise ValueError("variants: a single variant must have the tag ''")
    n, m = plant.n, plant.m
    B = plant_input_matrix(plant)
    dnn = DNNIdentifier(n, m, A=A, x_hat0=x_hat0 if x_hat0 is not None else torch.zeros(n),
                        input_matrix=B, dtype=torch.float64)
    comps = {"plant": plant, "ref": ref, "dnn": dnn}
    rx, rdx = "ref.x", "ref.dx"
    w: dict[str, str] = {}
    if chain is not None:
        comps["chain"] = FilteredErrorReference(chain[0], chain[1])
        w |= {"chain.x": "plant.x", "chain.x_ref": "ref.x", "chain.dx_ref": "ref.dx"}
        rx, rdx = "chain.x", "chain.dx"
    u_src = "ctl.u"
    bounded = [t for t in tags if variants[t].get("u_bounds") is not None]
    for t in bounded:
        lo, hi = variants[t]["u_bounds"]
        sat = _name("sat", t)
        comps[sat] = Saturation(lo, hi)
        w[f"{sat}.u"] = "ctl.u"
    if single and bounded:
        u_src = "sat.u"
    elif not single:
        u_src = _select_chain(comps, w, "usat", tags, {t: f"{_name('sat', t)}.u"
                                                      for t in bounded}, "ctl.u", "u")
    w |= identifier_wiring(u=u_src)  # the sliding-mode law reads the averaged u instead
    w |= {"lin.x_hat": "dnn.x_hat", "lin.W1": "law.W1", "lin.x_ref": rx, "lin.dx_ref": rdx,
          "ctl.u1": "lin.u1", "ctl.G_pinv": "lin.G_pinv", "plant.u": u_src,
          "perf.x": "plant.x", "perf.x_ref": "ref.x", "perf.u": u_src}
    if law == "sliding":
        from torchdnn.laws.sliding_mode import SlidingModeLaw

        comps["law"] = SlidingModeLaw(dnn, P=law_P, tau=tau, boundary_layer=law_boundary)
        comps["avg"] = InputAverage(m, tau)
        w |= {"law.u": "avg.u_avg", "avg.u": u_src, "avg.U": "avg.U"}
    elif law == "riccati":
        comps["law"] = RiccatiLaw(dnn, K1=K1, P=1.0)
    else:
        raise ValueError(f"law: expected 'sliding' or 'riccati', got {law!r}")
    comps["lin"] = DirectLinearization(dnn)
    Am = A * torch.eye(n, dtype=torch.float64)
    u2 = {}
    for t in tags:
        v = variants[t]
        kind = v.get("compensator", "local-optimal")
        c = _compensator(kind, t, comps, w, plant, dnn, Am, B, rx, tau=tau, R=R,
                         Lambda=Lambda, Q=Q, gain=gain, k_sliding=v.get("k_sliding", 10.0),
                         boundary=v.get("boundary", 0.0), comp_tau=v.get("comp_tau"),
                         u_bounds=v.get("u_bounds"), riccati=riccati,
                         riccati_Lambda_w=riccati_Lambda_w)
        if c is not None:
            u2[t] = c
    if single and u2:
        w["ctl.u2"] = u2[""]
    elif u2 and not single:
        w["ctl.u2"] = _select_chain(comps, w, "u2", tags, u2, None, "u2sel")
    comps["ctl"] = CompensatedInput()
    comps["perf"] = PerformanceIndex(n, m, Qc=1.0, Rc=Rc)
    return ClosedLoop(comps, w)


def _name(block: str, tag: str) -> str:
    """A variant's block name: ``block`` for the single variant (tag ``""``), else
    ``block_tag``."""
    return f"{block}_{tag}" if tag else block


def _select_chain(comps, w, block, tags, chosen, default, last) -> str:
    """Wire :class:`SampleSelect` blocks so that sample b reads ``chosen[tags[b]]`` (a
    signal) where given, else ``default`` (a signal, or zero when ``None``); the last
    block is named ``last``. Returns the selected signal."""
    src = default
    picked = [t for t in tags if t in chosen]
    for i, t in enumerate(picked):
        name = last if i == len(picked) - 1 else _name(block, t)
        comps[name] = SampleSelect([u == t for u in tags])
        w[f"{name}.a"] = chosen[t]
        if src is not None:
            w[f"{name}.b"] = src
        src = f"{name}.value"
    return src


def _compensator(kind, tag, comps, w, plant, dnn, Am, B, rx, *, tau, R, Lambda, Q, gain,
                 k_sliding, boundary, comp_tau, u_bounds, riccati,
                 riccati_Lambda_w) -> str | None:
    """Add the compensator ``kind`` of variant ``tag`` (blocks ``comp_<tag>``, ...) to
    ``comps`` / ``w``; returns its ``u2`` signal (``None`` for ``"none"``)."""
    n, m = plant.n, plant.m
    comp = _name("comp", tag)
    if kind == "exact":
        drift = _name("drift", tag)
        comps[drift] = PlantDrift(plant)
        comps[comp] = ExactCompensator(dnn)
        w |= {f"{drift}.x": "plant.x", f"{comp}.x": "plant.x", f"{comp}.x_hat": "dnn.x_hat",
              f"{comp}.dx": f"{drift}.dx", f"{comp}.W1": "law.W1"}
    elif kind == "sliding":
        comps[comp] = SlidingModeCompensator(Am, k_sliding, boundary=boundary)
        w |= {f"{comp}.x": "plant.x", f"{comp}.x_ref": rx}
    elif kind == "derivative":
        comps[comp] = DerivativeEstimateCompensator(Am, tau if comp_tau is None else comp_tau)
        w |= {f"{comp}.x": "plant.x", f"{comp}.x_hat": "dnn.x_hat"}
    elif kind == "local-optimal":
        lam = torch.as_tensor(Lambda, dtype=torch.float64)[:n] if not isinstance(
            Lambda, float) else Lambda
        kw = {}
        if u_bounds is not None:
            # box on the plant input u = B^+ (u1 + u2): A0 = [B^+; -B^+] (= [I; -I] for Lorenz)
            A0, B0 = box_constraints(u_bounds[0], u_bounds[1], m)
            kw["A0"], kw["B0"] = A0 @ torch.linalg.pinv(B), B0
            w[f"{comp}.u1"] = "lin.v1"
        comps[comp] = LocalOptimalCompensator(R=R, A=Am, Lambda=lam, Q=Q, gain=gain, **kw)
        w |= {f"{comp}.x": "plant.x", f"{comp}.x_ref": rx}
        if riccati != "algebraic":
            from torchdnn.control.differential_riccati import DifferentialRiccati
            from torchdnn.control.observer_tracking import (
                StableDifferentialRiccati,
                WeightedRiccatiTerms,
            )

            if riccati not in ("differential", "differential_stable"):
                raise ValueError("riccati: expected 'algebraic', 'differential' or "
                                 f"'differential_stable', got {riccati!r}")
            cls = DifferentialRiccati if riccati == "differential" else \
                StableDifferentialRiccati
            terms, dre = _name("pc_terms", tag), _name("dre", tag)
            comps[terms] = WeightedRiccatiTerms(lam, Q, n=n, Lambda_w=riccati_Lambda_w)
            comps[dre] = cls(Am, lam, Q, P0=comps[comp].P, n=n)
            w |= {f"{terms}.W1": "law.W1", f"{dre}.R": f"{terms}.R", f"{dre}.Q": f"{terms}.Q",
                  f"{comp}.P": f"{dre}.P"}
    elif kind == "none":
        return None
    else:
        raise ValueError(f"compensator: unknown {kind!r}")
    return f"{comp}.u2"


def baseline_loop(plant, ref, kind: str | Sequence[str], *, x_op=None, Kp: float = 20.0,
                  Ki: float = 50.0, Kd: float = 0.0, Rc: float = 0.3, lqr_Q: float = 100.0,
                  lqr_R: float = 1.0, chain_c: float = 2.0) -> ClosedLoop:
    """Plant + reference + a baseline (``"pid"`` or ``"lqr"``) + performance index.

    PID: ``u = B^+ (-Kp e - Ki int e)``; for a single input on ``x2`` (Duffing) the PID acts
    on the same filtered error ``s = e2 + chain_c e1`` as the neuro-controller
    (:class:`FilteredErrorReference`), i.e. ``Kp``, ``Ki`` rows ``(chain_c, 1)``.
    ``kind`` a sequence of several baselines: one batch, sample b driven by ``kind[b]``
    (controllers ``ctl_<kind>``, the applied input picked by :class:`SampleSelect` as
    ``u.value``; simulate with ``batch = len(kind)``); one kind: its controller is ``ctl``.
    """
    kinds = (kind,) if isinstance(kind, str) else tuple(kind)
    if not kinds:
        raise ValueError("kind: expected a baseline or a sequence of them, got none")
    n, m = plant.n, plant.m
    B = plant_input_matrix(plant)
    Kp_m: float | torch.Tensor
    Ki_m: float | torch.Tensor
    Kp_m, Ki_m = Kp, Ki
    if m < n:
        row = torch.zeros(n, n, dtype=torch.float64)
        row[-1, -2], row[-1, -1] = chain_c, 1.0
        Kp_m, Ki_m = Kp * row, Ki * row
    w: dict[str, str]
    comps, w = {"plant": plant, "ref": ref}, {}
    for k in kinds:
        name = "ctl" if len(kinds) == 1 else f"ctl_{k}"
        if k == "pid":
            comps[name] = PIDController(n, Kp=Kp_m, Ki=Ki_m, Kd=Kd, input_matrix=B)
            w |= {f"{name}.x": "plant.x", f"{name}.x_ref": "ref.x"}
        elif k == "lqr":
            comps[name] = LQRController(plant, x_op, Q=lqr_Q, R=lqr_R)
            w |= {f"{name}.x": "plant.x", f"{name}.x_ref": "ref.x", f"{name}.dx_ref": "ref.dx"}
        else:
            raise ValueError(f"baseline: expected 'pid' or 'lqr', got {k!r}")
    u = "ctl.u" if len(kinds) == 1 else _select_chain(
        comps, w, "u", kinds, {k: f"ctl_{k}.u" for k in kinds[1:]}, f"ctl_{kinds[0]}.u", "u")
    w |= {"plant.u": u, "perf.x": "plant.x", "perf.x_ref": "ref.x", "perf.u": u}
    comps["perf"] = PerformanceIndex(n, m, Qc=1.0, Rc=Rc)
    return ClosedLoop(comps, w)


__all__ = ["plant_input_matrix", "neuro_tracking_loop", "compensator_variants_loop",
           "baseline_loop", "LAMBDA_CH7"]
