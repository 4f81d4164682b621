"""Up-front size checks: an allocation that cannot fit is refused before it is made.

A grid, a batch of trajectories or a model whose arrays would exceed the memory this
process can still get is refused with a one-line :class:`TooLargeError` naming the
parameter, the estimated size and the limit, instead of growing until the kernel kills
the process (or a ``MemoryError`` traceback under ``ulimit -v``).

The limit (:func:`available_bytes`) is the smallest of: the memory the system reports as
available (``MemAvailable`` of ``/proc/meminfo``), the room left under the address-space
limit (``ulimit -v``, less what the process maps already), and
``$TORCHDNN_MEMORY_LIMIT`` (bytes, with an optional ``K``/``M``/``G`` suffix) when set.
Estimates count the arrays the computation holds at once, so they are lower bounds of the
peak; a refusal is certain to be justified, an acceptance is not a guarantee.
"""

from __future__ import annotations

import os
import resource

__all__ = ["TooLargeError", "available_bytes", "check_allocation", "format_bytes", "ENV"]

ENV = "TORCHDNN_MEMORY_LIMIT"


class TooLargeError(ValueError):
    """An allocation estimated before it is made exceeds the memory available."""


def _parse_size(text: str) -> int:
    s = text.strip().upper().removesuffix("B")
    mult = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}.get(s[-1:], 1)
    num = s[:-1] if s[-1:] in "KMGT" and s[-1:] else s
    try:
        v = float(num) * mult
    except ValueError:
        raise ValueError(f"{ENV}: expected a size in bytes (e.g. 4G), got {text!r}") from None
    if not v > 0:
        raise ValueError(f"{ENV}: expected a size > 0, got {text!r}")
    return int(v)


def _meminfo_available() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def _mapped_bytes() -> int:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmSize:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def available_bytes() -> int | None:
    """Bytes this process may still allocate (module docstring), or None if unknown."""
    found = []
    env = os.environ.get(ENV)
    if env and env.strip():
        found.append(_parse_size(env))
    mem = _meminfo_available()
    if mem is not None:
        found.append(mem)
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        found.append(max(0, soft - _mapped_bytes()))
    return min(found) if found else None


def format_bytes(n: float) -> str:
    """``1.5 GB``-style size (powers of 1024)."""
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1024 or unit == "TB":
            return f"{n:.3g} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.3g} TB"


def check_allocation(what: str, n_bytes: float, *, hint: str = "") -> None:
    """Raise :class:`TooLargeError` naming ``what`` when ``n_bytes`` (the estimate of the
    arrays about to be allocated) exceeds :func:`available_bytes`."""
    limit = available_bytes()
    if limit is None or n_bytes <= limit:
        return
    raise TooLargeError(f"{what}: needs about {format_bytes(n_bytes)} of memory, more than "
                        f"the {format_bytes(limit)} available; refused before allocating"
                        + (f" ({hint})" if hint else ""))
