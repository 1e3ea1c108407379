"""The same robot id started twice: what a robot's firmware does about it (docs/protocol.md section 8b).

Observed from the links, so it runs against the twin, the C firmware and real robots: signed,
the firmware answers a duplicate heartbeat with the other instance's, and one of the two
runtimes stops its robot and exits 3 with one line while the other goes on; unsigned it only
reports (on the twin: the bridge's summary counts the duplicate).
"""

from __future__ import annotations

import signal
import sys
import time

import pytest

from runtime.cli_args import EXIT_DUPLICATE_ID
from tests.support.rig import firmware

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("signed", [True, False], ids=["signed", "unsigned"])
def test_the_same_robot_id_twice_one_runtime_stops_and_exits_3_the_bridge_reports_it(rig, processes, used, tmp_path,
                                                                                       varied_model, signed):
    """Signed: the bridge answers a duplicate with the other instance's heartbeat and one runtime exits 3.
    Unsigned: the bridge only reports it (anyone could forge "the other instance" and stop a robot's runtime)."""
    if rig.hardware and signed != (rig.signing_key_file is not None):
        pytest.skip(f"the robots' links are {'signed' if rig.signing_key_file else 'unsigned'}; this case needs "
                    f"{'signed' if signed else 'unsigned'} ones")
    with firmware(rig, processes, used, tmp_path, steps=150, signing=signed) as fw:
        argv = [sys.executable, "-m", "runtime.cli", "--robot-id", "1", "--model", str(varied_model),
                "--firmware-link", fw.addresses[1], "-q"]
        if fw.signing_key_file is not None:
            argv += ["--signing-key", str(fw.signing_key_file)]
        first = processes.start(argv, "first")
        time.sleep(3.0)  # the first one is up and heard
        second = processes.start(argv, "second")
        end = time.monotonic() + (30.0 if signed else 8.0)
        while first.poll() is None and second.poll() is None and time.monotonic() < end:
            time.sleep(0.1)
        exited, survivor = (first, second) if first.poll() is not None else (second, first)
        name = "first" if exited is first else "second"
        code = exited.wait(5.0) if exited.poll() is not None else None
        time.sleep(1.0)
        survivor_alive = survivor.poll() is None
        for proc in (first, second):
            if proc.poll() is None:
                processes.stop(proc, signal.SIGTERM)
    if not rig.hardware:  # what the firmware counted: the bridge's summary (a robot's firmware keeps its own)
        robot = fw.summary()["robots"][0]
        assert robot["duplicate_heartbeats"] >= 1 and len(robot["duplicate_instances"]) == 2
    if not signed:
        assert code is None and survivor_alive, "an unsigned duplicate report must not make a runtime exit"
        return
    assert code == EXIT_DUPLICATE_ID, processes.output(name)
    errors = [line for line in processes.output(name).splitlines() if line.startswith("swarm-runtime: error:")]
    assert len(errors) == 1 and "robot id 1 is used by another runtime" in errors[0]
    assert survivor_alive, "only one of the two stops"
