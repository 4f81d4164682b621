"""Intra-op thread policy for the small tensors this library works with.

A closed loop or a training batch here holds a few hundred to a few thousand numbers per
operation; torch's intra-op pool then only adds synchronisation, and on a machine whose
cores are busy with other jobs its spinning workers wait for cores they do not get (the
main job ran ~20x slower beside two CPU-bound processes with the default pool, see
``benchmarks/under_load.py``). Policy: **one intra-op thread** unless overridden by
``--threads N`` on the command line or the environment variable ``TORCHDNN_THREADS``
(``--threads`` wins; ``0`` leaves torch's own default, one thread per core).
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator

import torch

ENV = "TORCHDNN_THREADS"
DEFAULT = 1

_chosen: int | None = None  # set by apply(); None: the policy was not applied yet
_warned = False  # oversubscription_warning() warns once per process


class ThreadsWarning(UserWarning):
    """More intra-op threads than free cores: a run of small tensors slows down many times
    (see the module docstring); :func:`set_threads` fixes it."""


def _parse(value: object, what: str) -> int:
    try:
        n = int(str(value).strip())
    except ValueError:
        n = -1
    if n < 0:
        raise ValueError(f"{what}: expected an integer >= 0 (intra-op threads; 0 = torch's "
                         f"default), got {value!r}")
    return n


def resolve(threads: int | None = None) -> int:
    """The intra-op thread count of the policy: ``threads`` (from ``--threads``) if given,
    else ``$TORCHDNN_THREADS``, else :data:`DEFAULT`; ``0`` means torch's default."""
    if threads is not None:
        return _parse(threads, "--threads")
    env = os.environ.get(ENV)
    if env is not None and env.strip():
        return _parse(env, ENV)
    return DEFAULT


def apply(threads: int | None = None) -> int:
    """Set torch's intra-op threads by the policy (:func:`resolve`); returns the count in
    force. Called once by the command line; library users may call it themselves."""
    global _chosen
    n = resolve(threads)
    if n > 0:
        torch.set_num_threads(n)
    _chosen = n
    return torch.get_num_threads()


def set_threads(threads: int | None = None) -> int:
    """The library's thread policy for your own scripts, in one line:
    ``torchdnn.set_threads()`` sets torch's intra-op threads to one (or
    ``$TORCHDNN_THREADS``), ``set_threads(n)`` to ``n`` (``0``: torch's default, one per
    core). Returns the count in force. The command line does this itself."""
    return apply(threads)


def oversubscription_warning(what: str) -> str | None:
    """Warn (once per process, :class:`ThreadsWarning`) when torch uses more intra-op
    threads than the machine has free cores, i.e. cores less the 1-minute load average
    (``os.getloadavg``); ``what`` names the long run about to start. Returns the
    message, or None. Cheap: one system call, nothing after the first warning."""
    global _warned
    if _warned:
        return None
    threads = torch.get_num_threads()
    if threads <= 1:
        return None
    try:
        load = os.getloadavg()[0]
    except (OSError, AttributeError):  # not on this platform
        return None
    cores = os.cpu_count() or 1
    free = max(cores - load, 1.0)
    if threads <= free:
        return None
    _warned = True
    msg = (f"{what} runs with {threads} intra-op threads but only {free:.1f} of {cores} "
           f"cores are free (load {load:.1f}): small-tensor work can run many times slower; "
           "call torchdnn.set_threads() (one thread) or set TORCHDNN_THREADS")
    import warnings

    warnings.warn(msg, ThreadsWarning, stacklevel=3)
    return msg


@contextlib.contextmanager
def policy_threads() -> Iterator[int]:
    """Run a block under the policy's thread count (the one :func:`apply` chose, else
    :func:`resolve`'s), then restore torch's previous count."""
    n = _chosen if _chosen is not None else resolve()
    before = torch.get_num_threads()
    if n > 0:
        torch.set_num_threads(n)
    try:
        yield torch.get_num_threads()
    finally:
        torch.set_num_threads(before)


@contextlib.contextmanager
def thread_write_errors() -> Iterator[list[OSError]]:
    """While active, an ``OSError`` escaping a background thread (e.g. TensorBoard's
    event-writer thread on a full disk) is recorded in the yielded list instead of
    printing a traceback; the caller reports it in one line. Other exceptions go to the
    previous ``threading.excepthook``."""
    found: list[OSError] = []
    before = threading.excepthook

    def hook(args) -> None:
        if isinstance(args.exc_value, OSError):
            found.append(args.exc_value)
        else:
            before(args)

    threading.excepthook = hook
    try:
        yield found
    finally:
        threading.excepthook = before
