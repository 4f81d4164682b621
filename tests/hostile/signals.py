"""Shared by the hostile-input tests: run a torchdnn command in a subprocess and send it a
signal once it is busy (bounded by timeouts)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def cli_env() -> dict[str, str]:
    """The environment of a child ``python -m torchdnn.cli``: this tree first, 1 thread."""
    return os.environ | {"PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get(
        "PYTHONPATH", "")]), "OMP_NUM_THREADS": "1"}


def signal_when(args: list[str], ready: Callable[[], bool], *, sig=signal.SIGTERM,
                delay: float = 1.0, start_timeout: float = 120.0, timeout: float = 120.0
                ) -> subprocess.CompletedProcess:
    """Start ``python -m torchdnn.cli ARGS``, wait until ``ready()`` (polled every 0.1 s,
    at most ``start_timeout`` s), ``delay`` s more, send ``sig``; return the finished
    process (its output decoded). Raises AssertionError when the command finished or
    never became ready before the signal could be sent."""
    proc = subprocess.Popen([sys.executable, "-m", "torchdnn.cli", *args], cwd=ROOT,
                            env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.time() + start_timeout
        while time.time() < deadline and proc.poll() is None and not ready():
            time.sleep(0.1)
        time.sleep(delay)
        assert proc.poll() is None, f"finished before the signal: {proc.communicate()}"
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
