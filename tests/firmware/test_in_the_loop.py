"""Firmware in the loop: the C firmware drives the twin's robots for real ``swarm-runtime`` processes.

* the physics port: the Python end's layout, and the watchdog's fraction of a tick as the
  emulated firmware applies it (:class:`sim_bridge.sil.fitl.side.ExternalFirmware`);
* ``swarm-sil --firmware c``: the bridge keeps the physics (and on MAVLink the radio, through
  the physics port), one C firmware process per robot talks to its runtime over MAVLink
  (signed) and CAN; every tick every robot is driven and the swarm disperses;
* the views work with the C firmware as with the emulated one: the live view serves the run, a
  ground station lists every robot, the MCAP file records it (a cut link included), ``--record``
  records each robot's link.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import json
import socket
import threading
import time
import urllib.request

from runtime.messages import RobotStatus
from runtime.messages import SensorFrame, WheelCommand
from runtime.recording_reader import read_recording
from sim_bridge.sil.fitl.side import ExternalFirmware
from sim_bridge.sil.launcher import SilConfig, free_port_base, run_sil
from sim_bridge.sil.report import format_report
from sim_bridge.sil.fitl.physics_port import SENSE_ALIVE, Sense, Wheels, decode, encode_sense, encode_wheels
from tests.support.keys import write_key_file

TAU = 0.2


def test_physics_port_messages_round_trip():
    sense = Sense(3, 17, 3400, (1.0, -2.5, 0.75), SENSE_ALIVE, (0.125, math.inf, 0.5, 0.0, 0.25, 0.375, 0.0625, 2.0))
    assert decode(encode_sense(sense)) == (3, 3, sense)  # float32 values: exact
    wheels = Wheels(3, 0.015625, 0.0625, 0, 3, 17, 42, flags=1)
    kind, robot, back = decode(encode_wheels(wheels))
    assert (kind, robot, back) == (2, 3, wheels)
    with pytest.raises(ValueError):
        decode(b"SWPP\x01\x02\x03\x00" + b"\x00" * 5)


def test_a_watchdog_stop_inside_a_tick_drives_only_the_part_of_it_before_the_stop():
    fw = ExternalFirmware(1, 0.053)
    fw.take(Wheels(1, 0.04, 0.04, int(RobotStatus.OK), 1, 5, 3), 10.0)
    command, f = fw.wheel_input(10.0, TAU)
    assert f == 1.0 and command.linear_mps == pytest.approx(0.04) and command.action == 1
    fw.take(Wheels(1, 0.0, 0.0, int(RobotStatus.STOPPED_BY_TIMEOUT), -1, 5, 3), 10.25)  # 0.05 s into the tick at 10.2
    command, f = fw.wheel_input(10.2, TAU)
    assert f == pytest.approx(0.25) and command.linear_mps == pytest.approx(0.04)
    assert fw.wheel_input(10.4, TAU) == (None, 0.0) and fw.timeouts == 1
    fresh = ExternalFirmware(2, 0.053)
    fresh.take(Wheels(2, 0.0, 0.0, int(RobotStatus.OK), -1, 0, 0), 0.0)  # booted, no command applied yet
    assert fresh.wheel_input(0.0, TAU) == (None, 0.0) and fresh.missed == 1


def test_swarm_sim_with_external_firmware_refuses_record_in_one_line(tmp_path, capsys):
    from sim_bridge.sil.cli import sim_main

    code = sim_main(["--task", "dispersion", "--robots", "2", "--firmware", "external", "--physics-port",
                     str(free_port_base(1) + 1), "--record", str(tmp_path / "x.tlog"), "--json", str(tmp_path / "s.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--record with --firmware external" in err[0], err
    assert not (tmp_path / "s.json").exists()


@pytest.mark.slow
@pytest.mark.parametrize("link,signed", [("mavlink", True), ("can", False)], ids=["mavlink-signed", "can"])
def test_swarm_sil_with_the_c_firmware_drives_every_robot_every_tick(standin_program, used_ports, tmp_path, link,
                                                                       signed):
    n = 3
    base = free_port_base(n + 1) + 1  # base .. base + n free: the physics port is the base itself
    used_ports += [base + k for k in range(0, n + 1)]
    key = write_key_file(tmp_path / "swarm.key") if signed else None
    report = run_sil(SilConfig(task="dispersion", n_robots=n, link=link, steps=25, stop_when_settled=False, seed=0,
                               port_base=base, firmware="c", signing_key_file=key, work_dir=tmp_path / "logs",
                               keep_logs=True))
    s = report.summary
    assert report.ok, report.crashed
    assert s["firmware"] == "external" and s["steps"] == 25
    assert min(s["answered"]) == n, "every robot's C firmware drove it every tick"
    assert s["final_discrepancy_per_robot"] < s["initial_discrepancy_per_robot"]
    if link == "mavlink":  # the twin is the radio: the firmware handed over every state and sent on every relay
        assert s["radio"]["relayed"] >= n * (n - 1) * 20 and s["radio_refused"] == 0
    for robot in s["robots"]:
        counters = robot["firmware_counters"]
        assert counters["commands"] >= 25 and counters["frames_sent"] >= 25
        assert counters["malformed"] == 0 and counters["rejected"] == 0
    # a runtime in real time skips a frame that came late (counted; a loaded machine makes some): the twin
    # drove every robot every tick all the same (above); what no runtime may see is a bad frame
    assert all(r.ticks >= 15 and r.malformed == 0 and r.rejected == 0 for r in report.robots), report.robots


@pytest.mark.slow
def test_swarm_sil_with_the_c_firmware_serves_the_live_view_the_gcs_records_mcap_and_each_robots_link(
        standin_program, used_ports, tmp_path):
    """The views of the emulated rig, with the C firmware in the loop; robot 2's link is cut at tick 12."""
    pytest.importorskip("mcap")
    from pymavlink import mavutil

    from tests.sim_bridge.test_mcap import _read
    from tests.support.network import free_udp_port

    n, steps = 3, 25
    base = free_port_base(n + 1) + 1
    used_ports += [base + k for k in range(0, n + 1)]
    with socket.socket() as probe:  # a free TCP port for the live view
        probe.bind(("127.0.0.1", 0))
        view_port = probe.getsockname()[1]
    gcs_port = free_udp_port()
    used_ports.append(gcs_port)
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255)
    states: list[dict] = []
    heard: dict[int, set[str]] = {}
    done = threading.Event()

    def poll() -> None:  # the page's own request and a ground station, while the run goes on
        while not done.wait(0.1):
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{view_port}/state.json", timeout=2.0) as answer:
                    states.append(json.load(answer))
            except OSError:
                pass  # not serving yet, or already gone
            while (msg := gcs.recv_match(blocking=False)) is not None:
                heard.setdefault(msg.get_srcSystem(), set()).add(msg.get_type())

    poller = threading.Thread(target=poll)
    poller.start()
    mcap_path, tlog = tmp_path / "fitl.mcap", tmp_path / "fitl.tlog"
    try:
        report = run_sil(SilConfig(task="dispersion", n_robots=n, steps=steps, stop_when_settled=False, port_base=base,
                                   firmware="c", live_view=f"127.0.0.1:{view_port}", mcap=mcap_path, record=tlog,
                                   gcs=(f"mavlink:udpout:127.0.0.1:{gcs_port}",), cut_links=((2, 12),),
                                   work_dir=tmp_path / "logs", keep_logs=True))
        time.sleep(0.3)  # the feed's last datagrams
    finally:
        done.set()
        poller.join(5.0)
        gcs.close()
    s = report.summary
    assert report.ok, report.crashed
    assert s["firmware"] == "external" and s["steps"] == steps
    assert format_report(report).splitlines()[0].startswith("swarm-sil: dispersion, 3 robots, mavlink, real time, "
                                                            "external firmware, faults none")

    for robot_id in range(1, n + 1):  # the ground station lists every robot, positions and the episode's end
        assert {"HEARTBEAT", "LOCAL_POSITION_NED", "STATUSTEXT"} <= heard.get(robot_id, set()), heard
    served = [st for st in states if st.get("tick")]
    assert served and len(served[-1]["robots"]) == n, states[-3:]
    assert max(st["tick"] for st in served) >= steps // 2

    counts, _, messages, _ = _read(mcap_path)
    assert counts["/swarm/ground_truth"] == steps + 1 and counts["/swarm/commands"] == steps
    truth = [m for _, m in messages["/swarm/ground_truth"]]
    poses = np.array([[[r["x_m"], r["y_m"], r["yaw_rad"]] for r in m["robots"]] for m in truth])
    np.testing.assert_allclose(poses, np.asarray(s["trajectory"]))  # the twin's ground truth
    assert [r["link_up"] for r in truth[-1]["robots"]] == [True, False, True]  # a cut link is down, as emulated
    events = [(m["tick"], m["robot_id"], m["kind"]) for _, m in messages["/swarm/events"]]
    assert {(0, k, "joined") for k in range(1, n + 1)} <= set(events) and (12, 2, "link_cut") in events, events

    for robot_id in range(1, n + 1):  # each runtime recorded its robot's link
        records = [e.record for e in read_recording(tmp_path / f"fitl.robot{robot_id}.tlog").entries]
        frames = [r for r in records if isinstance(r, SensorFrame)]
        assert len(frames) >= 10 and all(r.robot_id == robot_id for r in frames)
        assert sum(isinstance(r, WheelCommand) for r in records) >= 10
