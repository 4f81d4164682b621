"""Build identifiers and learning laws from plain dict configs (for ``--set`` and YAML).

>>> dnn = build_identifier({"type": "dnn", "n": 3, "m": 3, "A": -8.0})
>>> law = build_law({"type": "sliding_mode", "P": 20.0, "tau": 0.01}, dnn)

Every key but ``type`` is passed as a keyword argument to the class; activations may be
given as names or ``{"name": ..., **params}`` (see ``make_activation``). RBF networks
take ``centres`` or a grid ``{"low": .., "high": .., "per_dim": ..}``.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from torch import nn

#: identifier type -> (module, class names tried in order)
IDENTIFIERS: dict[str, tuple[str, tuple[str, ...]]] = {
    "dnn": ("torchdnn.identifiers.dnn", ("DNNIdentifier",)),
    "multilayer": ("torchdnn.identifiers.multilayer", ("MultilayerDNN",)),
    "rbf": ("torchdnn.identifiers.rbf", ("RBFNetwork",)),
    "rhonn": ("torchdnn.identifiers.rhonn", ("RHONN", "RHONNIdentifier")),
}

#: law type -> (module, class names, extra fixed kwargs)
LAWS: dict[str, tuple[str, tuple[str, ...]]] = {
    "riccati": ("torchdnn.laws.riccati", ("RiccatiLaw",)),
    "dead_zone": ("torchdnn.laws.dead_zone", ("DeadZoneRiccatiLaw",)),
    "sliding_mode": ("torchdnn.laws.sliding_mode", ("SlidingModeLaw",)),
    "multilayer": ("torchdnn.laws.multilayer", ("MultilayerLaw",)),
    "projection": ("torchdnn.laws.projection", ("ProjectionLaw", "SigmaModificationLaw")),
}


def _lookup(kind: str, table: Mapping[str, tuple[str, tuple[str, ...]]], what: str):
    if kind not in table:
        raise ValueError(f"{what}.type: unknown {kind!r}; known: {sorted(table)}")
    module, names = table[kind]
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        raise ValueError(f"{what}.type={kind!r}: module {module} is not available ({exc})") \
            from None
    for n in names:
        if hasattr(mod, n):
            return getattr(mod, n)
    raise ValueError(f"{what}.type={kind!r}: {module} defines none of {list(names)}")


def _split(cfg: Mapping[str, Any], what: str) -> tuple[str, dict[str, Any]]:
    if not isinstance(cfg, Mapping):
        raise TypeError(f"{what}: expected a dict config, got {type(cfg).__name__}")
    cfg = dict(cfg)
    if "type" not in cfg:
        raise ValueError(f"{what}: missing key 'type'")
    return cfg.pop("type"), cfg


def build_identifier(cfg: Mapping[str, Any]) -> nn.Module:
    """``{"type": "dnn"|"multilayer"|"rbf"|"rhonn", **kwargs}`` -> identifier module."""
    kind, kwargs = _split(cfg, "identifier")
    cls = _lookup(kind, IDENTIFIERS, "identifier")
    if kind == "rbf":
        from torchdnn.identifiers.rbf import RBFNetwork

        grid = kwargs.pop("grid", None)
        if grid is not None:
            if "centres" in kwargs:
                raise ValueError("identifier: give 'centres' or 'grid', not both")
            return RBFNetwork.on_grid(grid["low"], grid["high"], grid["per_dim"], **kwargs)
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ValueError(f"identifier ({kind}): {exc}") from None


def build_law(cfg: Mapping[str, Any], identifier: nn.Module) -> nn.Module:
    """``{"type": "riccati"|"dead_zone"|"sliding_mode"|"multilayer"|"projection", ...}``."""
    kind, kwargs = _split(cfg, "law")
    cls = _lookup(kind, LAWS, "law")
    try:
        return cls(identifier, **kwargs)
    except TypeError as exc:
        raise ValueError(f"law ({kind}): {exc}") from None
