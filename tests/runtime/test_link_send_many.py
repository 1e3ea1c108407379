"""``Link.send_many`` on every transport of the contract suite: what one ``send`` per record gives."""

from __future__ import annotations

from tests.runtime import test_link_contract as contract
from tests.runtime.link_pairs import LinkPair
from tests.runtime.test_link_contract import RECV_TIMEOUT_S, assert_same, sensor_frame

pair = contract.pair  # the contract suite's fixture: every transport's pairs


def test_send_many_delivers_every_record_in_order_and_counts_each(pair: LinkPair) -> None:
    records = [sensor_frame(seq) for seq in range(5)]
    pair.firmware.send_many(records)
    for record in records:
        assert_same(pair.runtime.recv(RECV_TIMEOUT_S), pair.firmware.quantise(record))
    assert pair.firmware.stats.sent == len(records)
    assert pair.runtime.stats.dropped == 0


def test_send_many_of_nothing_sends_nothing(pair: LinkPair) -> None:
    pair.firmware.send_many([])
    assert pair.firmware.stats.sent == 0
    assert pair.runtime.recv(0.2) is None
