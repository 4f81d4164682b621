"""The one YAML reader of the library: ``yaml.safe_load`` that reads ``1e-2`` as a number.

PyYAML implements YAML 1.1, whose float pattern needs a dot, so ``1e-2`` or ``5E3`` load
as strings there; YAML 1.2 and every user read them as numbers. :func:`safe_load` adds
the YAML 1.2 exponent form to the resolver and is used for recipes, training configs,
``--set`` and ``--grid`` values alike.

Aliases are bounded: a document whose nodes, counted with every alias expanded, exceed
:data:`MAX_NODES` (a "billion laughs" alias bomb: a few lines that expand to gigabytes),
or that refers to itself, is refused with a :class:`YAMLError` before it is built.
"""

from __future__ import annotations

import re
from typing import Any

import yaml

__all__ = ["safe_load", "YAMLError", "MAX_NODES"]

YAMLError = yaml.YAMLError

MAX_NODES = 100_000  # nodes of a document with its aliases expanded


class AliasBombError(yaml.YAMLError):
    """A document that expands (through aliases) beyond :data:`MAX_NODES` nodes."""


def _expanded_size(root: yaml.Node) -> int:
    """Nodes of ``root`` counted with every alias expanded (shared nodes counted once per
    reference), without expanding anything; stops counting above :data:`MAX_NODES`."""
    size: dict[int, int] = {}
    active: set[int] = set()
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, done = stack.pop()
        key = id(node)
        kids = [c for kv in node.value for c in kv] if isinstance(node, yaml.MappingNode) \
            else node.value if isinstance(node, yaml.SequenceNode) else []
        if done:
            active.discard(key)
            size[key] = min(MAX_NODES + 1, 1 + sum(size[id(c)] for c in kids))
            continue
        if key in size:
            continue
        if key in active:
            raise AliasBombError("YAML value refers to itself through an alias (refused)")
        active.add(key)
        stack.append((node, True))
        stack.extend((c, False) for c in kids if id(c) not in size)
    return size[id(root)]


class _Loader(yaml.SafeLoader):
    """SafeLoader with the YAML 1.2 float forms without a dot (``1e-2``, ``-3E+4``) and
    bounded alias expansion."""

    def compose_document(self):  # noqa: D102 - yaml.composer.Composer's, then the bound
        node = super().compose_document()
        if node is not None and _expanded_size(node) > MAX_NODES:
            raise AliasBombError(f"YAML value expands to more than {MAX_NODES} nodes through "
                                 "aliases (an alias bomb?); refused")
        return node


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?[0-9][0-9_]*[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def safe_load(stream: str | bytes) -> Any:
    """``yaml.safe_load`` with ``1e-2``-style floats read as numbers."""
    return yaml.load(stream, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass
