"""Which configuration keys a run reads (:func:`~torchdnn.runner.base.run_experiment`
records them in ``config.json`` as ``unread_keys`` and warns for a key the user set that
the run never read)."""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from typing import Any


class RecordedConfig(dict):
    """A run's configuration that records which keys the experiment reads: ``cfg[key]``
    and ``cfg.get(key)`` mark ``key`` read, ``items()`` / ``values()`` mark every key
    (the whole config handed on). ``cfg | other``, ``other | cfg`` and ``cfg.copy()``
    give configurations that share the record (use them, not ``{**cfg}`` or
    ``dict(cfg)``, whose plain copies record nothing). ``key in cfg`` is no read."""

    def __init__(self, *args: Any, reads: set[str] | None = None, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.reads: set[str] = set() if reads is None else reads

    def __getitem__(self, key: str) -> Any:
        self.reads.add(key)
        return super().__getitem__(key)

    def get(self, key: str, default: Any = None) -> Any:
        self.reads.add(key)
        return super().get(key, default)

    def items(self):
        self.reads.update(self.keys())
        return super().items()

    def values(self):
        self.reads.update(self.keys())
        return super().values()

    def __reduce__(self):  # pickle / deepcopy without items(), which would mark all read
        return (type(self), (dict(self),), {"reads": self.reads})

    def copy(self) -> RecordedConfig:
        return RecordedConfig(self, reads=self.reads)

    def __or__(self, other: Mapping[str, Any]) -> RecordedConfig:  # type: ignore[override]  # any mapping
        out = self.copy()
        dict.update(out, other)
        return out

    def __ror__(self, other: Mapping[str, Any]) -> RecordedConfig:  # type: ignore[override]  # any mapping
        out = RecordedConfig(other, reads=self.reads)
        dict.update(out, self)
        return out

    def unread(self) -> list[str]:
        """The keys never read, in the config's order."""
        return [k for k in self.keys() if k not in self.reads]


class UnreadConfigWarning(UserWarning):
    """A key the user set (``--set``) was not read by the run: it had no effect."""


def given_keys(overrides: list[str] | Mapping[str, Any] | None) -> list[str]:
    """The config keys the user set, from ``--set`` items or a mapping."""
    if isinstance(overrides, Mapping):
        return list(overrides)
    return [item.partition("=")[0].strip() for item in overrides or []]


def report_unread(cfg: RecordedConfig, given: Sequence[str]) -> list[str]:
    """The never-read keys of a finished run; warns (:class:`UnreadConfigWarning`) for
    each of them the user set."""
    unread = cfg.unread()
    for key in given:
        if key in unread:
            warnings.warn(f"--set {key} had no effect with these settings (the run never "
                          f"read it)", UnreadConfigWarning, stacklevel=3)
    return unread


__all__ = ["RecordedConfig", "UnreadConfigWarning", "given_keys", "report_unread"]
