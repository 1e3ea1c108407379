"""The bridge's ground-station feed and the options around it (--gcs, --origin, --listen), in one process.

The 7-robot end-to-end run with stock pymavlink and MAVProxy is hil_tests/test_ground_station.py.
"""

from __future__ import annotations

import math
import time
from types import SimpleNamespace

import numpy as np
import pytest
from pymavlink import mavutil

from runtime.errors import ConfigError
from runtime.links.mavlink_geo import GeoOrigin, parse_origin
from runtime.links.locality import is_local_address
from sim_bridge.sil.cli import sil_main, sim_main
from sim_bridge.sil.config import link_plan
from sim_bridge.sil.views.ground_station import GroundStationFeed, check_gcs_address
from tests.support.network import free_udp_port

ORIGIN = GeoOrigin(47.397742, 8.545594)


def snapshot(poses, time_s: float, statuses=("OK", "OK", "OK"), alive=(True, True, True)):
    return SimpleNamespace(poses=np.array(poses, dtype=np.float64), time_s=time_s, statuses=tuple(statuses),
                           alive=np.array(alive))


def listen(port: int):
    return mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)


def collect(gcs, until, timeout_s: float = 5.0) -> list:
    out = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = gcs.recv_match(blocking=True, timeout=0.2)
        if msg is not None:
            out.append(msg)
            if until(out):
                break
    return out


# ---- the map projection ----------------------------------------------------------------------
def test_the_world_frame_is_north_west_up_around_the_origin():
    lat, lon = ORIGIN.lat_lon_deg(0.0, 0.0)
    assert (lat, lon) == (ORIGIN.lat_deg, ORIGIN.lon_deg)
    north, _ = ORIGIN.lat_lon_deg(111.32, 0.0)  # world +x is north: ~1e-3 degree of latitude per 111 m
    assert north - ORIGIN.lat_deg == pytest.approx(math.degrees(111.32 / 6378137.0))
    _, west = ORIGIN.lat_lon_deg(0.0, 10.0)  # world +y is west
    assert west < ORIGIN.lon_deg
    msg = ORIGIN.global_position_int(1.2, (1.0, -2.0, math.pi / 2), velocity_mps=(0.04, 0.0))
    assert msg.hdg == 27000, "yaw +90 deg (counter-clockwise, facing west) is heading 270"
    assert (msg.vx, msg.vy, msg.time_boot_ms) == (4, 0, 1200)
    assert msg.lon > ORIGIN.lon_deg * 1e7, "world y = -2 m is east of the origin"


@pytest.mark.parametrize("text, needle", [
    ("91,8", "latitude must be a number in -90..90"), ("-90.5,0", "latitude"), ("47,181", "longitude must be"),
    ("47,-180.01", "longitude"), ("47", "LAT,LON"), ("a,b", "two numbers"), ("nan,1", "latitude"),
])
def test_a_bad_origin_is_one_line(text, needle):
    with pytest.raises(ConfigError, match=needle):
        parse_origin(text)
    assert parse_origin(" -90 , 180 ") == GeoOrigin(-90.0, 180.0)


# ---- the feed --------------------------------------------------------------------------------
def test_the_feed_shows_every_robot_as_a_guided_rover_with_a_position_then_its_end():
    port = free_udp_port()
    gcs = listen(port)
    feed = GroundStationFeed(f"mavlink:udpout:127.0.0.1:{port}", 3, ORIGIN)
    try:
        booting = collect(gcs, lambda ms: len({m.get_srcSystem() for m in ms if m.get_type() == "HEARTBEAT"}) == 3)
        assert {m.system_status for m in booting if m.get_type() == "HEARTBEAT"} == {mavutil.mavlink.MAV_STATE_BOOT}
        feed.observe(snapshot([(0.0, 0.0, 0.0), (1.0, 0.0, 0.5), (0.0, 1.0, -0.5)], 0.0,
                              statuses=("OK", "STOPPED_BY_TIMEOUT", "OK"), alive=(True, True, False)))
        got = collect(gcs, lambda ms: {m.get_srcSystem() for m in ms if m.get_type() == "GLOBAL_POSITION_INT"} == {1, 2, 3}
                      and {m.get_srcSystem() for m in ms if m.get_type() == "HEARTBEAT"} == {1, 2, 3})
        positions = {m.get_srcSystem(): m for m in got if m.get_type() == "GLOBAL_POSITION_INT"}
        assert positions[2].lat > positions[1].lat, "robot 2 stands 1 m north of robot 1"
        assert all(m.get_srcComponent() == 1 for m in got), "everything comes from each robot's firmware component"
        beats = {m.get_srcSystem(): m for m in got if m.get_type() == "HEARTBEAT"}
        assert beats[1].type == mavutil.mavlink.MAV_TYPE_GROUND_ROVER and beats[1].custom_mode == 15
        assert beats[1].base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED, "driving: armed"
        assert not beats[2].base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED, "held by its watchdog"
        assert beats[3].system_status == mavutil.mavlink.MAV_STATE_EMERGENCY, "failed by the fault model"
        assert {m.get_type() for m in got} >= {"LOCAL_POSITION_NED", "ATTITUDE"}
        feed.finish({"end_reason": "settled", "steps": 57})
        end = collect(gcs, lambda ms: sum(m.get_type() == "STATUSTEXT" for m in ms) == 3)
        assert {m.text for m in end if m.get_type() == "STATUSTEXT"} == {"episode over: settled after 57 ticks"}
        assert {m.system_status for m in end if m.get_type() == "HEARTBEAT"} == {mavutil.mavlink.MAV_STATE_POWEROFF}
    finally:
        feed.close()
        feed.close()
        gcs.close()


def test_a_feed_needs_an_address_it_can_send_to_first():
    assert check_gcs_address("mavlink:tcpin:0.0.0.0:5760") == "mavlink:tcpin:0.0.0.0:5760"
    for bad in ("mavlink:udpin:0.0.0.0:14550", "can:virtual:x", "udp:127.0.0.1:14550"):
        with pytest.raises(ConfigError, match="mavlink:udpout"):
            check_gcs_address(bad)


# ---- --listen --------------------------------------------------------------------------------
def test_listen_moves_the_bridge_links_and_a_wildcard_is_reached_on_loopback():
    plan = link_plan("mavlink", 14600, 2, "0.0.0.0")
    assert (plan.bridge_address(2), plan.runtime_address(2)) == ("mavlink:udpin:0.0.0.0:14602",
                                                                 "mavlink:udpout:127.0.0.1:14602")
    assert not is_local_address(plan.bridge_address(2)), "every interface: other machines reach it"
    assert link_plan("mavlink", 14600, 2).bridge_address(1) == "mavlink:udpin:127.0.0.1:14601"
    with pytest.raises(ConfigError, match="no such address"):
        link_plan("mavlink", 14600, 2, "192.0.2.1")  # TEST-NET-1: no machine has it
    with pytest.raises(ConfigError, match="applies to --link mavlink"):
        link_plan("can", None, 2, "0.0.0.0")


# ---- the command lines -----------------------------------------------------------------------
@pytest.mark.parametrize("argv, needle", [
    (["--gcs", "mavlink:udpout:127.0.0.1:14550", "--origin", "91,8"], "latitude must be a number in -90..90"),
    (["--gcs", "mavlink:udpout:127.0.0.1:14550", "--origin", "47,-181"], "longitude must be a number in -180..180"),
    (["--origin", "47,8"], "needs --gcs"),
    (["--gcs", "mavlink:udpin:0.0.0.0:14550"], "a ground-station feed"),
    (["--listen", "192.0.2.1"], "this machine has no such address"),
    (["--listen", "0.0.0.0"], "reachable from other machines and would be unsigned"),
])
@pytest.mark.parametrize("main, prog, required", [(sim_main, "swarm-sim", ["--task", "dispersion", "--robots", "7"]),
                                                  (sil_main, "swarm-sil", [])])
def test_bad_ground_station_and_listen_options_are_one_line_and_exit_2(main, prog, required, argv, needle, capsys):
    assert main([*required, *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"{prog}: error: ") and needle in err, err
