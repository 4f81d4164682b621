"""The one YAML reader of the library: ``yaml.safe_load`` that reads ``1e-2`` as a number.

PyYAML implements YAML 1.1, whose float pattern needs a dot, so ``1e-2`` or ``5E3`` load
as strings there; YAML 1.2 and every user read them as numbers. :func:`safe_load` adds
the YAML 1.2 exponent form to the resolver and is used for recipes, training configs,
``--set`` and ``--grid`` values alike.
"""

from __future__ import annotations

import re
from typing import Any

import yaml

__all__ = ["safe_load", "YAMLError"]

YAMLError = yaml.YAMLError


class _Loader(yaml.SafeLoader):
    """SafeLoader with the YAML 1.2 float forms without a dot (``1e-2``, ``-3E+4``)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?[0-9][0-9_]*[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def safe_load(stream: str | bytes) -> Any:
    """``yaml.safe_load`` with ``1e-2``-style floats read as numbers."""
    return yaml.load(stream, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass
