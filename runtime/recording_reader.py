"""Reading a recording back into records (``swarm-replay``): MAVLink ``.tlog`` and python-can CAN logs.

:func:`read_recording` takes any file of :data:`runtime.recording.RECORDING_FORMATS`, written
by ``--record`` or by the standard tools (a ``mavutil`` telemetry log of the swarm's traffic,
``can.logger`` or ``candump -l`` on a robot's bus), and returns every record it holds, in
file order, with its time.  Frames that do not decode (another protocol's, corrupted,
authenticated CAN frames, which a reader without the key cannot open) are counted, not
errors; a file of which nothing decodes is refused (:class:`RecordingError`), as is an
unknown suffix.  A file cut short (a killed recorder) gives the records before the cut.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError
from runtime.links.base import MalformedFrame, RejectedFrame
from runtime.messages import Record
from runtime.recording import RECORDING_FORMATS, recording_kind

__all__ = ["RecordingError", "RecordedEntry", "Recording", "read_recording"]

log = logging.getLogger(__name__)

_MAGIC_V2 = 0xFD
_MAGIC_V1 = 0xFE
_STAMP_BYTES = 8
_V2_HEADER_AND_CRC = 12  # magic, len, incompat, compat, seq, sys, comp, msgid x3 + CRC x2
_V2_SIGNATURE = 13
_V1_HEADER_AND_CRC = 8


class RecordingError(ConfigError):
    """The file is no recording of swarm traffic (one line: which file, what was expected)."""


@dataclass(frozen=True)
class RecordedEntry:
    """One record of a recording and its time (seconds; UNIX time for ``--record`` files)."""

    time_s: float
    record: Record


@dataclass(frozen=True)
class Recording:
    """A recording's records in file order; ``undecoded`` frames did not make a record.

    ``quantise`` rounds a record as this format carries it (float32 on MAVLink, 0.1 mm/s on
    CAN), so a record computed now compares equal to one read from the file.
    """

    path: Path
    kind: str  # "mavlink" or "can"
    entries: tuple[RecordedEntry, ...]
    undecoded: int
    quantise: Callable[[Record], Record]

    @property
    def description(self) -> str:
        return RECORDING_FORMATS[self.path.suffix.lower()][1]


def read_recording(path: str | Path, contract: Contract = CONTRACT_V1, *, option: str = "FILE") -> Recording:
    """Every record in ``path`` (see the module docstring); RecordingError for a file that is none."""
    p = Path(path)
    kind = recording_kind(p, option)
    if not p.is_file():
        raise RecordingError(f"{p}: no such file")
    if kind == "mavlink":
        entries, undecoded, quantise = _read_tlog(p, contract)
    else:
        entries, undecoded, quantise = _read_can_log(p, contract)
    if not entries:
        raise RecordingError(f"{p}: no swarm records in it ({undecoded} frame(s) that do not decode); "
                             f"it is not a recording of this protocol's traffic")
    return Recording(p, kind, tuple(entries), undecoded, quantise)


# ---- MAVLink telemetry logs -------------------------------------------------------------------
def _tlog_decoder(contract: Contract) -> Any:
    """A codec that delivers every record of every sender (a recording holds all sides of a link)."""
    from runtime.links.mavlink_codec import MavlinkCodec
    from runtime.messages import Role

    class _AllSides(MavlinkCodec):
        def _is_echo(self, sysid: int, compid: int) -> bool:
            return False  # the bridge's own frames are part of the recording, not an echo of this reader

    return _AllSides(Role.BRIDGE, None, contract=contract)


def _frame_length(data: bytes, start: int) -> int | None:
    """Bytes of the MAVLink frame at ``start``, or None when no frame starts there."""
    if start + 2 >= len(data):
        return None
    magic = data[start]
    if magic == _MAGIC_V2:
        signed = data[start + 2] & 0x01
        return _V2_HEADER_AND_CRC + data[start + 1] + (_V2_SIGNATURE if signed else 0)
    if magic == _MAGIC_V1:
        return _V1_HEADER_AND_CRC + data[start + 1]
    return None


def _read_tlog(path: Path, contract: Contract) -> tuple[list[RecordedEntry], int, Callable[[Record], Record]]:
    data = path.read_bytes()
    decoder = _tlog_decoder(contract)
    entries: list[RecordedEntry] = []
    undecoded = 0
    pos = 0
    while pos + _STAMP_BYTES < len(data):
        start = pos + _STAMP_BYTES
        length = _frame_length(data, start)
        if length is None:
            if pos == 0:
                raise _not_a_tlog(path)
            if entries:
                log.warning("%s: %d byte(s) after offset %d are no telemetry log entry; read up to there",
                            path, len(data) - pos, pos)
            break
        if start + length > len(data):
            if entries:
                log.warning("%s: the last entry is cut short (the recorder was stopped while writing); left out", path)
            break
        time_s = int.from_bytes(data[pos:start], "big") / 1e6
        for item in decoder.feed(data[start:start + length]):
            if isinstance(item, (MalformedFrame, RejectedFrame)):
                undecoded += 1
            elif isinstance(item, Record):
                entries.append(RecordedEntry(time_s, item))
        pos = start + length
    if data and pos == 0:
        raise _not_a_tlog(path)  # shorter than one entry
    return entries, undecoded, decoder.quantise


def _not_a_tlog(path: Path) -> RecordingError:
    return RecordingError(f"{path}: not a MAVLink telemetry log (.tlog: an 8-byte time, then a MAVLink frame, "
                          "repeated); no MAVLink frame after the first 8 bytes")


# ---- CAN logs (python-can) ----------------------------------------------------------------------
def _read_can_log(path: Path, contract: Contract) -> tuple[list[RecordedEntry], int, Callable[[Record], Record]]:
    import can

    from runtime.links import can_codec
    from runtime.links.can_reassembly import Reassembler

    reassembler = Reassembler(contract=contract)
    entries: list[RecordedEntry] = []
    undecoded = 0
    try:
        for message in can.LogReader(str(path)):
            if message.is_error_frame or message.is_remote_frame or not message.is_extended_id:
                continue
            try:
                done = reassembler.push(message.arbitration_id, bytes(message.data), float(message.timestamp))
            except (MalformedFrame, RejectedFrame):
                undecoded += 1
                continue
            undecoded += reassembler.take_incomplete()
            if done is not None:
                entries.append(RecordedEntry(float(message.timestamp), done[0]))
    except Exception as exc:  # python-can's readers raise what their parser meets (ValueError, struct.error, ...)
        if not entries:
            raise RecordingError(f"{path}: python-can cannot read it as {RECORDING_FORMATS[path.suffix.lower()][1]} "
                                 f"({type(exc).__name__}: {exc})") from None
        log.warning("%s: reading stopped at a defect (%s); %d records before it are used", path, exc, len(entries))
    return entries, undecoded, lambda record: can_codec.quantise(record, contract)
