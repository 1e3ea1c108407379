"""The serial side of a MAVLink link: ``mavlink:serial:<device>:<baud>`` (needs pyserial).

A serial line is a byte stream: :class:`SerialPort` reads what arrived and frames it with a
stream :class:`~runtime.links.mavlink_framer.MavlinkFramer` (partial frames wait for the next
read; the framer resynchronises on the next magic byte after line noise).  It offers what
:class:`~runtime.links.mavlink_link.MavlinkLink` needs of a stream transport, as
:mod:`runtime.links.mavlink_tcp` does: ``write(data)``, ``read(timeout_s)`` -> frames,
``fileno()``, ``close()``.
"""

from __future__ import annotations

import importlib
import logging
from typing import Any

from runtime.links.base import LinkError, MalformedFrame
from runtime.links.mavlink_framer import MavlinkFramer

__all__ = ["SerialPort"]

log = logging.getLogger(__name__)


class SerialPort:
    """One serial port, opened with pyserial; LinkError (one line) if pyserial is missing or the port will not open."""

    def __init__(self, device: str, baud: int, name: str) -> None:
        self.name = name
        try:
            serial = importlib.import_module("serial")
        except ImportError:
            raise LinkError(
                f"{name}: MAVLink over serial needs pyserial, which is not installed: pip install pyserial"
            ) from None
        try:
            self._serial: Any = serial.Serial(device, baud, timeout=0)
        except (OSError, ValueError) as exc:  # serial.SerialException is an OSError
            raise LinkError(f"{name}: cannot open serial port: {exc}") from None
        self.framer = MavlinkFramer(stream=True)
        self.closed = False

    def write(self, data: bytes) -> None:
        try:
            self._serial.write(data)
        except (OSError, ValueError) as exc:
            raise LinkError(f"{self.name}: serial write failed: {exc}") from None

    def read(self, timeout_s: float) -> list[bytes | MalformedFrame]:
        """The frames completed by what arrived within ``timeout_s`` (empty: nothing, or only part of a frame)."""
        ser = self._serial
        try:
            ser.timeout = timeout_s
            waiting = ser.in_waiting
            data = ser.read(waiting if waiting else 1)
            if data and not waiting:
                more = ser.in_waiting
                if more:
                    data += ser.read(more)
        except (OSError, ValueError, TypeError) as exc:
            if self.closed:
                return []
            raise LinkError(f"{self.name}: serial read failed: {exc}") from None
        return self.framer.feed(data) if data else []

    def fileno(self) -> int:
        return int(self._serial.fileno())

    def close(self) -> None:
        self.closed = True
        try:
            self._serial.close()
        except Exception:  # closing must not fail
            log.debug("%s: error closing serial port", self.name, exc_info=True)
