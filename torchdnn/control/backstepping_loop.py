"""The closed loop of the adaptive backstepping controller
(:class:`~torchdnn.control.backstepping.AdaptiveBackstepping`) with its strict-feedback
delay plant, reference and state-derivative sensor."""

from __future__ import annotations

from torchdnn.control.backstepping import AdaptiveBackstepping
from torchdnn.control.backstepping_blocks import StateDerivativeSensor
from torchdnn.plants.delay import StrictFeedbackDelayPlant
from torchdnn.sim.component import Component
from torchdnn.sim.loop import ClosedLoop


def backstepping_loop(plant: StrictFeedbackDelayPlant, controller: AdaptiveBackstepping,
                      reference: Component) -> ClosedLoop:
    """Plant + reference (output ``value`` = y_d..y_d^(>=n)) + derivative sensor (n >= 2) +
    controller, named ``plant``, ``ref``, ``sensor``, ``ctrl``. Simulate with
    ``initial_history=plant.history_function("plant")``."""
    n = plant.n
    if controller.n != n:
        raise ValueError(f"controller: built for order {controller.n}, the plant has n = {n}")
    order = getattr(reference, "order", None)
    if order is not None and order < n:
        raise ValueError(f"reference: gives y_d derivatives up to order {order}, the "
                         f"controller needs order n = {n} (A2.3)")
    comps: dict[str, Component] = {"plant": plant, "ref": reference, "ctrl": controller}
    wiring = {**plant.self_wiring("plant"), "plant.u": "ctrl.u", "ctrl.x": "plant.x",
              "ctrl.xd": "ref.value", "ctrl.x_lag": "plant.x"}
    if n >= 2:
        sensor = StateDerivativeSensor(plant)
        comps["sensor"] = sensor
        wiring.update({"sensor.x": "plant.x", "ctrl.dx": "sensor.dx",
                       **{f"sensor.{i}": "plant.x" for i in plant.delay_inputs}})
    return ClosedLoop(comps, wiring)
