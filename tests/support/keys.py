"""Signing key files as a deployment keeps them: private to their owner (mode 0600).

A key file other users may read is refused by every tool (``load_signing_key``), so a test
or benchmark that writes one writes it with :func:`write_key_file`, whatever the umask.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["PRIVATE_FILE_MODE", "write_key_file"]

#: owner read and write, nobody else anything
PRIVATE_FILE_MODE = 0o600


def write_key_file(path: Path, key: bytes | None = None, *, hex_digits: bool = False,
                   mode: int = PRIVATE_FILE_MODE) -> Path:
    """Write ``key`` (default: 32 random bytes) to ``path`` as raw bytes or 64 hex digits, with ``mode``; returns ``path``.

    ``mode`` other than 0600 makes the files a key loader must refuse.
    """
    key = os.urandom(32) if key is None else key
    data = (key.hex() + "\n").encode() if hex_digits else key
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, PRIVATE_FILE_MODE)
    try:
        os.write(fd, data)
    finally:
        os.close(fd)
    os.chmod(path, mode)  # the mode asked for, whatever the umask or an older file's mode
    return path
