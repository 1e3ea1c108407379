"""Recording a link's traffic into files the standard tools read (``--record FILE``).

Every record a link receives or is given to send is written, with its time, in the format
the file's suffix names (:data:`RECORDING_FORMATS`):

* ``.tlog``: a MAVLink 2 telemetry log as pymavlink's ``mavutil`` writes one (each frame
  preceded by its UNIX time in microseconds, 8 bytes big-endian), readable by
  ``mavlogdump.py`` (with the swarm dialect: ``python -m runtime.links.mavlogdump``),
  MAVProxy and QGroundControl;
* ``.asc``, ``.blf``, ``.log``, ``.csv``: CAN frames through python-can's writers
  (``can.Logger``), readable by ``can.player``, ``can.logconvert``, ``canplayer`` (``.log``),
  Vector tools (``.asc``, ``.blf``) and, for CAN FD frames, any tool with the DBC
  ``python -m runtime.links.can_dbc`` writes.

The format does not have to match the link: a MAVLink run may be recorded as ``.blf`` and
a CAN run as ``.tlog``.  What is written is each *record* encoded afresh by the format's
own encoder, unsigned and as the record's sender would encode it (a SensorFrame as the
firmware, a WheelCommand as the runtime, a round marker as the bridge), not a byte copy of
the wire: signatures, MACs, frames that did not decode and the link's counters are not in
it.  CAN frames are CAN FD when the recorded link is (``fd=True``), else classic.

Recording never slows a tick nor stops a runtime from failing safe: the link's thread only
queues the record (a lock and a queue put); a writer thread encodes and writes.  A full
queue (a disk far slower than the swarm) drops records and counts them; a write that fails
(a full disk) is one warning, then the recording stops and the run goes on, as the tick
log does.  The writer flushes at least every :data:`FLUSH_PERIOD_S`, so a process that is
killed leaves a readable file missing at most its last half second.
"""

from __future__ import annotations

import logging
import queue
import struct
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.errors import ConfigError
from runtime.links.base import Link
from runtime.messages import Heartbeat, NeighbourState, Record, Role, SensorFrame, WheelCommand

__all__ = [
    "RECORDING_FORMATS",
    "FLUSH_PERIOD_S",
    "Recorder",
    "RecordingLink",
    "check_recording_path",
    "recording_kind",
    "robot_recording_path",
    "open_recorder",
    "record_link",
    "uses_can_fd",
    "sender_role",
]

log = logging.getLogger(__name__)

#: suffix -> (kind, format, tools that read it); the one list every ``--record`` option and ``swarm-replay`` accept
RECORDING_FORMATS: dict[str, tuple[str, str, str]] = {
    ".tlog": ("mavlink", "MAVLink 2 telemetry log", "mavlogdump, MAVProxy, QGroundControl"),
    ".asc": ("can", "Vector ASCII CAN log", "python-can, CANalyzer"),
    ".blf": ("can", "Vector binary CAN log", "python-can, CANalyzer"),
    ".log": ("can", "can-utils candump log", "python-can, canplayer"),
    ".csv": ("can", "python-can CSV log", "python-can; no CAN FD flag, no direction"),
}
#: longest time a written record may wait in the writer's buffer before it is flushed
FLUSH_PERIOD_S = 0.5
#: records waiting for the writer thread before new ones are dropped (about 15 minutes of a robot's traffic)
QUEUE_RECORDS = 100_000
_TLOG_STAMP = struct.Struct(">Q")


def _known_formats() -> str:
    mavlink = [s for s, (kind, _, _) in RECORDING_FORMATS.items() if kind == "mavlink"]
    can = [s for s, (kind, _, _) in RECORDING_FORMATS.items() if kind == "can"]
    return f"{', '.join(mavlink)} (MAVLink), {', '.join(can)} (CAN, python-can)"


def recording_kind(path: str | Path, option: str = "--record") -> str:
    """``"mavlink"`` or ``"can"`` from the file's suffix; a ConfigError listing the known suffixes otherwise."""
    suffix = Path(path).suffix.lower()
    try:
        return RECORDING_FORMATS[suffix][0]
    except KeyError:
        shown = repr(suffix) if suffix else "(none)"
        raise ConfigError(f"{option} {path}: unknown recording format {shown}; known: {_known_formats()}") from None


def check_recording_path(path: str | Path, option: str = "--record") -> Path:
    """``path`` checked for writing a recording: a known suffix and a folder that exists."""
    from runtime.files import check_output_path

    recording_kind(path, option)
    try:
        return check_output_path(path)
    except ConfigError as exc:
        raise ConfigError(f"{option} {path}: {exc}") from None


def robot_recording_path(path: str | Path, robot_id: int) -> Path:
    """The file of one robot's link when one process records many (the bridge): ``sil.tlog`` -> ``sil.robot3.tlog``."""
    p = Path(path)
    return p.with_name(f"{p.stem}.robot{robot_id}{p.suffix}")


def uses_can_fd(link: Link) -> bool:
    """Whether ``link`` sends CAN FD frames (a CAN link opened with ``fd=True``); False for other transports."""
    return bool(getattr(getattr(link, "options", None), "fd", False))


def sender_role(record: Record) -> Role:
    """Who sends ``record`` in the protocol: a recording encodes it as that end would."""
    if isinstance(record, SensorFrame):
        return Role.FIRMWARE
    if isinstance(record, Heartbeat):
        return record.role
    if isinstance(record, (WheelCommand, NeighbourState)):
        return Role.RUNTIME
    raise TypeError(f"not a link record: {type(record).__name__}")


# ---- file formats -----------------------------------------------------------------------------
class _TlogFile:
    """A MAVLink 2 telemetry log: each frame after its UNIX time in microseconds (8 bytes, big-endian)."""

    def __init__(self, path: Path) -> None:
        self._file = open(path, "wb")
        self._codecs: dict[tuple[Role, int], Any] = {}

    def _codec(self, record: Record) -> Any:
        from runtime.links.mavlink_codec import MavlinkCodec

        key = (sender_role(record), record.robot_id)
        codec = self._codecs.get(key)
        if codec is None:
            codec = self._codecs[key] = MavlinkCodec(key[0], key[1])
        return codec

    def write(self, time_s: float, record: Record, received: bool) -> None:
        stamp = _TLOG_STAMP.pack(max(0, round(time_s * 1e6)))
        self._file.write(b"".join(stamp + frame for frame in self._codec(record).encode_frames(record)))

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        self._file.close()


class _CanLogFile:
    """CAN frames through python-can's writer for the suffix (``can.Logger``); link sequence per stream."""

    def __init__(self, path: Path, fd: bool) -> None:
        import can

        self._can = can
        self._writer = can.Logger(str(path))
        self._fd = fd
        self._link_seq: dict[tuple[int, int], int] = {}

    def write(self, time_s: float, record: Record, received: bool) -> None:
        from runtime.links import can_codec

        header = can_codec.header_for(record)
        stream = (int(header.msg_type), header.source)
        link_seq = self._link_seq.get(stream, 0)
        self._link_seq[stream] = (link_seq + 1) % can_codec.LINK_SEQ_MODULUS
        body = can_codec.encode_body(record, link_seq, header)
        for frame in can_codec.split_body(header, body, self._fd):
            self._writer.on_message_received(self._can.Message(
                timestamp=time_s, arbitration_id=frame.can_id, is_extended_id=True, data=frame.data,
                is_fd=frame.is_fd, is_rx=received,
            ))

    def flush(self) -> None:
        # BLF keeps frames in a container until it is full; writing it out keeps a killed run readable
        flush_container = getattr(self._writer, "_flush", None)
        if callable(flush_container):
            flush_container()
        file = getattr(self._writer, "file", None)
        if file is not None:
            file.flush()

    def close(self) -> None:
        self._writer.stop()


# ---- the recorder ---------------------------------------------------------------------------
@dataclass(frozen=True)
class _Entry:
    time_s: float
    record: Record
    received: bool


#: what the writer thread takes when nothing arrived for a flush period: time to flush
_IDLE = object()


class Recorder:
    """One recording file, written by a thread of its own; links hand it records with :meth:`add`.

    ``can_fd``: CAN recordings write CAN FD frames instead of classic ones.  ``clock``: UNIX
    time in seconds (what the file's timestamps are); times are made non-decreasing in
    file order.  Links share a recorder (a runtime's firmware and neighbour links write one
    file): each :meth:`attach` is matched by a :meth:`release`, and the file is closed at
    the last release (or by :meth:`close`).
    """

    def __init__(self, path: str | Path, *, can_fd: bool = False, clock: Callable[[], float] = time.time,
                 queue_records: int = QUEUE_RECORDS) -> None:
        self.path = Path(path)
        self.kind = recording_kind(self.path)
        self.recorded = 0
        self.dropped = 0
        self.failed = False
        self._clock = clock
        self._last_s = -float("inf")
        self._lock = threading.Lock()
        self._users = 0
        self._closed = False
        try:
            self._file: _TlogFile | _CanLogFile = (_TlogFile(self.path) if self.kind == "mavlink"
                                                   else _CanLogFile(self.path, can_fd))
        except OSError as exc:
            raise ConfigError(f"cannot write the recording {self.path}: {exc.strerror or exc}") from None
        self._queue: queue.Queue[_Entry | None] = queue.Queue(queue_records)
        self._thread = threading.Thread(target=self._write_loop, name=f"record-{self.path.name}", daemon=True)
        self._thread.start()

    def attach(self) -> "Recorder":
        with self._lock:
            self._users += 1
        return self

    def release(self) -> None:
        with self._lock:
            self._users -= 1
            last = self._users <= 0
        if last:
            self.close()

    def add(self, record: Record, *, received: bool) -> None:
        """Queue ``record`` (never blocks, never raises): stamped now, written by the recorder's thread."""
        with self._lock:
            if self._closed or self.failed:
                return
            now = max(self._clock(), self._last_s)
            self._last_s = now
            try:
                self._queue.put_nowait(_Entry(now, record, received))
            except queue.Full:
                self.dropped += 1
                if self.dropped == 1 or self.dropped % 1000 == 0:
                    log.warning("recording %s falls behind: %d record(s) not recorded", self.path, self.dropped)

    def close(self) -> None:
        """Write what is queued, close the file.  Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._queue.put(None)
        self._thread.join(timeout=10.0)
        try:
            self._file.close()
        except Exception as exc:  # a full disk at the very end: the file keeps what was flushed
            if not self.failed:
                log.warning("recording %s: closing failed (%s)", self.path, exc)
        log.info("recording %s: %d records written, %d dropped", self.path, self.recorded, self.dropped)

    def _write_loop(self) -> None:
        last_flush = time.monotonic()
        dirty = False
        while True:
            try:
                entry = self._queue.get(timeout=FLUSH_PERIOD_S)
            except queue.Empty:
                entry = _IDLE
            if entry is None:
                break
            if isinstance(entry, _Entry) and self._guarded(lambda e=entry: self._file.write(e.time_s, e.record, e.received)):
                self.recorded += 1
                dirty = True
            if dirty and (entry is _IDLE or time.monotonic() - last_flush >= FLUSH_PERIOD_S):
                self._guarded(self._file.flush)
                last_flush = time.monotonic()
                dirty = False
        if dirty:
            self._guarded(self._file.flush)

    def _guarded(self, write: Callable[[], None]) -> bool:
        """Run one file operation; a failure (a full disk) stops the recording with one warning."""
        if self.failed:
            return False
        try:
            write()
            return True
        except Exception as exc:  # OSError from the disk, or a writer's own error: the run must go on
            self.failed = True
            log.warning("recording %s failed (%s); the run goes on without it", self.path, exc)
            return False


def open_recorder(path: str | Path, *, can_fd: bool = False, option: str = "--record") -> Recorder:
    """A :class:`Recorder` for ``path`` after :func:`check_recording_path` (ConfigError: one line naming ``option``)."""
    return Recorder(check_recording_path(path, option), can_fd=can_fd)


# ---- the link wrapper ------------------------------------------------------------------------
class RecordingLink(Link):
    """``inner`` with every record it receives or sends also given to ``recorder``.

    Everything else is ``inner``'s: its address, its :attr:`stats` (the same object), its
    descriptor, its quantisation and any transport attribute (``local_address``, ``peer``,
    ...).  Closing it closes ``inner`` and releases the recorder.
    """

    def __init__(self, inner: Link, recorder: Recorder) -> None:
        super().__init__(inner.address)
        self.inner = inner
        self.stats = inner.stats
        self.recorder = recorder.attach()
        self.scheme = inner.scheme

    def send(self, record: Record) -> None:
        self.inner.send(record)
        self.recorder.add(record, received=False)

    def send_many(self, records: Iterable[Record]) -> None:
        batch = list(records)
        self.inner.send_many(batch)
        for record in batch:
            self.recorder.add(record, received=False)

    def recv(self, timeout_s: float | None = 0.0) -> Record | None:
        record = self.inner.recv(timeout_s)
        if record is not None:
            self.recorder.add(record, received=True)
        return record

    def fileno(self) -> int:
        return self.inner.fileno()

    def quantise(self, record: Record) -> Record:
        return self.inner.quantise(record)

    @property
    def closed(self) -> bool:
        return self.inner.closed

    def close(self) -> None:
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        try:
            self.inner.close()
        finally:
            self.recorder.release()

    def __getattr__(self, name: str) -> Any:
        # only reached for attributes this wrapper lacks: the transport's own (local_address, peer, bus...)
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)


def record_link(link: Link, path: str | Path | None, *, robot_id: int | None = None) -> Link:
    """``link`` recording into ``path`` (per robot: :func:`robot_recording_path` when ``robot_id`` is given).

    ``path`` None: ``link`` unchanged.  The recording is closed with the link.  A file that
    cannot be written raises ConfigError and leaves ``link`` open.
    """
    if path is None:
        return link
    target = robot_recording_path(path, robot_id) if robot_id is not None else Path(path)
    return RecordingLink(link, open_recorder(target, can_fd=uses_can_fd(link)))
