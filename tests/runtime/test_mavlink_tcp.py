"""MAVLink over TCP (``mavlink:tcp:`` client, ``mavlink:tcpin:`` server): reconnects, several clients, stock pymavlink.

The link contract suite runs the ``mavlink-tcp`` pairs (tests/runtime/link_pairs_mavlink.py);
these are the behaviours only a stream transport has.
"""

from __future__ import annotations

import time

import pytest
from pymavlink import mavutil

from runtime.links import LinkError, open_link
from runtime.messages import Heartbeat, RobotStatus, Role, WheelCommand
from tests.support.network import free_tcp_port

ROBOT = 3


def recv_until(link, want, timeout_s: float = 5.0):
    """Receive until a record satisfying ``want`` arrives (the other side may still be (re)connecting)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        record = link.recv(0.1)
        if record is not None and want(record):
            return record
    return None


def send_until_received(sender, receiver, record, timeout_s: float = 5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        sender.send(record)
        got = receiver.recv(0.1)
        if got is not None:
            return got
    return None


def test_a_refused_address_is_one_line_at_open():
    port = free_tcp_port()
    with pytest.raises(LinkError, match=f"cannot connect to 127.0.0.1:{port}"):
        open_link(f"mavlink:tcp:127.0.0.1:{port}", robot_id=ROBOT, role="runtime")
    with open_link(f"mavlink:tcpin:127.0.0.1:{port}", robot_id=ROBOT, role="firmware"):
        with pytest.raises(LinkError, match="already in use"):
            open_link(f"mavlink:tcpin:127.0.0.1:{port}", robot_id=ROBOT, role="firmware")


def test_the_client_reconnects_when_the_server_restarts():
    port = free_tcp_port()
    server = open_link(f"mavlink:tcpin:127.0.0.1:{port}", robot_id=ROBOT, role="firmware")
    client = open_link(f"mavlink:tcp:127.0.0.1:{port}", robot_id=ROBOT, role="runtime")
    try:
        hb = Heartbeat(ROBOT, 1, Role.FIRMWARE)
        assert send_until_received(server, client, hb) == hb
        server.close()  # the autopilot restarts
        assert client.recv(0.3) is None
        client.send(WheelCommand(ROBOT, 1, 0.0, 0.0))  # while it is away: dropped and counted, never raised
        server = open_link(f"mavlink:tcpin:127.0.0.1:{port}", robot_id=ROBOT, role="firmware")
        back = Heartbeat(ROBOT, 2, Role.FIRMWARE, RobotStatus.BOOTING)
        got = None
        deadline = time.monotonic() + 5.0
        while got is None and time.monotonic() < deadline:
            client.recv(0.05)  # receiving is where a lost client reconnects
            server.send(back)
            got = recv_until(client, lambda r: r == back, 0.2)
        assert got == back, "the client never reconnected"
        cmd = WheelCommand(ROBOT, 2, 0.04, 0.0, 1)
        client.send(cmd)
        assert recv_until(server, lambda r: isinstance(r, WheelCommand)) == client.quantise(cmd)
        assert client.stats.dropped >= 1
    finally:
        client.close()
        server.close()


def test_a_server_serves_every_client_and_hears_them_all():
    port = free_tcp_port()
    with open_link(f"mavlink:tcpin:127.0.0.1:{port}", role="bridge") as server, \
            open_link(f"mavlink:tcp:127.0.0.1:{port}", robot_id=3, role="runtime") as a, \
            open_link(f"mavlink:tcp:127.0.0.1:{port}", robot_id=4, role="runtime") as b:
        hb = Heartbeat(3, 7, Role.BRIDGE)
        server.send(hb)  # accepts both waiting clients, then writes to each
        assert recv_until(a, lambda r: r == hb) == hb
        assert recv_until(b, lambda r: r == hb) == hb
        a.send(WheelCommand(3, 7, 0.04, 0.0, 1))
        b.send(WheelCommand(4, 7, -0.04, 0.0, 2))
        got = {recv_until(server, lambda r: isinstance(r, WheelCommand)).robot_id for _ in range(2)}
        assert got == {3, 4}, "each connection is framed on its own: no frame of one spoils the other's"


def test_stock_pymavlink_talks_to_both_ends():
    """mavutil's tcp client reads a swarm tcpin server; a swarm tcp client reads mavutil's tcpin server."""
    port = free_tcp_port()
    with open_link(f"mavlink:tcpin:127.0.0.1:{port}", robot_id=ROBOT, role="firmware") as firmware:
        gcs = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255)
        try:
            msg = None
            deadline = time.monotonic() + 5.0
            while msg is None and time.monotonic() < deadline:
                firmware.send(Heartbeat(ROBOT, 0, Role.FIRMWARE))
                msg = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            assert msg is not None and msg.get_srcSystem() == ROBOT and msg.type == mavutil.mavlink.MAV_TYPE_GROUND_ROVER
            assert gcs.flightmode == "GUIDED"
        finally:
            gcs.close()
    port = free_tcp_port()
    server = mavutil.mavlink_connection(f"tcpin:127.0.0.1:{port}", source_system=ROBOT, source_component=1)
    try:
        with open_link(f"mavlink:tcp:127.0.0.1:{port}", robot_id=ROBOT, role="runtime") as runtime:
            got = None
            deadline = time.monotonic() + 5.0
            while got is None and time.monotonic() < deadline:
                server.recv_msg()  # accepts the client
                server.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GROUND_ROVER, mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                          mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15, mavutil.mavlink.MAV_STATE_ACTIVE)
                got = runtime.recv(0.2)
            assert got == Heartbeat(ROBOT, 0, Role.FIRMWARE), "an autopilot's heartbeat: firmware, no counter"
    finally:
        server.close()


def test_a_tcp_address_is_local_on_loopback_only():
    from runtime.links.locality import is_local_address

    assert is_local_address("mavlink:tcp:127.0.0.1:5760") and is_local_address("mavlink:tcpin:[::1]:5760")
    assert not is_local_address("mavlink:tcpin:0.0.0.0:5760") and not is_local_address("mavlink:tcp:192.168.1.7:5760")
