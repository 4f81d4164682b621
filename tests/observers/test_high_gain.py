"""High-gain observer (book 8.12, Theorem 8.1): exact frequency response, eps scaling on
the two-link arm, stiffness check against the simulator, bad input."""

import math
import warnings

import pytest
import torch

from torchdnn.observers import HighGainObserver, StiffStepError
from torchdnn.plants.arm import TwoLinkArm
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.sim.guards import UnstableStepError
from torchdnn.sim.integrators import stability_factor
from torchdnn.studies.robot import arm_reference
from torchdnn.studies.robot.controllers import JointReference, PDController

EPS = (0.012, 0.006, 0.003)


pytestmark = pytest.mark.usefixtures("one_thread")


def _observers(K1=2.0, K2=1.0):
    return {f"o{i}": HighGainObserver(2, K1=K1, K2=K2, eps=e, y_index=(0, 1))
            for i, e in enumerate(EPS)}


def _response(eps, K1, K2, w):
    """Steady amplitude ratios |E1/X1|, |E2/X2| of the linear observer at frequency w:
    E1/X1 = (eps s)^2 / D, E2/X2 = eps s (eps s + K1) / D, D = (eps s)^2 + K1 eps s + K2."""
    s = 1j * w * eps
    D = s * s + K1 * s + K2
    return abs(s * s / D), abs(s * (s + K1) / D)


def test_steady_error_matches_frequency_response_and_scales():
    # measured signal x1 = a sin(w t) (a JointReference gives x = (x1, x1')): the observer
    # is linear, so its steady errors are the exact frequency response above
    a, w = torch.tensor([1.0, 0.5]), torch.tensor([7.0, 9.0])  # periods < the 1 s window
    obs = _observers()
    loop = ClosedLoop({"sig": JointReference(a, w), **obs},
                      {f"{k}.y": "sig.x" for k in obs})
    tr = simulate(loop, (0.0, 2.0), 1e-3, record_every=1, progress=False)
    sel = tr.t >= 1.0  # transients decay like t/eps exp(-t/eps): < 1e-30 at t = 1 s
    x = tr["sig.x"][:, 0]
    vel, pos = {}, {}
    for k, eps in zip(obs, EPS, strict=True):
        xh = tr[f"{k}.x_hat"][:, 0]
        amp_pos = (x[:, :2] - xh[:, :2])[sel].abs().max(0).values
        amp_vel = (x[:, 2:] - xh[:, 2:])[sel].abs().max(0).values
        for j in range(2):
            r1, r2 = _response(eps, 2.0, 1.0, float(w[j]))
            # 1e-3 relative: sampling the peak every 1 ms and RK4 at dt = 1e-3 <= eps / 3
            assert float(amp_pos[j]) == pytest.approx(r1 * float(a[j]), rel=1e-3)
            assert float(amp_vel[j]) == pytest.approx(r2 * float(a[j] * w[j]), rel=1e-3)
        vel[eps], pos[eps] = float(amp_vel[0]), float(amp_pos[0])
        # Lyapunov function of Theorem 8.1 (z^T P z) is reported and finite
        assert torch.isfinite(tr[f"{k}.V"]).all()
    for big, small in zip(EPS[:-1], EPS[1:], strict=True):
        # velocity error O(eps): ratio ~2; position error O(eps^2): ratio ~4
        assert 1.9 < vel[big] / vel[small] < 2.05
        assert 3.8 < pos[big] / pos[small] < 4.05


def test_halving_eps_on_the_arm_under_pd():
    # the arm under the book's PD (measured velocity), three observers on one trajectory;
    # steady RMS errors over [0.5, 1.5] s. Measured (1.5 s run): velocity ratios 1.92 and
    # 1.78, position ratios 3.99 and 3.91 (friction sign switches and the PD loop's fast
    # mode add a little that does not scale with eps). The velocity error is O(eps), not
    # O(eps^2): a factor 3-5 per halving holds for the position estimate only.
    obs = _observers()
    loop = ClosedLoop({"plant": TwoLinkArm(), "ref": arm_reference([0.5, 0.4], [1.0, 1.3]),
                       "pd": PDController(2), **obs},
                      {"pd.x": "plant.x", "pd.v": "plant.x", "pd.x_ref": "ref.x",
                       "plant.u": "pd.u", **{f"{k}.y": "plant.x" for k in obs}})
    tr = simulate(loop, (0.0, 1.5), 1e-3, record_every=5, progress=False)
    x = tr["plant.x"][:, 0]
    sel = tr.t >= 0.5
    vel, pos = [], []
    for k in obs:
        xh = tr[f"{k}.x_hat"][:, 0]
        vel.append(float((xh[:, 2:] - x[:, 2:])[sel].pow(2).sum(-1).mean().sqrt()))
        pos.append(float((xh[:, :2] - x[:, :2])[sel].pow(2).sum(-1).mean().sqrt()))
    assert vel[-1] < 0.01  # eps = 0.003: velocity error below 0.01 rad/s
    for i in range(2):
        assert 1.6 < vel[i] / vel[i + 1] < 2.3, vel
        assert 3.0 < pos[i] / pos[i + 1] < 5.0, pos


def test_step_check_agrees_with_the_simulator():
    o = HighGainObserver(1, K1=2.0, K2=1.0, eps=0.003)
    # double pole at -1/eps = -333.3 1/s; RK4's real stability limit 2.7853 -> 8.356e-3 s
    assert o.max_stable_step("rk4") == pytest.approx(2.785293563 * 0.003, rel=1e-6)
    assert o.max_stable_step("euler") == pytest.approx(2 * 0.003, rel=1e-9)
    assert o.check_step(8e-3, "rk4") <= 1.0
    with pytest.raises(StiffStepError, match=r"eps = 0.003.*dt <= 0.00836"):
        o.check_step(9e-3, "rk4")
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        assert o.check_step(9e-3, "rk4", on_unstable="warn") > 1.0
    assert any(issubclass(r.category, RuntimeWarning) for r in rec)
    assert o.check_step(1.0, "dopri5") == 0.0  # adaptive: not checked

    class Unchecked(HighGainObserver):
        def step_check(self, dt, method):  # simulate's own refusal off, to see the blow-up
            return None

    def run(dt, cls=HighGainObserver):
        sig = JointReference([1.0], [1.0])
        loop = ClosedLoop({"sig": sig, "o": cls(1, eps=0.003, y_index=(0,))},
                          {"o.y": "sig.x"})
        return simulate(loop, (0.0, 0.72), dt, progress=False, on_divergence="return",
                        overrides={"o.x1_hat": [0.5]})

    with pytest.raises(UnstableStepError, match=r"'o' refuses the step.*dt <= 0.00836"):
        run(9e-3)  # simulate asks the observer
    stable, unstable = run(8e-3), run(9e-3, Unchecked)
    assert stable.status == "ok"
    # near the limit |R| ~ 0.9 per step: the initial error 0.5 has shrunk below 1 % (1.1e-3)
    assert float((stable["o.x_hat"][-1, 0, 0] - stable["sig.x"][-1, 0, 0]).abs()) < 5e-3
    # |R| = 1.37 per step at dt = 9e-3: the error grows by ~1e11 in 80 steps, as predicted
    assert unstable.status == "diverged" or float(unstable["o.x_hat"][-1].abs().max()) > 1e6
    assert float(stability_factor(torch.tensor(-3.0 + 0j), "rk4")) == pytest.approx(1.375)


def test_bad_input():
    with pytest.raises(ValueError, match="eps"):
        HighGainObserver(2, eps=0.0)
    with pytest.raises(ValueError, match="eps"):
        HighGainObserver(2, eps=-1e-3)
    with pytest.raises(ValueError, match="K1, K2"):
        HighGainObserver(2, K1=-1.0)
    with pytest.raises(ValueError, match="K2"):
        HighGainObserver(2, K2=torch.ones(3, 3))
    with pytest.raises(ValueError, match="y_index"):
        HighGainObserver(2, y_index=(0,))
    with pytest.raises(ValueError, match="n"):
        HighGainObserver(0)
    o = HighGainObserver(2)
    with pytest.raises(ValueError, match="y: expected last dimension"):
        o.derivatives(torch.tensor(0.0), o.initial_state(1, torch.float64, "cpu"),
                      {"y": torch.zeros(1, 4, dtype=torch.float64)})
    with pytest.raises(ValueError, match="method"):
        o.max_stable_step("bdf")
    assert math.isclose(float(o.error_eigenvalues().real.max()), -1 / 0.003, rel_tol=1e-6)
