"""``swarm-replay FILE --model M``: a recorded run replayed into a fresh runtime, its commands compared.

The recordings here come from :func:`tests.support.recorded_runs.record_scripted_run` (a
runtime driven by hand on a fake clock, in lockstep and in real time with neighbour states
at random moments and a failsafe), so they are the same on every machine; the SIL runs
over real sockets are in ``hil_tests/test_record_replay.py``.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from runtime.messages import NeighbourState, WheelCommand
from runtime.recording import RECORDING_FORMATS, Recorder
from runtime.recording_reader import Recording, read_recording
from runtime.replay import ReplaySettings, is_lockstep_recording, recorded_robots, replay_robot
from runtime.replay_cli import main
from runtime.rules import load_rule
from tests.support.recorded_runs import ROBOT, record_scripted_run

SUFFIXES = sorted(RECORDING_FORMATS)
NO_GUARD = ReplaySettings(guard=None)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory, onnx_policy) -> dict[tuple[bool, str], tuple[Path, tuple[WheelCommand, ...]]]:
    """(lockstep?, suffix) -> (recording, the commands the recorded runtime sent), recorded once."""
    folder = tmp_path_factory.mktemp("recordings")
    out = {}
    for lockstep in (True, False):
        for suffix in SUFFIXES:
            path = folder / f"{'lockstep' if lockstep else 'realtime'}{suffix}"
            out[lockstep, suffix] = (path, record_scripted_run(path, onnx_policy, lockstep=lockstep).commands)
    return out


@pytest.mark.parametrize("suffix", SUFFIXES)
@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "realtime"])
def test_the_same_policy_replays_every_recorded_command_identically(recordings, onnx_policy, lockstep, suffix):
    path, sent = recordings[lockstep, suffix]
    recording = read_recording(path)
    assert recorded_robots(recording.entries) == [ROBOT]
    assert is_lockstep_recording(recording.entries, ROBOT) is lockstep
    result = replay_robot(recording, ROBOT, onnx_policy, NO_GUARD)
    policy_commands = {c.seq for c in sent if c.action >= 0}
    assert result.lockstep is lockstep
    assert result.compared == len(policy_commands) >= 30
    assert (result.identical, result.differing, result.unmatched) == (result.compared, 0, 0)
    assert len({c.action for c in sent if c.action >= 0}) >= 3, "the run should exercise several actions"
    if not lockstep:
        assert any(c.action == -1 for c in sent[:-1]), "the real-time run should pass through the failsafe"


@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "realtime"])
def test_another_policy_differs_and_the_differences_name_the_frame(recordings, lockstep):
    path, sent = recordings[lockstep, ".tlog"]
    recording = read_recording(path)
    result = replay_robot(recording, ROBOT, load_rule("rule:dispersion"), NO_GUARD)
    assert result.differing > 0 and result.identical + result.differing == result.compared
    recorded = {c.seq: recording.quantise(c) for c in sent if c.action >= 0}
    for d in result.differences:
        assert d.recorded == recorded[d.seq] and d.replayed != d.recorded


def test_a_real_time_replay_follows_the_recorded_arrival_times(recordings, onnx_policy):
    """The same records at other times give other commands: states moved to arrive with their frame."""
    path, _ = recordings[False, ".blf"]
    recording = read_recording(path)
    frame_time: dict[int, float] = {}
    moved = []
    for e in recording.entries:
        if isinstance(e.record, NeighbourState) and e.record.robot_id != ROBOT:
            e = dataclasses.replace(e, time_s=frame_time.get(e.record.seq, e.time_s))
        elif type(e.record).__name__ == "SensorFrame":
            frame_time[e.record.seq] = e.time_s
        moved.append(e)
    moved.sort(key=lambda e: e.time_s)
    shifted = Recording(recording.path, recording.kind, tuple(moved), 0, recording.quantise)
    assert replay_robot(recording, ROBOT, onnx_policy, NO_GUARD).differing == 0
    assert replay_robot(shifted, ROBOT, onnx_policy, NO_GUARD).differing > 0


def test_the_command_exits_0_when_identical_and_1_listing_differences(recordings, policy_model, capsys):
    path, _ = recordings[True, ".asc"]
    assert main([str(path), "--model", str(policy_model), "--guard", "off"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert re.fullmatch(r"  robot 3 \(lockstep, \d+ inputs\): 40 commands compared, 40 identical, 0 differ", out[1])
    assert out[-1] == "swarm-replay: identical: 40 of 40 commands"
    assert main([str(path), "--model", "rule:dispersion", "--guard", "off", "--show", "2"]) == 1
    out = capsys.readouterr().out.splitlines()
    assert re.match(r"  robot 3 \(lockstep, \d+ inputs\): 40 commands compared, \d+ identical, [1-9]\d* differ$", out[1])
    assert [line.startswith("    seq ") and ", replayed action " in line for line in out[2:4]] == [True, True]
    assert out[4].startswith("swarm-replay: ") and out[4].endswith(" of 40 commands differ") and len(out) == 5
    assert main([str(path), "--model", "rule:dispersion", "--guard", "off", "-q"]) == 1
    assert capsys.readouterr().out.count("\n") == 1
    main([str(path), "--model", str(policy_model), "--guard", "off", "--robot-id", "3", "--realtime"])
    assert "  robot 3 (real time, " in capsys.readouterr().out  # the mode as asked, not as recorded


def test_the_tick_log_of_the_replayed_runtime(recordings, policy_model, tmp_path, capsys):
    from tests.support.logs import read_jsonl

    path, _ = recordings[True, ".log"]
    log = tmp_path / "replayed.jsonl"
    assert main([str(path), "--model", str(policy_model), "--guard", "off", "--log", str(log), "-q"]) == 0
    ticks = [e for e in read_jsonl(log) if e["event"] == "tick"]
    assert [t["frame_seq"] for t in ticks] == list(range(40)) and all(t["trigger"] == "marker" for t in ticks)


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def test_bad_input_is_one_line_and_exit_2(recordings, policy_model, tmp_path, capsys):
    model = ["--model", str(policy_model)]
    firmware_only = tmp_path / "firmware.tlog"
    recorder = Recorder(firmware_only)
    recorder.add(read_recording(recordings[True, ".tlog"][0]).entries[1].record, received=True)
    recorder.close()
    stops_only = tmp_path / "stops.log"
    recorder = Recorder(stops_only)
    recorder.add(WheelCommand(3, 0, 0.0, 0.0, -1), received=False)
    recorder.close()
    cases = {
        "not a tlog": ([str(_write(tmp_path / "junk.tlog", b"not a telemetry log at all")), *model],
                       "junk.tlog: not a MAVLink telemetry log"),
        "no swarm frames": ([str(_write(tmp_path / "zeros.tlog", bytes(8) + bytes.fromhex("fd0900000003010000") + bytes(12))),
                             *model], "zeros.tlog: no swarm records in it"),
        "not a blf": ([str(_write(tmp_path / "junk.blf", b"LOGG" + bytes(200))), *model],
                      "junk.blf: python-can cannot read it as Vector binary CAN log"),
        "text that is no CAN log": ([str(_write(tmp_path / "junk.asc", b"hello\nworld\n")), *model],
                                    "junk.asc: no swarm records in it"),
        "unknown suffix": ([str(_write(tmp_path / "run.pcap", b"x")), *model],
                           "run.pcap: unknown recording format '.pcap'; known: .tlog (MAVLink), .asc, .blf, .log, .csv"),
        "missing file": ([str(tmp_path / "gone.tlog"), *model], "gone.tlog: no such file"),
        "no commands": ([str(firmware_only), *model], "firmware.tlog: no WheelCommands in it"),
        "only stops": ([str(stops_only), *model], "stops.log: no policy commands recorded (only stops)"),
        "robot not recorded": ([str(recordings[True, ".tlog"][0]), *model, "--robot-id", "4"],
                               "no WheelCommands of robot 4; robots recorded: 3"),
        "no policy": ([str(recordings[True, ".tlog"][0])], "one of the arguments --model --task is required"),
        "bad model": ([str(recordings[True, ".tlog"][0]), "--model", str(tmp_path / "none.onnx")], "none.onnx"),
        "bad guard": ([str(recordings[True, ".tlog"][0]), *model, "--guard", "maybe"], "--guard"),
    }
    for name, (argv, expected) in cases.items():
        assert main(argv) == 2, name
        captured = capsys.readouterr()
        assert captured.err.count("\n") == 1 and captured.err.startswith("swarm-replay: error: "), (name, captured.err)
        assert expected in captured.err, (name, captured.err)


@pytest.mark.slow  # the C export builds once per session
def test_a_c_export_replays_the_run_of_the_onnx_it_was_exported_from(shipped_c_export, tmp_path, capsys):
    """``swarm-replay FILE --model DIR/``: the C export's commands are the recorded ONNX runtime's."""
    from runtime.policy import OnnxPolicy, shipped_model_path

    path = tmp_path / "onnx.tlog"
    record_scripted_run(path, OnnxPolicy(shipped_model_path("dispersion")), lockstep=True)
    assert main([str(path), "--model", str(shipped_c_export), "--guard", "off"]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == "swarm-replay: identical: 40 of 40 commands"
