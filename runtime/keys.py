"""The swarm key: one 32-byte secret per swarm, read from a private file, for every transport.

MAVLink signs frames with it (:mod:`runtime.links.mavlink_signing`), authenticated CAN and model
signatures derive their own keys from it (:mod:`runtime.links.can_auth`,
:mod:`runtime.model_integrity`).  A key file holds 32 raw bytes or 64 hex digits and must be
private to its owner (docs/protocol.md section 9.4).
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path

from runtime.errors import ConfigError

__all__ = ["load_signing_key"]

#: a key file other users may read or write is refused (POSIX mode bits)
_SHARED_MODE_BITS = stat.S_IRGRP | stat.S_IWGRP | stat.S_IROTH | stat.S_IWOTH


def load_signing_key(
    signing_key: bytes | bytearray | None = None, signing_key_file: str | Path | None = None
) -> bytes | None:
    """The 32-byte secret key from ``signing_key`` or ``signing_key_file`` (not both).

    A key file holds either the 32 raw bytes or 64 hexadecimal digits (whitespace ignored),
    and must be private to its owner: a file other users may read or write is refused
    (on POSIX systems; the fix is ``chmod 600 FILE``).
    """
    if signing_key is not None and signing_key_file is not None:
        raise ConfigError("give signing_key or signing_key_file, not both")
    if signing_key_file is not None:
        path = Path(signing_key_file)
        raw = _read_private_file(path)
        text = raw.strip()
        if len(raw) == 32:
            signing_key = raw
        elif len(text) == 64 and re.fullmatch(rb"[0-9a-fA-F]{64}", text):
            signing_key = bytes.fromhex(text.decode())
        else:
            raise ConfigError(
                f"swarm key file {path} must hold 32 raw bytes or 64 hex digits; it holds {len(raw)} bytes"
            )
    if signing_key is None:
        return None
    if not isinstance(signing_key, (bytes, bytearray)) or len(signing_key) != 32:
        got = f"{len(signing_key)} bytes" if isinstance(signing_key, (bytes, bytearray)) else type(signing_key).__name__
        raise ConfigError(f"the swarm key must be 32 bytes; got {got}")
    return bytes(signing_key)


def _read_private_file(path: Path) -> bytes:
    """The bytes of key file ``path``; ConfigError if it cannot be read or other users may read or replace it."""
    try:
        with open(path, "rb") as f:
            mode = os.fstat(f.fileno()).st_mode  # of the file read, not of whatever the name points to later
            raw = f.read()
    except OSError as exc:
        raise ConfigError(f"cannot read swarm key file {path}: {exc.strerror or exc}") from None
    if os.name == "posix" and mode & _SHARED_MODE_BITS:
        raise ConfigError(
            f"swarm key file {path} is open to other users (mode {stat.S_IMODE(mode):04o}); "
            f"make it private: chmod 600 {path}"
        )
    return raw
