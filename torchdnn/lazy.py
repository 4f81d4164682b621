"""Package faces whose names are imported on first use (PEP 562), so that importing a
package (the command line's first step) does not import torch or Lightning."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any


def lazy_face(package: str, names: Mapping[str, Sequence[str]], *,
              subpackages: Sequence[str] = (), cache: bool = False
              ) -> tuple[list[str], Callable[[str], Any], Callable[[], list[str]]]:
    """``(__all__, __getattr__, __dir__)`` of the package ``package``: each name of
    ``names`` (defining module -> its names) is fetched from its module on first access,
    each of ``subpackages`` imported; with ``cache`` the value is then stored in the
    package, so later accesses skip ``__getattr__``."""
    where = {name: module for module, group in names.items() for name in group}
    public = [*where, *subpackages]

    def __getattr__(name: str) -> Any:
        if name in where:
            value = getattr(importlib.import_module(where[name]), name)
        elif name in subpackages:
            value = importlib.import_module(f"{package}.{name}")
        else:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        if cache:
            setattr(sys.modules[package], name, value)
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(public))

    return public, __getattr__, __dir__
