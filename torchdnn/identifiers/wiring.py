"""Wiring of an identifier with its learning law (the identifier counterpart of
:func:`~torchdnn.observers.dnn_observer.observer_wiring`)."""

from __future__ import annotations

from collections.abc import Sequence


def identifier_wiring(dnn: str = "dnn", law: str = "law", x: str = "plant.x", *,
                      u: str | None = None, weights: Sequence[str] = ("W1",),
                      series_parallel: bool = False) -> dict[str, str]:
    """Wiring of a :class:`~torchdnn.identifiers.dnn.DNNIdentifier` named ``dnn`` and its
    law ``law``: the weights ``weights`` (e.g. ``dnn.weight_names``) from the law to the
    network, the law's ``x_hat`` from the network and its ``x`` from the measured signal
    ``x`` (e.g. ``"plant.x"``); with ``u`` the input signal of both; ``series_parallel``:
    the network also reads ``x`` (series-parallel identifier)."""
    w = {f"{dnn}.{k}": f"{law}.{k}" for k in weights}
    w |= {f"{law}.x_hat": f"{dnn}.x_hat", f"{law}.x": x}
    if u is not None:
        w |= {f"{dnn}.u": u, f"{law}.u": u}
    if series_parallel:
        w[f"{dnn}.x"] = x
    return w


__all__ = ["identifier_wiring"]
