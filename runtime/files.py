"""Atomic file output: a reader never sees a half-written checkpoint, model or report.

The file appears with the mode a plain ``open(path, "w")`` would give it: a new file gets
``0666`` less the process umask, a replaced file keeps its mode (the temporary file it is
written to would otherwise be ``0600``, whatever the umask).
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

from runtime.errors import ConfigError

__all__ = ["atomic_output", "atomic_write_text", "atomic_write_bytes", "check_output_path", "process_umask"]

_UMASK_LOCK = threading.Lock()


def process_umask() -> int:
    """The process umask, read without changing it where the system says it (Linux), else by a brief swap."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    with _UMASK_LOCK:  # os.umask can only be read by setting it; threads of this module take turns
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def _mode_for(target: Path) -> int:
    """What ``open(target, "w")`` would leave: the existing file's mode, or 0666 less the umask."""
    try:
        return stat.S_IMODE(target.stat().st_mode)
    except FileNotFoundError:
        return 0o666 & ~process_umask()


def check_output_path(path: str | os.PathLike[str]) -> Path:
    """The output path as a Path, or a ConfigError if its folder does not exist."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise ConfigError(f"cannot write {p}: folder {parent} does not exist")
    if p.is_dir():
        raise ConfigError(f"cannot write {p}: it is a folder; give a file name")
    return p


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path`` in one rename.

    On an exception the temporary file is removed and ``path`` is left as it was.
    """
    target = check_output_path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent or ".")
    try:
        os.fchmod(fd, _mode_for(target))
    finally:
        os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp_path, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))
