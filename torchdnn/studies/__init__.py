"""The studies: each sub-package reproduces one application of the source documents, with
everything that only it uses.

What goes where:

* ``torchdnn.studies.<study>`` holds that study's plant-specific helpers (monitors,
  checks, book constants), its control and monitoring code, its loop builders, its
  experiments (registered with :func:`torchdnn.runner.base.experiment`) and their
  configuration. Studies: ``column`` (distillation column, book ch. 10), ``robot`` (two-link
  arm, ch. 8), ``ozonation`` (ch. 9), ``backstepping`` (Ge-Hong-Lee delay plants),
  ``observers`` (DNN observers, ch. 5-6), ``tracking`` (neuro tracking, ch. 6-7),
  ``chaos`` (identification of chaotic systems), ``inverse_optimal`` (Ricalde & Sanchez's
  RHONN tracking) and ``pipeline`` (generate, train, adapt and track end to end). Each
  plant's open-loop experiment sits in its plant's study.
* The generic packages (``sim``, ``linalg``, ``identifiers``, ``laws``, ``observers``,
  ``control``, ``plants``, ``data``, ``training``) keep what another study or a user's own
  plant would reuse -- the plant models themselves (``Lorenz``, ``TwoLinkArm``,
  ``StrictFeedbackDelayPlant``, ``DistillationColumn``, ``OzonationReactor``...) and the
  controllers written for a class of plants (``AdaptiveBackstepping``,
  ``BoundedInverseOptimalControl``, ``ObserverTracker``). Nothing in them imports a study.
* The runner (:mod:`torchdnn.runner`) runs, checks and sweeps the experiments; it holds no
  study code and finds the studies' experiments by importing this package's modules.
"""

from torchdnn.lazy import lazy_face

__all__, __getattr__, __dir__ = lazy_face(__name__, {}, subpackages=(
    "backstepping", "chaos", "column", "inverse_optimal", "observers", "ozonation",
    "pipeline", "robot", "tracking"))
