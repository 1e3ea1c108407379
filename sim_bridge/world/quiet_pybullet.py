"""Import pybullet without its "pybullet build time: ..." line.

The C extension prints that line from C when it is first imported (to stderr in the pybullet
builds we pin, to stdout in some older ones), so Python's ``sys.stdout``/``sys.stderr`` never see
it and every command that touches the twin would start with it.  :func:`import_pybullet` points
file descriptors 1 and 2 at temporary files for the import, flushes the C library's buffers into
them, puts the descriptors back and writes everything the import printed to where it was going,
except that one line.  A warning printed by the extension is still seen, and an import error is
an exception as before (raised after the descriptors are restored).
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib
import os
import sys
import tempfile
from types import ModuleType

__all__ = ["import_pybullet", "BANNER_PREFIX"]

#: the line the extension prints on import
BANNER_PREFIX = b"pybullet build time"
_STDOUT_FD, _STDERR_FD = 1, 2


def _flush_c_streams() -> None:
    """``fflush(NULL)``: push what the C library holds for every stream to its descriptor."""
    with contextlib.suppress(OSError, AttributeError, TypeError):  # no C library to name (not POSIX)
        ctypes.CDLL(None).fflush(None)


def _flush_python_streams() -> None:
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(ValueError, OSError, AttributeError):  # closed or absent streams
            stream.flush()


def import_pybullet() -> ModuleType:
    """The ``pybullet`` module, imported with its banner dropped (see the module docstring)."""
    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    try:
        saved = {fd: os.dup(fd) for fd in (_STDOUT_FD, _STDERR_FD)}
    except OSError:  # a standard descriptor is closed: nothing to keep clean
        return importlib.import_module("pybullet")
    _flush_python_streams()  # what Python already holds goes out first, in order
    captures = {fd: tempfile.TemporaryFile() for fd in saved}
    try:
        try:
            for fd, capture in captures.items():
                os.dup2(capture.fileno(), fd)
            return importlib.import_module("pybullet")
        finally:
            _flush_c_streams()
            for fd, original in saved.items():
                os.dup2(original, fd)
    finally:
        for fd, capture in captures.items():
            os.close(saved[fd])
            capture.seek(0)
            printed = capture.read()
            capture.close()
            rest = b"".join(line for line in printed.splitlines(keepends=True) if not line.startswith(BANNER_PREFIX))
            if rest:
                os.write(fd, rest)
