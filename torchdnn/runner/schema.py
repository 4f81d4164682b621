"""The typed configuration schema of the experiments, checked as a whole before any work.

An experiment's configuration is its flat dict of defaults (``experiment(defaults=...)``)
with the ``--set`` overrides applied. The **types** come from the defaults (a float key
takes an int too; :func:`~torchdnn.runner.base.parse_overrides` enforces them while
parsing). On top of the types, :func:`check_config` applies

* the generic rules every key gets: every float, and every number in a list, is finite;
  a list of numbers keeps the shape of its default (e.g. ``x0`` of a 3-state plant stays
  3 long) unless its :class:`Rule` says ``free_shape``;
* the :class:`Rule` of the key: ranges (``gt``/``ge``/``lt``/``le``, applied to every
  number of a list), ``choices`` (of a value or of every entry of a list), ``integer``,
  shortest list lengths, ``unique`` entries, ``nullable`` (``null`` allowed: an explicit "use the
  preset's" or "off"). A key's rule is the experiment's own (its ``rules``, declared
  beside it: ``experiment(..., rules=...)``) else the one of its name shared by every
  experiment (:data:`~torchdnn.runner.schema_tables.COMMON_RULES`);
* cross-key rules (:class:`Cross`, e.g. ``transient < t_end``): the shared ones
  (:data:`~torchdnn.runner.schema_tables.COMMON_CROSS`) for every experiment that has all
  their keys, and the experiment's own (``experiment(..., cross=...)``).

No value silently means "off": where a key has an "off", it is one explicit value named
in the key's description (``0`` for ``noise``, ``u_max``, ``eta``, ``mu``...; ``null`` for
``integral_gain``, ``t_on``...; ``[]`` for the pipeline's ``baselines`` and
observer-tracking's ``L2``); a negative number, or an empty list where nothing would be
left to run (``methods``, ``eps``), is refused.

Every violation is collected; one :class:`ConfigError` (a ``ValueError``) lists them,
one line each, ``KEY: expected RANGE, got VALUE``, with the key as the user types it.

The rule types are in :mod:`~torchdnn.runner.schema_rules`, the tables in
:mod:`~torchdnn.runner.schema_tables` (with the registries the ``experiment`` decorator
fills); this module applies them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from torchdnn.runner.schema_rules import Cross, Rule, typed_text
from torchdnn.runner.schema_tables import (
    COMMON_CROSS,
    COMMON_RULES,
    EXPERIMENT_CROSS,
    EXPERIMENT_RULES,
)


class ConfigError(ValueError):
    """The configuration of experiment ``name`` breaks the schema; ``problems``: one line
    per violation (``KEY: expected ..., got ...``)."""

    def __init__(self, name: str, problems: Sequence[str]):
        self.name, self.problems = name, list(problems)
        if len(self.problems) == 1:
            text = f"{name}: {self.problems[0]}"
        else:
            text = f"{name}: {len(self.problems)} invalid config values:\n" + \
                "\n".join(f"  {p}" for p in self.problems)
        super().__init__(text)


def rules_for(name: str, defaults: Mapping[str, Any]) -> dict[str, Rule]:
    """The rule of every key of experiment ``name`` that has one."""
    own = EXPERIMENT_RULES.get(name, {})
    return {k: own[k] if k in own else COMMON_RULES[k] for k in defaults
            if k in own or k in COMMON_RULES}


def cross_rules_for(name: str, defaults: Mapping[str, Any]) -> list[Cross]:
    """The cross-key rules that apply to experiment ``name`` (all their keys present)."""
    return [c for c in (*COMMON_CROSS, *EXPERIMENT_CROSS.get(name, ()))
            if all(k in defaults for k in c.keys)]


def describe(name: str, defaults: Mapping[str, Any], key: str) -> str:
    """The accepted range of ``key`` in words (``--show-config``); ``""`` if only its type."""
    rule = rules_for(name, defaults).get(key)
    return rule.describe() if rule is not None else ""


def _numbers(v: Any) -> list[float]:
    """Every int/float (not bool) in ``v``, nested lists flattened."""
    if isinstance(v, bool):
        return []
    if isinstance(v, (int, float)):
        return [v]
    if isinstance(v, (list, tuple)):
        return [x for item in v for x in _numbers(item)]
    return []


def _shape(v: Any) -> tuple | None:
    """Shape of a rectangular nested list (``()`` for a scalar), None if ragged."""
    if not isinstance(v, (list, tuple)):
        return ()
    shapes = {_shape(item) for item in v}
    if len(shapes) > 1 or None in shapes:
        return None
    return (len(v), *(shapes.pop() if shapes else ()))  # type: ignore[misc]  # None refused above


def _is_numeric_list(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and len(_numbers(v)) == sum(
        1 for _ in _leaves(v))


def _leaves(v: Any):
    if isinstance(v, (list, tuple)):
        for item in v:
            yield from _leaves(item)
    else:
        yield v


def _range_ok(rule: Rule, x: float) -> bool:
    return not ((rule.gt is not None and not x > rule.gt)
                or (rule.ge is not None and not x >= rule.ge)
                or (rule.lt is not None and not x < rule.lt)
                or (rule.le is not None and not x <= rule.le))


def _check_key(key: str, value: Any, default: Any, rule: Rule | None) -> str | None:
    """The violation of ``key`` (one line) or None."""
    rule = rule or Rule()
    accepted = rule.describe()

    def expected(what: str = "") -> str:
        what = ", ".join(w for w in (what, accepted) if w) or "a value"
        return f"{key}: expected {what}, got {typed_text(value)}"

    if value is None:
        if rule.nullable or (default is None and rule.type is None):
            return None
        kind = "a list" if isinstance(default, list) else f"a {type(default).__name__}"
        return f"{key}: expected {accepted or kind} (not null), got null"
    kind = rule.type
    if kind is not None and not (isinstance(value, kind) or (
            kind is float and isinstance(value, int) and not isinstance(value, bool))):
        return expected({float: "a number", str: "a string"}.get(kind, kind.__name__))
    nums = _numbers(value)
    if rule.finite and any(isinstance(x, float) and not math.isfinite(x) for x in nums):
        return f"{key}: expected finite entries, got {typed_text(value)}"
    if isinstance(value, list):
        if (rule.numeric or _is_numeric_list(default)) and len(nums) != len(list(_leaves(value))):
            return expected("numbers")
        if len(value) < rule.min_length:
            return expected()
        if not rule.free_shape and _is_numeric_list(default) and _shape(value) != _shape(default):
            shape = " x ".join(map(str, _shape(default)))  # type: ignore[arg-type]  # numeric
            return expected(f"a list of shape {shape} like the default {typed_text(default)}")
        if rule.unique and len({typed_text(v) for v in value}) != len(value):
            return expected()
    allowed = rule.allowed()
    if allowed is not None:
        items = value if isinstance(value, list) else [value]
        # bools are compared as bools (True == 1 in Python)
        if any(not any(v == c and isinstance(v, bool) == isinstance(c, bool) for c in allowed)
               for v in items):
            return expected()
    if rule.integer and any(float(x) != int(x) for x in nums):
        return expected()
    if any(not _range_ok(rule, x) for x in nums):
        return expected()
    return None


def problems(name: str, defaults: Mapping[str, Any], cfg: Mapping[str, Any]) -> list[str]:
    """Every violation of the schema by ``cfg`` (experiment ``name`` with ``defaults``),
    one line each; empty when it is valid."""
    rules = rules_for(name, defaults)
    out, bad = [], set()
    for key, default in defaults.items():
        msg = _check_key(key, cfg.get(key, default), default, rules.get(key))
        if msg is not None:
            out.append(msg)
            bad.add(key)
    for cross in cross_rules_for(name, defaults):
        if bad.intersection(cross.keys):
            continue
        try:
            ok = bool(cross.test(cfg))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            values = ", ".join(f"{k}={typed_text(cfg[k])}" for k in cross.keys)
            out.append(f"{', '.join(cross.keys)}: expected {cross.text}, got {values}")
    return out


def check_config(name: str, defaults: Mapping[str, Any], cfg: Mapping[str, Any]) -> None:
    """Raise one :class:`ConfigError` listing every violation of the schema by ``cfg``."""
    found = problems(name, defaults, cfg)
    if found:
        raise ConfigError(name, found)
