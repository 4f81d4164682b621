"""A model's training in a background process, beside the main process's own training.

The pipeline trains its MLP baseline this way while the DNN trains (two single-threaded
trainings on two cores): :class:`BackgroundTraining` runs
:func:`~torchdnn.training.trainer.train_from_config` in a ``spawn`` child (``fork`` after
torch/Lightning have started threads is unsafe) under the parent's intra-op thread count,
its progress muted; the child writes only its model folder (``OUT/<name>``, ``model.pt``
atomically, last), and the parent reads it only after :meth:`~BackgroundTraining.wait`
has joined the child. The child ignores SIGINT: on Ctrl-C (which reaches the whole
process group) the parent stops it (:meth:`~BackgroundTraining.stop`, also on any other
exit), so that no child outlives the run. The training seeds itself
(``train.seed``), so the model is the one the parent would have trained itself.

Top-level imports: the standard library only, so that the child starts quickly.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading
import time
import types
from collections.abc import Mapping
from pathlib import Path
from typing import Any


class BaselineFailed(RuntimeError):
    """The background training failed; the message names the model and gives the child's
    error (its traceback in :attr:`child_traceback`)."""

    def __init__(self, message: str, child_traceback: str = ""):
        super().__init__(message)
        self.child_traceback = child_traceback


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS says, else all)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def spare_cores(threads: int) -> bool:
    """A second training of ``threads`` intra-op threads gets cores of its own: the
    process may use at least ``2 * threads`` cores (``threads`` >= 1)."""
    return threads >= 1 and usable_cores() >= 2 * threads


def _train(cfg: Mapping[str, Any], out: str, threads: int, conn) -> None:
    """The child: train ``cfg`` into ``out`` with ``threads`` intra-op threads; send
    ``("ok", seconds)`` or ``("error", "Type: message", traceback)`` to the parent."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops us (inherited already)
    try:
        t0 = time.perf_counter()
        import torch

        torch.set_num_threads(threads)
        from torchdnn.io import claimed_by_parent
        from torchdnn.training.trainer import train_from_config

        claimed_by_parent(out)  # the parent holds the run folder (no lock file of ours)
        train_from_config(cfg, out=out, progress=False, force=True)
        conn.send(("ok", time.perf_counter() - t0))
    except BaseException as exc:  # noqa: BLE001 - every failure goes back to the parent
        import traceback

        conn.send(("error", f"{type(exc).__name__}: {exc}", traceback.format_exc()))
    finally:
        conn.close()


class BackgroundTraining:
    """``train_from_config(cfg, out=out)`` in a spawned child with ``threads`` intra-op
    threads (the parent's by default); ``what`` names the model in messages. A context
    manager: leaving it stops the child if it still runs."""

    def __init__(self, cfg: Mapping[str, Any], out: str | Path, what: str,
                 threads: int | None = None):
        import torch

        self.what, self.dir = what, Path(out) / cfg["name"]
        n = torch.get_num_threads() if threads is None else threads
        ctx = multiprocessing.get_context("spawn")
        self._conn, child_conn = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_train, args=(dict(cfg), str(out), n, child_conn),
                                 name=f"torchdnn {cfg['name']} training", daemon=True)
        main = threading.current_thread() is threading.main_thread()
        before = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        # spawn re-imports the parent's __main__ script in the child, which would run a
        # user script's unguarded top-level code (e.g. its own run_experiment) again; the
        # child needs nothing from it, so it is shown a bare __main__ while it starts
        parent_main = sys.modules["__main__"]
        sys.modules["__main__"] = types.ModuleType("__main__")
        try:  # the child inherits SIG_IGN from its first instruction (no traceback noise)
            self._proc.start()
        finally:
            sys.modules["__main__"] = parent_main
            if main:
                signal.signal(signal.SIGINT, signal.default_int_handler if before is None
                              else before)
        child_conn.close()  # ours: recv() then sees EOF if the child dies without a word
        self.pid = self._proc.pid

    def __enter__(self) -> BackgroundTraining:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def wait(self) -> float:
        """Block until the child ends; its training seconds, or :class:`BaselineFailed`."""
        try:
            reply = self._conn.recv()
        except EOFError:
            reply = None
        self._proc.join()
        self._conn.close()
        if reply is None:
            raise BaselineFailed(f"{self.what}: its background training process (pid "
                                 f"{self.pid}) ended with exit code {self._proc.exitcode} "
                                 f"without a result; nothing was read from {self.dir}")
        if reply[0] != "ok":
            raise BaselineFailed(f"{self.what}: its training in a background process failed: "
                                 f"{reply[1]}", reply[2])
        return float(reply[1])

    def stop(self) -> None:
        """End the child if it still runs (SIGTERM, then SIGKILL after 5 s) and reap it."""
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(5.0)
            if self._proc.is_alive():
                self._proc.kill()
        self._proc.join()
        self._conn.close()

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()


__all__ = ["BackgroundTraining", "BaselineFailed", "spare_cores", "usable_cores"]
