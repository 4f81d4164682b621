"""Adaptive NN backstepping for strict-feedback delay plants (Ge, Hong & Lee 2003)."""

import math

import pytest
import torch

from torchdnn.control.backstepping import AdaptiveBackstepping
from torchdnn.control.backstepping_blocks import DelayBounds, SineReference, StateDerivativeSensor
from torchdnn.control.backstepping_loop import backstepping_loop
from torchdnn.identifiers.rbf import RBFNetwork
from torchdnn.plants.delay import GeExamplePlant, GeThirdOrderPlant, delay_loop
from torchdnn.sim import simulate

DT = torch.float64


def _signals(ctrl, seed=0, batch=3):
    """Random signals with every |z_i| well outside the band (the design is smooth there)."""
    n = ctrl.n
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.rand(*s, generator=g, dtype=DT) * 2 - 1  # noqa: E731
    x = 0.8 * r(batch, n)
    xd = 0.5 * r(batch, n + 1)
    dx = r(batch, max(n - 1, 0))
    Ws = [0.3 * r(batch, net.N) for net in ctrl.nets]
    I = 0.05 * torch.rand(batch, n, generator=g, dtype=DT) + 0.01
    dI = 0.02 * r(batch, n)
    return x, xd, dx, Ws, I, dI


def _fd(fn, v, h=1e-6):
    """Central differences of fn (B,) -> (B,) per column of v (B, d): (B, d)."""
    cols = []
    for j in range(v.shape[1]):
        e = torch.zeros_like(v)
        e[:, j] = h
        cols.append((fn(v + e) - fn(v - e)) / (2 * h))
    return torch.stack(cols, -1)


@pytest.mark.parametrize("order", [2, 3])
def test_autograd_partials_match_finite_differences(order):
    plant = GeExamplePlant() if order == 2 else GeThirdOrderPlant()
    ctrl = AdaptiveBackstepping(plant, per_dim=2, box=1.0)
    x, xd, dx, Ws, I, dI = _signals(ctrl)
    base = ctrl.design(x, xd, dx, Ws, I, dI)
    assert bool((base["p"][:, :-1] == 1).all()), base["z"]  # smooth region: band inactive
    for i in range(order - 1):  # alpha_{i+1} and its partials (Z_{i+2}, omega_{i+1})
        def alpha_of_x(xx, _i=i):
            return ctrl.design(xx, xd, dx, Ws, I, dI)["alpha"][:, _i]
        fd = _fd(alpha_of_x, x)[:, :i + 1]
        # central differences, h = 1e-6 on O(1..100) functions: truncation ~1e-10,
        # rounding ~1e-10 * |alpha| / h; 1e-6 relative is far below any formula error
        torch.testing.assert_close(base["dalpha_dx"][i], fd, rtol=1e-6, atol=1e-7)
        # omega_i: the directional derivative along (x_d', W', I') at fixed x
        direction_xd = torch.cat([xd[:, 1:], torch.zeros(xd.shape[0], 1, dtype=DT)], -1)

        def alpha_of_s(s, _i=i, _dir=direction_xd):
            s = s[:, :1]
            Ws_s = [w + s * d for w, d in zip(Ws, base["dW"], strict=True)]
            out = ctrl.design(x, xd + s * _dir, dx, Ws_s, I + s * dI, dI)
            return out["alpha"][:, _i]
        zero = torch.zeros(x.shape[0], 1, dtype=DT)
        fd_omega = _fd(alpha_of_s, zero)[:, 0]
        torch.testing.assert_close(base["omega"][:, i], fd_omega, rtol=1e-6, atol=1e-7)
    # x_n = u does not feed back into alpha_{n-1}: its partial is exactly zero
    fd_last = _fd(lambda xx: ctrl.design(xx, xd, dx, Ws, I, dI)["alpha"][:, order - 2],
                  x)[:, order - 1]
    assert float(fd_last.abs().max()) == 0.0


def test_design_formulas_for_the_first_step():
    """alpha_1 = p/gbar1 [-k1 z1 - W1^T S(Z1) - U1/z1] with the eq. 26 gain, by hand."""
    plant = GeExamplePlant()
    ctrl = AdaptiveBackstepping(plant, eps0=0.5, per_dim=2)
    x, xd, dx, Ws, I, dI = _signals(ctrl, seed=3)
    out = ctrl.design(x, xd, dx, Ws, I, dI)
    z1 = x[:, 0] - xd[:, 0]
    # int_0^1 gbar1(th z1 + yd) dth = 1 + yd^2 + yd z1 + z1^2 / 3 for gbar1 = 1 + x1^2
    yd = xd[:, 0]
    gint = 1 + yd ** 2 + yd * z1 + z1 ** 2 / 3
    k1 = (1 + gint) / 0.5 + (1 / 0.5) * I[:, 0] / z1 ** 2
    Z1 = torch.stack([x[:, 0], xd[:, 0], xd[:, 1]], -1)
    net = RBFNetwork(ctrl.nets[0].centres, 2.0)
    S1 = net.basis(Z1)
    U1 = 0.5 * x[:, 0] ** 2 * 0.2 ** 2
    alpha1 = (-k1 * z1 - (Ws[0] * S1).sum(-1) - U1 / z1) / (1 + x[:, 0] ** 2)
    torch.testing.assert_close(out["k"][:, 0], k1, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out["alpha"][:, 0], alpha1, rtol=1e-12, atol=1e-12)
    dW1 = 2.0 * (S1 * z1[:, None] - 0.2 * Ws[0])
    torch.testing.assert_close(out["dW"][0], dW1, rtol=1e-12, atol=1e-12)


def test_practical_switch_turns_control_and_adaptation_off_in_the_band():
    plant = GeExamplePlant()
    ctrl = AdaptiveBackstepping(plant, c_z=0.05, per_dim=2)
    x, xd, dx, Ws, I, dI = _signals(ctrl, seed=1, batch=2)
    x[:, 0] = xd[:, 0] + torch.tensor([0.049, -0.03], dtype=DT)  # |z1| < c_z
    out = ctrl.design(x, xd, dx, Ws, I, dI)
    assert bool((out["p"][:, 0] == 0).all())
    assert bool((out["alpha"][:, 0] == 0).all()) and bool((out["dW"][0] == 0).all())
    assert bool(torch.isfinite(out["alpha"]).all())


def test_reference_derivatives_are_exact():
    ref = SineReference([0.5, 0.5], [1.0, 0.5], order=3)
    t = torch.tensor(0.7, dtype=DT)
    v = ref(t)
    yd = lambda s: 0.5 * (math.sin(s) + math.sin(0.5 * s))  # noqa: E731
    assert abs(float(v[0]) - yd(0.7)) < 1e-15
    torch.testing.assert_close(v[1:], torch.tensor(
        [0.5 * (math.cos(0.7) + 0.5 * math.cos(0.35)),
         0.5 * (-math.sin(0.7) - 0.25 * math.sin(0.35)),
         0.5 * (-math.cos(0.7) - 0.125 * math.cos(0.35))], dtype=DT), rtol=0, atol=1e-15)


def test_derivative_sensor_matches_the_plant_rates():
    plant = GeThirdOrderPlant()
    sensor = StateDerivativeSensor(plant)
    loop = delay_loop(plant, others={"s": sensor},
                      wiring={"s.x": "plant.x", **{f"s.{i}": "plant.x"
                                                   for i in plant.delay_inputs}})
    tr = simulate(loop, (0.0, 1.0), 0.01, record_every=10, progress=False,
                  initial_history=plant.history_function("plant"))
    x = tr["plant.x"][:, 0]
    # the recorded dx at t_k against a central difference of the recorded states at
    # record spacing 0.1 s: O(0.1^2 |x'''|) ~ 1e-3
    fd = (x[2:, :2] - x[:-2, :2]) / 0.2
    torch.testing.assert_close(tr["s.dx"][1:-1, 0], fd, rtol=0, atol=5e-3)


def test_initial_integral_over_the_history():
    # history phi(s) = (1 + s, 0): U1 = 1/2 (1+s)^2 0.2^2, int_{-3}^0 = 0.02 * 9 / 3 * ...
    plant = GeExamplePlant(history=lambda s: torch.stack([1 + s, 0 * s]))
    ctrl = AdaptiveBackstepping(plant, per_dim=2)
    I0 = ctrl.initial_integral(2, DT, torch.device("cpu"))
    exact = 0.5 * 0.04 * ((1.0 ** 3) - (-2.0) ** 3) / 3  # int_{-3}^0 (1+s)^2 ds = 3
    torch.testing.assert_close(I0[:, 0], torch.full((2,), exact, dtype=DT), rtol=1e-12,
                               atol=0)
    assert bool((I0[:, 1] == 0).all())  # U2 = 1/2 x2^2 0.2^2 and x2 = 0


@pytest.mark.parametrize("kwargs, match", [
    ({"gamma": -1.0}, "gamma"),
    ({"sigma": 0.0}, "sigma"),
    ({"c_z": 0.0}, "c_z"),
    ({"c_z": [0.02, -0.1]}, "c_z"),
    ({"eps0": 2.5}, "eps0"),
    ({"tau_max": 1.5}, "below the plant delay"),
    ({"gamma": [1.0, 2.0, 3.0]}, "gamma"),
    ({"partials": "autograd"}, "partials"),
])
def test_bad_design_parameters_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        AdaptiveBackstepping(GeExamplePlant(), per_dim=2, **kwargs)


def test_wrong_assumptions_are_refused():
    plant = GeExamplePlant()
    good = DelayBounds.from_plant(plant)
    with pytest.raises(ValueError, match=r"sign\[1\] = -1 is wrong"):
        AdaptiveBackstepping(plant, DelayBounds(good.gbar, good.g0, good.rho, sign=(1, -1)))
    with pytest.raises(ValueError, match=r"g0\[1\]"):
        AdaptiveBackstepping(plant, DelayBounds(good.gbar, (1.0, 2.5), good.rho))
    with pytest.raises(ValueError, match=r"gbar\[1\]"):
        AdaptiveBackstepping(plant, DelayBounds([good.gbar[0], 3.0], good.g0, good.rho))
    with pytest.raises(ValueError, match=r"rho\[0\]"):
        AdaptiveBackstepping(plant, DelayBounds(good.gbar, good.g0, [[0.1], [0.0, 0.2]]))
    ctrl = AdaptiveBackstepping(plant, per_dim=2)
    with pytest.raises(ValueError, match="order n = 2"):
        backstepping_loop(plant, ctrl, SineReference([0.5], [1.0], order=1))
    x, xd, dx, Ws, I, dI = _signals(ctrl)
    with pytest.raises(ValueError, match="derivatives up to order n = 2"):
        ctrl.design(x, xd[:, :2], dx, Ws, I, dI)


def test_third_order_plant_bounds_are_accepted_with_a_negative_sign():
    ctrl = AdaptiveBackstepping(GeThirdOrderPlant(), per_dim=2)
    assert ctrl.sign == [1, -1, 1]
    with pytest.raises(ValueError, match=r"sign\[1\] = \+1 is wrong"):
        b = DelayBounds.from_plant(GeThirdOrderPlant())
        AdaptiveBackstepping(GeThirdOrderPlant(), DelayBounds(b.gbar, b.g0, b.rho))


def _closed_loop(t_end, dt, compensate, use_nn, **kw):
    plant = GeExamplePlant()
    ctrl = AdaptiveBackstepping(plant, compensate=compensate, use_nn=use_nn, **kw)
    ref = SineReference([0.5, 0.5], [1.0, 0.5], order=2)
    loop = backstepping_loop(plant, ctrl, ref)
    return simulate(loop, (0.0, t_end), dt, batch=len(compensate),
                    record_every=int(round(0.05 / dt)), progress=False,
                    initial_history=plant.history_function("plant"), on_divergence="freeze")


def test_closed_loop_is_bounded_and_the_error_shrinks_over_the_first_seconds():
    # 3 s of the second-order example (dt = 1e-2 to keep the default suite short), the full
    # controller and the variant without networks in one batch: z1(0) = 0.1; the full
    # controller brings |z1| to the band (c_z = 0.02). Measured: max |z1| on [2.5, 3] s
    # 0.034 (no networks: 0.35), max |x| 1.16, max |u| 4.5, max |W2| 1.7 (at dt = 5e-3:
    # 0.037, 0.35, 1.16, 3.3, 1.6); the bounds leave a factor >= 2.2
    tr = _closed_loop(3.0, 1e-2, [True, True], [True, False])
    assert tr.status == "ok", tr.message
    x, u = tr["plant.x"], tr["ctrl.u"]
    assert bool(torch.isfinite(x).all()) and float(x.abs().max()) < 3.0
    assert float(u.abs().max()) < 10.0
    late = tr.t >= 2.5
    assert float(tr["ctrl.z"][late, 0, 0].abs().max()) < 0.1
    assert float(tr["ctrl.z"][late, 1, 0].abs().max()) > 0.2  # without networks
    assert float(tr["ctrl.W2"][:, 0].norm(dim=-1).max()) < 4.0
    assert bool((tr["ctrl.I"] >= 0).all())


@pytest.mark.slow
def test_full_controller_beats_the_variant_without_delay_compensation():
    # docs/theory/backstepping.md: without the delay-window term the loop diverges at eps_i0 = 1
    # (measured here at t = 7.19 s for dt = 2e-3 and 7.20 s for 5e-3); the full
    # controller stays bounded over these 9 s with |z1| near the band
    tr = _closed_loop(9.0, 2e-3, [True, False], [True, True])
    assert tr.diverged_at is not None
    assert math.isnan(float(tr.diverged_at[0])), tr.message
    assert 5.0 < float(tr.diverged_at[1]) < 9.0, tr.message
    late = tr.t >= 5.0
    z1 = tr["ctrl.z"][late, 0, 0]
    # RMS |z1| on [5, 9] s measured 0.040 (the same run inside `delay-backstepping`;
    # nonn_ there: 0.16): 0.1 leaves a factor 2.5 and fails without networks
    assert float(z1.pow(2).mean().sqrt()) < 0.1


@pytest.mark.slow
def test_full_controller_is_bounded_at_dt_2e3_with_the_tightened_tuning():
    # bounded at dt = 2e-3 over the experiment's 40 s with eps_i0 = 0.25
    # (Remark 3.2's tightening, docs/theory/backstepping.md's "about 0.02"); the nominal eps_i0 = 1
    # loses tracking at 2e-3 and 1e-3 alike, depending on round-off (README). Measured
    # in `delay-backstepping --set dt=0.002 --set eps0=0.25`: RMS |z1| over t >= 10 s
    # 0.0187 (jvp) / 0.0188 (analytic), max 0.031 / 0.033: the bounds leave ~1.6x and
    # fail for the nominal tuning (RMS 0.073 where it stays bounded)
    tr = _closed_loop(40.0, 2e-3, [True], [True], eps0=0.25)
    assert tr.status == "ok" and math.isnan(float(tr.diverged_at[0])), tr.message
    late = tr.t >= 10.0
    z1 = tr["ctrl.z"][late, 0, 0]
    assert float(z1.pow(2).mean().sqrt()) < 0.03
    assert float(z1.abs().max()) < 0.05


def test_batched_variants_are_independent_samples():
    # one batch (full controller; nocomp + nonn with eps0 = 0.5 through a (B, n)
    # parameter) against single runs: the samples must not see each other (round-off
    # level differences only; 0.3 s is past the first switchings of the band)
    eps = torch.tensor([[1.0], [0.5]], dtype=DT)
    batched = _closed_loop(0.3, 5e-3, [True, False], [True, False], eps0=eps, per_dim=2)
    for b, (comp, nn, e) in enumerate([(True, True, 1.0), (False, False, 0.5)]):
        single = _closed_loop(0.3, 5e-3, [comp], [nn], eps0=e, per_dim=2)
        torch.testing.assert_close(batched["plant.x"][:, b], single["plant.x"][:, 0],
                                   rtol=0, atol=1e-10)
        torch.testing.assert_close(batched["ctrl.W2"][:, b], single["ctrl.W2"][:, 0],
                                   rtol=0, atol=1e-10)
        torch.testing.assert_close(batched["ctrl.I"][:, b], single["ctrl.I"][:, 0],
                                   rtol=0, atol=1e-12)


def test_sweep_figure_names_the_points_and_marks_a_cut_run():
    """delay-backstepping-sweep's z1.png: legend entries are design points in words
    (``eps_i0 = 0.25``, not ``eps00.25``) and a diverged run says where it was cut."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchdnn.studies.backstepping.experiments import sweep_z1_figure

    t = torch.linspace(0.0, 2.0, 21)
    z1 = torch.stack([0.1 * torch.ones(21), torch.ones(21)], dim=1)
    z1[15:, 1] = float("nan")  # the second run diverged at t = 1.5 s
    fig = sweep_z1_figure(t, z1, ["nominal", "eps_i0 = 0.25"], [math.nan, 1.5])
    ax = fig.axes[0]
    legend = [tx.get_text() for tx in ax.get_legend().get_texts()]
    assert legend == ["nominal", "eps_i0 = 0.25 (diverged at t = 1.50 s)"]
    marks = [ln for ln in ax.get_lines() if ln.get_marker() == "x"]
    assert len(marks) == 1 and float(marks[0].get_xdata()[0]) == pytest.approx(1.4)
    assert marks[0].get_color() == ax.get_lines()[1].get_color()
    plt.close(fig)
