"""Low-level file writing shared by the library: atomic writes with the user's umask and
output folders that are never silently reused.

Every file the library writes goes through :func:`atomic_write_bytes`: the data lands in
a temporary file next to the destination, is flushed to disk and renamed over it, so an
interrupted write never leaves a truncated file under the final name. The temporary file
of :func:`tempfile.mkstemp` is ``-rw-------``; the final file gets the permissions a plain
``open(path, "w")`` would give (``0o666 & ~umask``).
"""

from __future__ import annotations

import atexit
import io
import json
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch


class OutputExistsError(FileExistsError):
    """An output folder already holds files and ``force`` was not given."""


class OutputDirError(OSError):
    """An output folder cannot be created or written (checked before any computing)."""


class OutputBusyError(OutputExistsError):
    """Another live process writes into the same output folder (its lock names it)."""


def umask() -> int:
    """The process's file-creation mask (read without changing it)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


_umask = umask


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def jsonable(v: Any) -> Any:
    """``json.dumps`` fallback for tensors, arrays, numpy scalars, dtypes and paths."""
    if isinstance(v, (torch.Tensor, np.ndarray)):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, (torch.dtype, torch.device, Path)):
        return str(v)
    return repr(v)


def to_numpy(v: Any) -> np.ndarray:
    if isinstance(v, torch.Tensor):
        return v.detach().cpu().numpy()
    return np.asarray(v)


def atomic_write_json(path: str | Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True, default=jsonable)
                              + "\n").encode())


def atomic_save_npz(path: str | Path, arrays: Mapping[str, Any]) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: to_numpy(v) for k, v in arrays.items()})  # type: ignore[arg-type]  # arrays, not allow_pickle
    atomic_write_bytes(path, buf.getvalue())


def atomic_save_figure(path: str | Path, fig, dpi: int = 110) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())


def inside(path: str | Path, folder: str | Path) -> bool:
    """Whether ``path`` (resolved, links followed) is ``folder`` or lies below it."""
    p, d = Path(path).resolve(), Path(folder).resolve()
    return p == d or d in p.parents


# --- one writer per output folder ------------------------------------------------------
# A folder is claimed by a lock file next to it, ``PARENT/.NAME.torchdnn-lock``, created
# with O_EXCL (atomic) and holding the claimant's pid and command line. A second process
# is refused with that name while the claimant lives; the lock of a dead process is
# stale and taken over. Locks are released when the command ends (``release_locks``,
# also at interpreter exit); a folder inside one this process holds needs no own lock.
LOCK_SUFFIX = ".torchdnn-lock"
_held: dict[Path, Path | None] = {}  # resolved folder -> its lock file (None: see below)


def lock_path(folder: str | Path) -> Path:
    """The lock file that claims ``folder``."""
    folder = Path(folder).resolve()
    return folder.parent / f".{folder.name}{LOCK_SUFFIX}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _read_lock(lock: Path) -> dict[str, Any]:
    try:
        info = json.loads(lock.read_text())
        return info if isinstance(info, dict) else {}
    except (OSError, ValueError):
        return {}


def claim_output_dir(path: str | Path, *, what: str = "--out") -> bool:
    """Claim ``path`` for this process; True when newly claimed. Raises
    :class:`OutputBusyError` naming the live process (pid, command) that holds it.
    A parent that cannot hold the lock file (read-only) leaves the folder unclaimed."""
    import sys

    folder = Path(path).resolve()
    if folder in _held or any(p in _held for p in folder.parents):
        return False
    lock = lock_path(folder)
    try:  # a new nested --out: its parent must exist to hold the lock
        lock.parent.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False  # prepare_output_dir reports the folder as not creatable
    for _ in range(3):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666 & ~umask())
        except FileExistsError:
            info = _read_lock(lock)
            pid = info.get("pid")
            if isinstance(pid, int) and pid != os.getpid() and _alive(pid):
                cmd = str(info.get("command", "?"))
                cmd = cmd if len(cmd) <= 120 else cmd[:117] + "..."
                raise OutputBusyError(
                    f"{what} {str(path)!r}: in use by another run, pid {pid} ({cmd}); wait "
                    f"for it to end or choose another folder (its lock: {lock})"
                ) from None
            if not info and time_since(lock) < 2.0:  # being written by its creator
                import time

                time.sleep(0.2)
                continue
            lock.unlink(missing_ok=True)  # stale: its process is gone (or it is ours)
            continue
        except OSError:
            return False  # cannot hold a lock there (read-only parent): unclaimed
        with os.fdopen(fd, "w") as f:
            json.dump({"pid": os.getpid(), "command": " ".join(sys.argv)}, f)
        _held[folder] = lock
        return True
    raise OutputBusyError(f"{what} {str(path)!r}: cannot claim the folder ({lock} keeps "
                          "changing); another run is starting there")


def time_since(path: Path) -> float:
    """Seconds since ``path`` was last modified (inf when it is gone)."""
    import time

    try:
        return time.time() - path.stat().st_mtime
    except OSError:
        return float("inf")


def claimed_by_parent(path: str | Path) -> None:
    """Treat ``path`` as claimed: a child process writing into a folder its parent
    process holds (e.g. a background training inside the parent's run folder)."""
    _held.setdefault(Path(path).resolve(), None)


def release_output_dir(path: str | Path) -> None:
    """Release this process's claim on ``path`` (no-op when not held)."""
    lock = _held.pop(Path(path).resolve(), None)
    if lock is not None and _read_lock(lock).get("pid") == os.getpid():
        lock.unlink(missing_ok=True)


def release_locks() -> None:
    """Release every folder this process claimed (end of a command, interpreter exit)."""
    for folder in list(_held):
        release_output_dir(folder)


atexit.register(release_locks)


def _visible(entries: list[Path]) -> str:
    names = sorted(p.name for p in entries)
    return ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")


def _remove_stale_staging(path: Path) -> None:
    """Remove staging folders ``.partial-PID-*`` left by a process that is gone (killed
    before it could clean up), so that they never block a rerun."""
    import re
    import shutil

    for entry in path.glob(".partial-*"):
        m = re.match(r"\.partial-(\d+)-", entry.name)
        if m and entry.is_dir() and not _alive(int(m.group(1))):
            shutil.rmtree(entry, ignore_errors=True)


def staging_dir(out: Path) -> Path:
    """A hidden staging folder ``out/.partial-PID-XXXX`` with the user's permissions."""
    staging = Path(tempfile.mkdtemp(dir=out, prefix=f".partial-{os.getpid()}-"))
    os.chmod(staging, 0o777 & ~umask())
    return staging


def prepare_output_dir(path: str | Path, *, force: bool = False, what: str = "--out") -> Path:
    """Check (before any computing) that ``path`` can receive outputs, claim it for this
    process (:func:`claim_output_dir`) and create it.

    Refuses, with an error naming ``what``, a path that is a file, a folder another
    live process writes into, a folder that cannot be created or written, and a
    non-empty folder unless ``force`` (then files of the same names are replaced; other
    files are left alone). Staging folders of dead processes are removed first."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(f"{what} {str(path)!r}: exists and is not a folder")
    claimed = claim_output_dir(path, what=what)
    try:
        if path.is_dir():
            _remove_stale_staging(path)
        entries = list(path.iterdir()) if path.is_dir() else []
        if entries and not force:
            raise OutputExistsError(
                f"{what} {str(path)!r}: folder is not empty (holds {_visible(entries)}); "
                "choose another folder or pass --force (force=True from Python) to write "
                "into it")
    except BaseException:
        if claimed:
            release_output_dir(path)
        raise
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write-check."):
            pass
    except OSError as exc:
        raise OutputDirError(f"{what} {str(path)!r}: cannot write there "
                             f"({exc.strerror or exc})") from None
    return path
