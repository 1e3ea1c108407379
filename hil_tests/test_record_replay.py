"""Record and replay on real processes: ``swarm-sil --record`` then ``swarm-replay``, MAVLink and CAN.

A lockstep SIL run of three robots records each robot's firmware link at the bridge
(``sil.robot1.tlog`` ...); replaying every recording with the policy that ran gives the
recorded commands, all of them; a different shipped policy gives other commands, and says
which.  The recordings are the standard tools' formats: pymavlink's ``mavlogdump`` (with the
one-liner of docs/record_replay.md) prints the swarm's own messages, python-can reads the
CAN log.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from runtime.policy import shipped_model_path
from runtime.recording import robot_recording_path
from runtime.replay_cli import main as replay
from sim_bridge.sil.launcher import SilConfig, free_port_base, run_sil

pytestmark = pytest.mark.twin

N_ROBOTS, STEPS = 3, 30
SUMMARY = re.compile(r"  robot (\d) \(lockstep, \d+ inputs\): (\d+) commands compared, (\d+) identical, (\d+) differ")


def _port_base(link: str, used) -> int:
    if link == "mavlink":
        base = free_port_base(N_ROBOTS)
        used.ports += [base + k for k in range(1, N_ROBOTS + 1)]
        return base
    return int(np.random.default_rng().integers(30000, 40000))  # multicast ports are shared: a random bus set


def _replay(path: Path, task: str, capsys) -> tuple[int, list[tuple[int, ...]], str]:
    capsys.readouterr()
    code = replay([str(path), "--model", str(shipped_model_path(task)), "--lockstep-timeout", "5"])
    out = capsys.readouterr().out
    return code, [tuple(int(g) for g in m.groups()) for m in SUMMARY.finditer(out)], out


@pytest.mark.slow
@pytest.mark.parametrize(("link", "suffix"), [("mavlink", ".tlog"), ("can", ".asc")])
def test_a_recorded_sil_run_replays_to_identical_commands_and_another_policy_differs(link, suffix, used, tmp_path,
                                                                                     capsys):
    record = tmp_path / f"sil{suffix}"
    config = SilConfig(task="dispersion", n_robots=N_ROBOTS, link=link, steps=STEPS, seed=3, lockstep=True,
                       stop_when_settled=False, port_base=_port_base(link, used), record=record)
    report = run_sil(config)
    assert report.ok, report.crashed
    differing = 0
    for robot_id in range(1, N_ROBOTS + 1):
        path = robot_recording_path(record, robot_id)
        code, lines, out = _replay(path, "dispersion", capsys)
        assert code == 0 and lines == [(robot_id, STEPS, STEPS, 0)], out
        code, lines, out = _replay(path, "aggregation", capsys)
        ((_, compared, identical, differ),) = lines
        assert compared == STEPS and identical + differ == STEPS
        if differ:
            assert code == 1 and f"swarm-replay: {differ} of {STEPS} commands differ" in out
            assert re.search(r"    seq \d+: recorded action \d \(.*\), replayed action \d", out), out
        differing += differ
    assert differing > 0, "another task's policy should act otherwise somewhere"


@pytest.mark.slow
def test_the_standard_tools_read_the_recordings(used, tmp_path):
    import can

    for link, suffix in (("mavlink", ".tlog"), ("can", ".log")):
        config = SilConfig(task="dispersion", n_robots=2, link=link, steps=5, lockstep=True, stop_when_settled=False,
                           port_base=_port_base(link, used), record=tmp_path / f"sil{suffix}")
        assert run_sil(config).ok
    tlog = robot_recording_path(tmp_path / "sil.tlog", 1)
    dump = subprocess.run([sys.executable, "-m", "runtime.links.mavlogdump", "--types", "SWARM_*", str(tlog)],
                          capture_output=True, text=True, timeout=60)
    assert dump.returncode == 0, dump.stderr
    lines = dump.stdout.splitlines()
    assert sum(" SWARM_SENSOR_FRAME {" in line for line in lines) == 5
    assert sum(" SWARM_NEIGHBOUR_STATE {" in line for line in lines) == 10  # its own 5 and robot 2's 5 relayed
    frames = list(can.LogReader(str(robot_recording_path(tmp_path / "sil.log", 2))))
    assert frames and all(f.is_extended_id for f in frames)


@pytest.mark.parametrize("prog", ["swarm-sim", "swarm-sil"])
def test_record_into_a_missing_folder_or_an_unknown_format_is_one_line_and_exit_2(prog, tmp_path, capsys):
    from sim_bridge.sil.cli import sil_main, sim_main

    main = sim_main if prog == "swarm-sim" else sil_main
    base = ["--task", "dispersion", "--robots", "3", "--json", str(tmp_path / "s.json")]
    for target, expected in ((tmp_path / "nope" / "sil.tlog", "does not exist"),
                             (tmp_path / "sil.pcapng", "unknown recording format '.pcapng'; known: .tlog (MAVLink), "
                                                       ".asc, .blf, .log, .csv (CAN, python-can)")):
        assert main([*base, "--record", str(target)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"{prog}: error: --record ") and expected in err, err
