"""The one factory of identifiers and learning laws from plain dict configs (``--set``,
YAML, the training config's ``model`` section, the experiments' ``law`` key).

>>> dnn = build_identifier({"type": "dnn", "n": 3, "m": 3, "A": -8.0})
>>> law = build_law({"type": "sliding_mode", "P": 20.0, "tau": 0.01}, dnn)

Every key but ``type`` is passed as a keyword argument to the class; activations may be
given as names or ``{"name": ..., **params}`` (see ``make_activation``). RBF networks
take ``centres`` or a grid ``{"low": .., "high": .., "per_dim": ..}``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.identifiers.multilayer import MultilayerDNN
from torchdnn.identifiers.rbf import RBFNetwork
from torchdnn.identifiers.rhonn import RHONN
from torchdnn.laws.base import LearningLaw
from torchdnn.laws.dead_zone import DeadZoneRiccatiLaw
from torchdnn.laws.multilayer import MultilayerLaw
from torchdnn.laws.projection import SigmaModificationLaw
from torchdnn.laws.riccati import RiccatiLaw
from torchdnn.laws.sliding_mode import SlidingModeLaw

#: identifier type -> class
IDENTIFIERS: dict[str, type[nn.Module]] = {
    "dnn": DNNIdentifier,
    "multilayer": MultilayerDNN,
    "rbf": RBFNetwork,
    "rhonn": RHONN,
}

#: law type -> class (built as ``cls(identifier, **kwargs)``)
LAWS: dict[str, type[nn.Module]] = {
    "riccati": RiccatiLaw,
    "dead_zone": DeadZoneRiccatiLaw,
    "sliding_mode": SlidingModeLaw,
    "multilayer": MultilayerLaw,
    "projection": SigmaModificationLaw,
}


def _split(cfg: Mapping[str, Any], what: str, table: Mapping[str, type]
           ) -> tuple[str, type, dict[str, Any]]:
    if not isinstance(cfg, Mapping):
        raise TypeError(f"{what}: expected a dict config, got {type(cfg).__name__}")
    cfg = dict(cfg)
    if "type" not in cfg:
        raise ValueError(f"{what}: missing key 'type'")
    kind = cfg.pop("type")
    if kind not in table:
        raise ValueError(f"{what}.type: unknown {kind!r}; known: {sorted(table)}")
    return kind, table[kind], cfg


def build_identifier(cfg: Mapping[str, Any]) -> nn.Module:
    """``{"type": "dnn"|"multilayer"|"rbf"|"rhonn", **kwargs}`` -> identifier module.

    A config builds in float64 unless it names a ``dtype`` (a torch dtype or its name,
    ``"float32"``): the precision of the experiments and of ``torchdnn fit``, whatever
    torch's default dtype (the default of the classes themselves)."""
    kind, cls, kwargs = _split(cfg, "identifier", IDENTIFIERS)
    dtype = kwargs.get("dtype", torch.float64)
    kwargs["dtype"] = getattr(torch, dtype) if isinstance(dtype, str) else dtype
    if kind == "rbf":
        grid = kwargs.pop("grid", None)
        if grid is not None:
            if "centres" in kwargs:
                raise ValueError("identifier: give 'centres' or 'grid', not both")
            return RBFNetwork.on_grid(grid["low"], grid["high"], grid["per_dim"], **kwargs)
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ValueError(f"identifier ({kind}): {exc}") from None


def build_law(cfg: Mapping[str, Any], identifier: nn.Module) -> LearningLaw:
    """``{"type": "riccati"|"dead_zone"|"sliding_mode"|"multilayer"|"projection", ...}``
    -> the learning law of ``identifier``."""
    kind, cls, kwargs = _split(cfg, "law", LAWS)
    try:
        return cls(identifier, **kwargs)
    except TypeError as exc:
        raise ValueError(f"law ({kind}): {exc}") from None
