"""SIGTERM handled like Ctrl-C: one interruption mechanism for every command.

The library stops cleanly on ``KeyboardInterrupt`` (the simulation loop keeps the partial
trajectory, training writes a resumable checkpoint and ``model.json`` with status
``"interrupted"``, a dataset being generated leaves nothing behind). :func:`install`
makes ``SIGTERM`` (what ``kill`` and batch schedulers send) raise the same
``KeyboardInterrupt`` in the main thread, so every one of those paths applies unchanged.

Exit status of an interrupted command: ``128 + signal number``, the shell's convention:
**130** after Ctrl-C (SIGINT), **143** after SIGTERM (:func:`exit_code`).

Lightning installs its own SIGTERM handler while ``Trainer.fit`` runs; it calls the
handler that was in place before (this one) after its own, so the ``KeyboardInterrupt``
still comes and Lightning's exit-0 ``SIGTERMException`` is never the outcome.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType

__all__ = ["install", "uninstall", "received", "exit_code", "EXIT_SIGINT", "EXIT_SIGTERM"]

EXIT_SIGINT = 128 + int(signal.SIGINT)  # 130
EXIT_SIGTERM = 128 + int(signal.SIGTERM)  # 143

_received: int | None = None  # the last signal turned into KeyboardInterrupt
_previous = None


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    global _received
    _received = signum
    raise KeyboardInterrupt(f"terminated (signal {signal.Signals(signum).name})")


def install() -> bool:
    """Make SIGTERM raise ``KeyboardInterrupt`` in the main thread, as Python's default
    SIGINT handler does; returns False (nothing changed) outside the main thread."""
    global _previous, _received
    if threading.current_thread() is not threading.main_thread():
        return False
    _received = None
    _previous = signal.signal(signal.SIGTERM, _on_sigterm)
    return True


def uninstall() -> None:
    """Restore the handlers :func:`install` replaced."""
    global _previous
    if threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGTERM) is _on_sigterm:
        signal.signal(signal.SIGTERM, _previous if _previous is not None else signal.SIG_DFL)
    _previous = None


def received() -> int | None:
    """SIGTERM's number when it caused the last interruption, else None (Ctrl-C)."""
    return _received


def exit_code() -> int:
    """Exit status of an interrupted command: 143 after SIGTERM, else 130."""
    return EXIT_SIGTERM if _received == signal.SIGTERM else EXIT_SIGINT
