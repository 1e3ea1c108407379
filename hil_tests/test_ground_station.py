"""A ground station sees the SIL swarm as vehicles on its map (docs/protocol_mavlink.md, sections 2, 5.1, 11).

A 7-robot ``swarm-sil`` (real processes, real sockets) with ``--gcs`` (its bridge's ground-station
feed, ArduPilot SITL's extra "out" convention) and ``--origin``; the ground station is stock
pymavlink ``mavutil`` -- what MAVProxy is built on -- and, when it is installed, MAVProxy itself,
headless.  They must list seven distinct vehicles (HEARTBEAT ``MAV_TYPE_GROUND_ROVER`` from
component 1 of systems 1..7, mode GUIDED), each with a position on the map next to the origin,
and hear the episode end (POWEROFF, STATUSTEXT).  swarm-sil must end cleanly: its runtimes
leave on the bridge's episode-over heartbeat, which is no crash.
"""

from __future__ import annotations

import math
import re
import shutil
import sys
import time

import pytest
from pymavlink import mavutil

from sim_bridge.sil.launcher import free_port_base
from tests.support.network import free_udp_port

pytestmark = pytest.mark.twin

SIL = [sys.executable, "-c", "from sim_bridge.sil.cli import sil_main; raise SystemExit(sil_main())"]
N_ROBOTS = 7
ORIGIN = (47.397742, 8.545594)  # PX4 SITL's default home (Zurich); any point works
#: how long the whole swarm (seven runtime processes on a loaded machine) may take to appear
APPEAR_WITHIN_S = 120.0


def start_swarm(processes, used, model, gcs_port: int, steps: int, name: str = "sil"):
    base = free_port_base(N_ROBOTS)
    used.ports += [base + k for k in range(1, N_ROBOTS + 1)]
    argv = [*SIL, "--robots", str(N_ROBOTS), "--model", str(model), "--port-base", str(base), "--steps", str(steps),
            "--no-settle-stop", "--gcs", f"mavlink:udpout:127.0.0.1:{gcs_port}",
            "--origin", f"{ORIGIN[0]},{ORIGIN[1]}"]
    return processes.start(argv, name)


def metres_from_origin(lat: float, lon: float) -> float:
    north = math.radians(lat - ORIGIN[0]) * 6378137.0
    east = math.radians(lon - ORIGIN[1]) * 6378137.0 * math.cos(math.radians(ORIGIN[0]))
    return math.hypot(north, east)


def test_a_pymavlink_ground_station_sees_seven_vehicles_with_positions(processes, used, varied_model, tmp_path):
    gcs_port = free_udp_port()
    used.ports.append(gcs_port)
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255)  # a GCS listens on 14550-style
    try:
        sil = start_swarm(processes, used, varied_model, gcs_port, steps=60)
        vehicles: dict[int, object] = {}
        positions: dict[int, object] = {}
        ended: dict[int, str] = {}
        powered_off: set[int] = set()
        deadline = time.monotonic() + APPEAR_WITHIN_S
        while time.monotonic() < deadline and (len(ended) < N_ROBOTS or len(powered_off) < N_ROBOTS):
            msg = gcs.recv_match(blocking=True, timeout=0.5)
            if msg is None:
                if sil.poll() is not None and len(ended) == N_ROBOTS:
                    break
                continue
            kind, system = msg.get_type(), msg.get_srcSystem()
            if kind == "HEARTBEAT" and gcs.probably_vehicle_heartbeat(msg):
                vehicles[system] = msg
                if msg.system_status == mavutil.mavlink.MAV_STATE_POWEROFF:
                    powered_off.add(system)
            elif kind == "GLOBAL_POSITION_INT":
                positions[system] = msg
            elif kind == "STATUSTEXT":
                ended[system] = msg.text
        assert sil.wait(60) == 0, f"swarm-sil failed: {processes.output('sil')[-3000:]}"
    finally:
        gcs.close()
    assert sorted(vehicles) == list(range(1, N_ROBOTS + 1)), f"vehicles seen: {sorted(vehicles)}"
    for system, hb in vehicles.items():
        assert hb.get_srcComponent() == mavutil.mavlink.MAV_COMP_ID_AUTOPILOT1
        assert (hb.type, hb.autopilot) == (mavutil.mavlink.MAV_TYPE_GROUND_ROVER, mavutil.mavlink.MAV_AUTOPILOT_GENERIC)
        assert gcs.sysid_state[system].flightmode == "GUIDED", "one fixed mode, never a counter"
    assert sorted(positions) == list(range(1, N_ROBOTS + 1)), f"positions of: {sorted(positions)}"
    spots = set()
    for system, pos in positions.items():
        lat, lon = pos.lat / 1e7, pos.lon / 1e7
        assert metres_from_origin(lat, lon) < 50.0, f"robot {system} is {metres_from_origin(lat, lon):.0f} m away"
        assert 0 <= pos.hdg < 36000
        spots.add((pos.lat, pos.lon))
    assert len(spots) == N_ROBOTS, "every robot stands somewhere else"
    assert powered_off == set(range(1, N_ROBOTS + 1)), "the episode's end: every vehicle powers off"
    assert all(text.startswith("episode over: step_limit after 60 ticks") for text in ended.values()), ended


@pytest.mark.skipif(shutil.which("mavproxy.py") is None, reason="MAVProxy is not installed (pip install MAVProxy)")
def test_mavproxy_headless_detects_seven_vehicles_in_guided(processes, used, varied_model, tmp_path):
    gcs_port = free_udp_port()
    used.ports.append(gcs_port)
    state = tmp_path / "mavproxy"
    state.mkdir()
    mavproxy = processes.start([shutil.which("mavproxy.py"), f"--master=udpin:127.0.0.1:{gcs_port}", "--daemon",
                                "--non-interactive", "--nowait", f"--state-basedir={state}"], "mavproxy")
    time.sleep(2.0)  # listening before the feed starts
    sil = start_swarm(processes, used, varied_model, gcs_port, steps=30)
    assert sil.wait(APPEAR_WITHIN_S) == 0, f"swarm-sil failed: {processes.output('sil')[-3000:]}"
    text = ""
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and "episode over" not in text:
        time.sleep(0.2)
        text = processes.output("mavproxy")
    processes.stop(mavproxy)
    detected = {int(m) for m in re.findall(r"Detected vehicle (\d+):1 on link", text)}
    assert detected == set(range(1, N_ROBOTS + 1)), f"MAVProxy said:\n{text[-3000:]}"
    assert "Mode GUIDED" in text and "episode over: step_limit after 30 ticks" in text, text[-3000:]
