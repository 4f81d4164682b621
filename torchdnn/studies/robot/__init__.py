"""Two-link robot manipulator (book ch. 8): PD + high-gain observer + RBF compensation
(8.5.3), the high-gain observer's eps scaling (8.12, Theorem 8.1), DNN identification
(8.5.1) and neuro control (8.5.2).

Numerical choices shared by the arm experiments (all fixed-step RK4):

* The book's PD gains Kd = diag(60, 80) N m s/rad make the arm's velocity loop fast: the
  eigenvalues of ``M(q)^-1 Kd`` reach about 2300 1/s (``M22 = m2 a2^2 = 0.204 kg m^2``),
  so RK4 needs ``dt < 2.785 / 2300 = 1.2e-3 s`` even without an observer. dt = 1e-3 s.
* The book states no observer gains K1, K2, but its printed P and Q of 8.5.3 solve
  8.49 exactly for ``K1 = K2 = 10`` (:func:`~torchdnn.studies.robot.controllers.
  book_observer_matrices`), the default of ``robot-pd-observer-rbf`` (error poles
  ``-1.13 / eps``, ``-8.87 / eps`` = -376, -2958 1/s at eps = 0.003; stable in the loop).
  With ``K1 = 2, K2 = 1`` (double pole ``-1 / eps = -333 1/s``) the PD loop closed
  through ``x2_hat`` is unstable (bursts to 40 rad/s at t ~ 0.45 s in our runs).
  ``K1 = 10, K2 = 25`` (a double pole at ``-5 / eps = -1667 1/s``, the earlier default
  and still that of :func:`pd_observer_rbf_loop`) is stable too. The linearised closed
  loop (Jacobian of the whole loop at the start) has poles down to about -3100 1/s: RK4
  is unstable there at dt = 1e-3 s (|R| = 1.55) and stable at dt = 5e-4 s, the default
  of ``robot-pd-observer-rbf``. Both checks run before simulating: the observer's own
  modes by
  :meth:`HighGainObserver.check_step` (raises :class:`StiffStepError`) and the loop's by
  :func:`~torchdnn.studies.robot.arm_setup.arm_step_factor` (raises as well when
  ``|R(dt lambda)| > 1``).
* The reference starts at rest at the initial state, ``q_d = a (1 - cos w t)``: a jump of
  the reference makes the high-gain loop kick (the peaking of high-gain observers).
* 8.5.2 (``robot-neuro-control``): the book's first-order network runs on the filtered
  variable ``theta = q' + Lambda_s q`` with the torque ``tau = M(q) v`` (see
  :func:`neuro_control_loop` for the derivation); one book step = ``step_time`` =
  2 ms, RK4 with dt = 6 ms (3 book steps; the results change by < 1 % for dt = 2-6 ms
  except the sliding compensator's, whose chattering scales with dt).
"""

from torchdnn.studies.robot.arm_setup import arm_from_config, arm_reference, arm_step_factor
from torchdnn.studies.robot.controllers import (
    CompositeVariable,
    ComputedTorque,
    InertiaMap,
    PDController,
    observer_eps_bound,
)
from torchdnn.studies.robot.identification import arm_identifier
from torchdnn.studies.robot.neuro_control import (
    NEURO_BEYOND_BOOK,
    NEURO_DEFAULTS,
    NEURO_VARIANTS,
    neuro_control_loop,
    scalar_riccati_root,
)
from torchdnn.studies.robot.pd_observer import (
    PD_VARIANTS,
    RBF_ABLATIONS,
    pd_observer_rbf_loop,
    residual_bounds,
)
from torchdnn.studies.robot.rbf_compensator import RBFCompensator
from torchdnn.studies.robot.references import NeuroRobotReference

__all__ = ["pd_observer_rbf_loop", "arm_reference", "PD_VARIANTS", "arm_step_factor",
           "arm_identifier", "neuro_control_loop", "NEURO_VARIANTS", "NEURO_DEFAULTS",
           "NeuroRobotReference", "NEURO_BEYOND_BOOK", "RBF_ABLATIONS", "scalar_riccati_root",
           "residual_bounds", "arm_from_config", "CompositeVariable", "ComputedTorque",
           "InertiaMap", "PDController", "RBFCompensator", "observer_eps_bound"]
