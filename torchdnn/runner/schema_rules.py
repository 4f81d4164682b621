"""The rule types of the experiments' config schema (:mod:`torchdnn.runner.schema`):
a key's :class:`Rule`, a cross-key :class:`Cross`, and the choices they read from the
library."""

from __future__ import annotations

import functools
import importlib
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any


@functools.cache
def fixed_step_methods() -> tuple[str, ...]:
    """The fixed-step methods of :func:`~torchdnn.sim.simulate` (its Butcher tableaux)."""
    from torchdnn.sim.integrators import TABLEAUX

    return tuple(TABLEAUX)


@functools.cache
def integration_methods() -> tuple[str, ...]:
    """Every non-stiff method ``simulate`` takes from an experiment: the fixed-step ones,
    then torchdiffeq's (but ``scipy_solver``, which needs solver options no experiment
    passes)."""
    from torchdnn.sim.integrators import TORCHDIFFEQ_METHODS

    return (*fixed_step_methods(),
            *sorted(set(TORCHDIFFEQ_METHODS) - set(fixed_step_methods()) - {"scipy_solver"}))


def choices_of(module: str, name: str) -> Callable[[], tuple]:
    """The choices a component defines (``module.name``: a tuple, or a dict's keys),
    imported when first needed, so that the schema and the component cannot drift."""

    @functools.cache
    def get() -> tuple:
        return tuple(getattr(importlib.import_module(module), name))

    return get


@dataclass(frozen=True)
class Rule:
    """What one key accepts beyond its default's type (module docstring).

    ``gt``/``ge``/``lt``/``le``: bounds of the value, or of every number of a list;
    ``choices``: allowed values (of every entry of a list), or a function giving them;
    ``integer``: whole numbers; ``min_length``: shortest list; ``free_shape``: a
    list of numbers may differ from its default's shape; ``unique``: no repeated entries;
    ``nullable``: ``null`` is allowed (and ``type``: what else, for a ``None`` default);
    ``finite``: numbers must be finite (default True); ``numeric``: a list of numbers
    (implied when the default is one)."""

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    choices: tuple | Callable[[], tuple] | None = None
    integer: bool = False
    min_length: int = 0
    free_shape: bool = False
    unique: bool = False
    nullable: bool = False
    type: type | None = None
    finite: bool = True
    numeric: bool = False

    def allowed(self) -> tuple | None:
        return self.choices() if callable(self.choices) else self.choices

    def describe(self) -> str:
        """The range in words, e.g. ``"> 0"``, ``"one of a, b"``, ``"integer >= 1"``."""
        parts = []
        bounds = [f"{op} {v:g}" for op, v in ((">", self.gt), (">=", self.ge), ("<", self.lt),
                                               ("<=", self.le)) if v is not None]
        if bounds:
            parts.append(("integer " if self.integer else "") + ", ".join(bounds))
        elif self.integer:
            parts.append("integer")
        allowed = self.allowed()
        if allowed is not None:
            parts.append("one of " + ", ".join(typed_text(c) for c in allowed))
        if self.min_length:
            parts.append(f"at least {self.min_length} entr{'y' if self.min_length == 1 else 'ies'}")
        if self.unique:
            parts.append("no repeats")
        if self.nullable:
            parts.append("or null")
        return ", ".join(parts)


@dataclass(frozen=True)
class Cross:
    """A rule between keys: ``test(cfg)`` must hold; ``text`` says it (``"transient <
    t_end"``). Checked when the experiment has every key of ``keys`` and each of them
    passed its own rule."""

    keys: tuple[str, ...]
    test: Callable[[Mapping[str, Any]], bool]
    text: str


def typed_text(v: Any) -> str:
    """``v`` as the user types it: YAML-like, ``inf``/``nan`` for non-finite numbers."""
    if isinstance(v, str):
        return v
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(typed_text(x) for x in v) + "]"
    if isinstance(v, float):
        return repr(v)
    return json.dumps(v)
