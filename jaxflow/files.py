"""Files written atomically: the one writer every run folder, checkpoint, cache and
record goes through.

A write goes to a temporary file beside its target (``.NAME.tmp-PID``), is flushed to
disk, then ``os.replace``d onto the final name, which is atomic on POSIX; the rename
itself is made durable by syncing the folder. :func:`clean_stale_temps` removes what
a writer killed before its rename left.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
from pathlib import Path

import numpy as np

#: The temporary file ``atomic_write`` writes beside ``path``: ``.NAME.tmp-PID``.
_TEMP = re.compile(r"\.(?P<name>.+)\.tmp-(?P<pid>[0-9]+)")


def temp_path(path: Path) -> Path:
    """Where :func:`atomic_write` writes before the rename: ``.NAME.tmp-PID``."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def atomic_write(path: str | os.PathLike, payload: bytes | str) -> None:
    """Write ``payload`` (text is UTF-8) to ``path`` atomically: a temporary file
    beside it, flushed to disk, then renamed onto it, so a reader sees the old file
    or the new one, never half of one. A write that fails (a full disk) removes its
    temporary file; one that is killed or interrupted leaves it for
    :func:`clean_stale_temps`."""
    path = Path(path)
    if isinstance(payload, str):
        payload = payload.encode()
    tmp = temp_path(path)
    try:
        with open(tmp, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except Exception:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    # Persist the rename itself (the directory entry).
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: alive
        return True
    except (OverflowError, ValueError):  # not a pid this system can have
        return False
    return True


def clean_stale_temps(root: str | os.PathLike) -> list[Path]:
    """Remove the temporary files that :func:`atomic_write` left under ``root``
    (recursively) when its process died before the rename (``kill -9`` or a crash
    during a save); returns the paths removed.

    Such a file holds half a checkpoint at most, and the final file beside it is
    intact (the rename never happened), so nothing is lost. A file whose writer is
    alive on this machine (this process included) is being written and is kept; a
    dead writer's pid reused by a live process keeps its file too (left, not lost).
    """
    removed = []
    for folder, _, names in os.walk(root):
        for name in names:
            m = _TEMP.fullmatch(name)
            if m is None:
                continue
            pid = int(m.group("pid"))
            if pid == os.getpid() or _pid_alive(pid):
                continue
            path = Path(folder) / name
            try:
                path.unlink()
            except FileNotFoundError:  # removed meanwhile
                continue
            removed.append(path)
    return sorted(removed)


def atomic_npz(path: str | os.PathLike, arrays: dict, *, compressed: bool = False):
    """``arrays`` as an ``.npz`` archive at ``path``, written atomically."""
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    atomic_write(path, buf.getvalue())
