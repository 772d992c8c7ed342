"""Atomic file writes: a file appears whole under its name or not at all, and a failed write keeps the old one.

Shared by the play-data files (rpl_jax.play_data) and every file the experiments write (experiments.common).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO


def _umask_mode() -> int:
    """0o666 minus the process umask: the mode `open()` would give a new file (mkstemp gives 0o600)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_open(path: str | Path) -> Iterator[BinaryIO]:
    """A binary file to write `path`'s new contents to, creating missing parent folders.

    The data go to a temporary file in `path`'s folder (same file system, so the rename is atomic), flushed to
    disk and renamed over `path` when the block exits normally; on an exception (KeyboardInterrupt included) the
    temporary file is removed and `path` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write `data` to `path` atomically (see `atomic_open`)."""
    with atomic_open(path) as f:
        f.write(data)


def remove_stale_temporaries(folder: str | Path) -> list[Path]:
    """Remove the temporary files of `atomic_open` (`.<name>.<random>.tmp`) that a process killed mid-write left
    under `folder`, and return them. Call it only while no other writer there can be alive (the experiments call it
    with their run directory's lock held)."""
    stale = [p for p in Path(folder).rglob(".*.tmp") if p.is_file()]
    for p in stale:
        p.unlink(missing_ok=True)
    return stale
