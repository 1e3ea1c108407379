"""Firmware in the loop: the C firmware drives the twin's robots for real ``swarm-runtime`` processes.

* the physics port: the Python end's layout, and the watchdog's fraction of a tick as the
  emulated firmware applies it (:class:`sim_bridge.sil.external_firmware.ExternalFirmware`);
* ``swarm-sil --firmware c``: the bridge keeps the physics (and on MAVLink the radio, through
  the physics port), one C firmware process per robot talks to its runtime over MAVLink
  (signed) and CAN; every tick every robot is driven and the swarm disperses.
"""

from __future__ import annotations

import math

import pytest

from runtime.messages import RobotStatus
from sim_bridge.sil.external_firmware import ExternalFirmware
from sim_bridge.sil.launcher import SilConfig, free_port_base, run_sil
from sim_bridge.sil.physics_port import SENSE_ALIVE, Sense, Wheels, decode, encode_sense, encode_wheels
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
