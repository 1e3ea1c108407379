"""CAN reception state: frames -> records (:class:`Reassembler`), and loss counting (:class:`SequenceTracker`).

``docs/protocol_can.md`` ("Transfers", "Sequence numbers and loss") is the specification.
Both classes are built so that one forged frame cannot cost a genuine record, as far as
that is possible without authentication:

* a classic multi-frame transfer is not one slot per stream that any first frame
  overwrites: up to :data:`~runtime.protocol.CAN_TRANSFERS_PER_STREAM` transfers of one
  (type, source, destination) are reassembled side by side, every continuation frame
  extends each transfer waiting for its index, and the CRC (with authentication, the MAC)
  tells at the end which one is genuine.  A forged first frame costs one ``malformed``
  count, not the transfer it was slipped into;
* the link sequence refuses only *repeats* (a record identical to one accepted with the
  same sequence number: a duplicate or a replay).  A different record under a sequence
  number already used is accepted, so a spoofer using the genuine sender's next number no
  longer locks the genuine stream out; what it sends is still accepted (only
  authentication stops that).

With a :class:`~runtime.links.can_auth.CanVerifier` the reassembler reads authenticated
transfers only (an unauthenticated frame is rejected at its first frame) and checks CRC,
freshness and MAC before a field is decoded; without one it reads unauthenticated
transfers only (an authenticated frame is malformed to it: it cannot read the layout).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import TYPE_CHECKING

from runtime.contract import CONTRACT_V1, Contract
from runtime.links import can_codec as codec
from runtime.links.base import MalformedFrame, RejectedFrame
from runtime.links.can_codec import CLASSIC_PAYLOAD_BYTES, LINK_SEQ_MODULUS, CanHeader, MsgType
from runtime.messages import Record
from runtime.protocol import CAN_REASSEMBLY_TIMEOUT_S, CAN_TRANSFERS_PER_STREAM

if TYPE_CHECKING:
    from runtime.links.can_auth import CanVerifier

__all__ = ["Reassembled", "Reassembler", "SequenceTracker"]

#: What a completed transfer gives: the record, its link sequence number, its header.
Reassembled = tuple[Record, int, CanHeader]
_TransferKey = tuple[int, int, int, bool]


@dataclass
class _Partial:
    """One classic transfer being reassembled."""

    key: _TransferKey
    header: CanHeader
    started_s: float
    need: int  # body bytes of the complete transfer
    chunks: bytearray
    next_index: int = 1
    counted: bool = False  # its loss is already counted (a stray frame broke its stream)


class Reassembler:
    """Turns received frames into records, classic multi-frame and CAN FD alike.

    ``push`` returns ``(record, link_seq, header)`` when a frame completes a record,
    ``None`` while a transfer is incomplete, and raises :class:`MalformedFrame` for a bad
    frame (unknown layout, wrong length, CRC, a continuation no transfer waits for) or
    :class:`RejectedFrame` for a refused one (with a verifier: unauthenticated, stale,
    replayed, forged).  A broken stream is counted once: frames no transfer waits for are
    then dropped quietly until its next frame 0.

    Transfers that never complete (older than ``timeout_s``, pushed out by newer ones, or
    finished with a bad CRC beside a genuine transfer that completed on the same frame)
    are added to :attr:`incomplete` (the link counts them as malformed; read with
    :meth:`take_incomplete`); such a transfer refused by the verifier is added to
    :attr:`refused` instead.  At most ``per_stream`` transfers of one stream and
    ``max_partials`` in all are held, so a flood of first frames cannot grow memory; when
    a stream is full the least advanced transfer goes first, so a genuine transfer that
    took its next frame outlives forged first frames.
    """

    def __init__(self, timeout_s: float = CAN_REASSEMBLY_TIMEOUT_S, contract: Contract = CONTRACT_V1,
                 max_partials: int = 1024, *, per_stream: int = CAN_TRANSFERS_PER_STREAM,
                 verifier: "CanVerifier | None" = None) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0; got {timeout_s!r}")
        if per_stream < 1 or max_partials < 1:
            raise ValueError(f"per_stream and max_partials must be >= 1; got {per_stream!r}, {max_partials!r}")
        self.timeout_s = timeout_s
        self.contract = contract
        self.max_partials = max_partials
        self.per_stream = per_stream
        self.verifier = verifier
        self.incomplete = 0
        self.refused = 0
        # serial -> transfer, in start order (== age order), so expiry pops from the front
        self._partials: OrderedDict[int, _Partial] = OrderedDict()
        self._streams: dict[_TransferKey, list[int]] = {}  # serials of each stream, oldest first
        self._broken: OrderedDict[_TransferKey, float] = OrderedDict()
        self._serial = 0

    @property
    def authenticated(self) -> bool:
        """Whether this reassembler reads authenticated transfers (it has a verifier)."""
        return self.verifier is not None

    def take_incomplete(self) -> int:
        n, self.incomplete = self.incomplete, 0
        return n

    def take_refused(self) -> int:
        n, self.refused = self.refused, 0
        return n

    @property
    def pending(self) -> int:
        """Transfers started and not yet complete."""
        return len(self._partials)

    def expire(self, now_s: float) -> None:
        limit = now_s - self.timeout_s
        while self._partials:
            serial, partial = next(iter(self._partials.items()))
            if partial.started_s >= limit:
                break
            self._drop(serial, count=True)
        while self._broken:
            key, since = next(iter(self._broken.items()))
            if since >= limit:
                break
            del self._broken[key]

    # ---- bookkeeping ---------------------------------------------------------------------------
    def _drop(self, serial: int, *, count: bool) -> _Partial:
        partial = self._partials.pop(serial)
        serials = self._streams[partial.key]
        serials.remove(serial)
        if not serials:
            del self._streams[partial.key]
        if count and not partial.counted:
            self.incomplete += 1
        return partial

    def _mark_broken(self, key: _TransferKey, now_s: float) -> None:
        """Count the stream's damage once: its waiting transfers will not be counted again."""
        self._broken.pop(key, None)
        self._broken[key] = now_s
        while len(self._broken) > self.max_partials:
            self._broken.popitem(last=False)
        for serial in self._streams.get(key, ()):
            self._partials[serial].counted = True

    def _start(self, key: _TransferKey, header: CanHeader, need: int, data: bytes, now_s: float) -> None:
        serials = self._streams.get(key, [])
        if len(serials) >= self.per_stream:
            # min() keeps the first of equals: the oldest of the least advanced transfers
            self._drop(min(serials, key=lambda s: self._partials[s].next_index), count=True)
        self._serial += 1
        self._partials[self._serial] = _Partial(key, header, now_s, need, bytearray(data))
        self._streams.setdefault(key, []).append(self._serial)
        while len(self._partials) > self.max_partials:
            self._drop(next(iter(self._partials)), count=True)  # oldest first

    # ---- frames ----------------------------------------------------------------------------------
    def push(self, can_id: int, data: bytes, now_s: float) -> Reassembled | None:
        self.expire(now_s)
        header = CanHeader.from_id(can_id)
        data = bytes(data)
        if header.authenticated != self.authenticated:
            return self._other_mode(header)
        need = codec.wire_body_length(header.msg_type, header.authenticated)
        if header.index == 0:
            return self._first(header, need, data, now_s)
        return self._continuation(header, need, data, now_s)

    def _other_mode(self, header: CanHeader) -> None:
        """A frame of the mode this reassembler does not read: refused once, at its first frame."""
        if header.index:
            return None
        name = f"{header.msg_type.name} from robot {header.source}"
        if header.authenticated:
            raise MalformedFrame(f"{name}: an authenticated frame, and this receiver has no CAN key to read it")
        raise RejectedFrame(f"{name}: unauthenticated; this link accepts authenticated frames only")

    def _first(self, header: CanHeader, need: int, data: bytes, now_s: float) -> Reassembled | None:
        key = header.transfer_key
        self._broken.pop(key, None)
        n = len(data)
        if n == need or (need > CLASSIC_PAYLOAD_BYTES and n == codec.fd_frame_length(need)):
            # whole body in one frame (classic short record, or CAN FD); FD padding is ignored
            return self._finish(header, data[:need])
        if need > CLASSIC_PAYLOAD_BYTES and n == CLASSIC_PAYLOAD_BYTES:
            self._start(key, header, need, data, now_s)
            return None
        self._mark_broken(key, now_s)
        raise MalformedFrame(
            f"{header.msg_type.name} from robot {header.source}: first frame of {n} bytes; a {need}-byte record "
            f"needs {min(need, CLASSIC_PAYLOAD_BYTES)} (classic) or {codec.fd_frame_length(need)} (FD)"
        )

    def _continuation(self, header: CanHeader, need: int, data: bytes, now_s: float) -> Reassembled | None:
        key, k = header.transfer_key, header.index
        name = f"{header.msg_type.name} from robot {header.source}"
        serials = self._streams.get(key, [])
        waiting = [s for s in serials if self._partials[s].next_index == k]
        expected = min(CLASSIC_PAYLOAD_BYTES, need - CLASSIC_PAYLOAD_BYTES * k)
        if waiting and len(data) == expected:
            done = []
            for serial in waiting:
                partial = self._partials[serial]
                partial.chunks += data
                partial.next_index += 1
                if len(partial.chunks) >= need:
                    done.append(serial)
            return self._complete(done) if done else None
        if key in self._broken:
            return None  # this stream's damage is already counted
        self._mark_broken(key, now_s)
        if not serials:
            raise MalformedFrame(f"{name}: frame {k} without frame 0")
        if not waiting:
            indices = " or ".join(str(i) for i in sorted({self._partials[s].next_index for s in serials}))
            raise MalformedFrame(f"{name}: frame {k} out of order; expected {indices}")
        raise MalformedFrame(f"{name}: frame {k} has {len(data)} bytes; expected {expected}")

    def _complete(self, serials: list[int]) -> Reassembled | None:
        """Finish the transfers that completed on one frame: the first genuine one wins, the rest are counted."""
        result: Reassembled | None = None
        failures: list[MalformedFrame | RejectedFrame] = []
        for serial in serials:
            partial = self._drop(serial, count=False)
            try:
                record = self._finish(partial.header, bytes(partial.chunks))
            except (MalformedFrame, RejectedFrame) as exc:
                if not partial.counted:
                    failures.append(exc)
                continue
            if result is None:
                result = record
            else:
                self.incomplete += 1  # a second valid record on the same frame: only a forger's CRC does that
        if result is None and failures:
            first, rest = failures[0], failures[1:]
            self._count(rest)
            raise first
        self._count(failures)
        return result

    def _count(self, failures: list[MalformedFrame | RejectedFrame]) -> None:
        for exc in failures:
            if isinstance(exc, RejectedFrame):
                self.refused += 1
            else:
                self.incomplete += 1

    def _finish(self, header: CanHeader, body: bytes) -> Reassembled:
        if not header.authenticated:
            return (*codec.decode_body(header, body, self.contract), header)
        assert self.verifier is not None
        payload = self.verifier.open(header, codec.check_crc(header, body))
        return (*codec.decode_payload(header, payload, self.contract), header)


# ---- loss detection ---------------------------------------------------------------------------
@dataclass
class _Stream:
    last: int
    recent: OrderedDict[int, Record]  # link sequence -> the record accepted under it, newest last


class SequenceTracker:
    """Counts lost records from gaps in the 8-bit link sequence of each (type, source) stream.

    ``observe`` returns how many records were lost before this one (the first record of a
    stream counts nothing).  Step 1 is in order; a step of k in 2..128 means k - 1 lost.
    A number up to ``stale_window`` behind the newest, or the newest again, moves nothing
    (a late frame, or a second sender on the stream); a jump further back is the sender
    restarting and resynchronises.  Gaps of 128 or more cannot be told from a restart.

    ``refuse_repeats`` (unauthenticated links): a record *identical* to the one accepted
    under the same number among the last ``stale_window`` is a duplicate or a replay:
    :class:`RejectedFrame`.  Only repeats are refused, so a forged record that takes the
    genuine sender's next number does not turn the genuine record into a "duplicate".
    Authenticated links pass False: freshness already refused every replay, and the
    sequence only counts losses.
    """

    def __init__(self, stale_window: int = 16, *, refuse_repeats: bool = True) -> None:
        self.stale_window = stale_window
        self.refuse_repeats = refuse_repeats
        self._streams: dict[tuple[int, int], _Stream] = {}

    def observe(self, msg_type: int, source: int, link_seq: int, record: Record) -> int:
        key = (int(msg_type), source)
        stream = self._streams.get(key)
        if stream is None:
            self._streams[key] = _Stream(link_seq, OrderedDict([(link_seq, record)]))
            return 0
        step = (link_seq - stream.last) % LINK_SEQ_MODULUS
        if self.refuse_repeats and stream.recent.get(link_seq) == record:
            name = MsgType(msg_type).name
            if step == 0:
                raise RejectedFrame(f"{name} from robot {source}: duplicate link sequence {link_seq}")
            raise RejectedFrame(
                f"{name} from robot {source}: link sequence {link_seq} is behind {stream.last} and repeats a "
                "record already accepted (late or replayed)"
            )
        lost = 0
        if 1 <= step <= LINK_SEQ_MODULUS // 2:
            lost, stream.last = step - 1, link_seq
        elif step != 0 and step < LINK_SEQ_MODULUS - self.stale_window:
            stream.last = link_seq  # far behind: the sender restarted
        stream.recent.pop(link_seq, None)
        stream.recent[link_seq] = record
        while len(stream.recent) > self.stale_window:
            stream.recent.popitem(last=False)
        return lost

    def reset(self) -> None:
        self._streams.clear()
