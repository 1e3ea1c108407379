"""``--record FILE``: every record a link receives and sends, in files the standard tools read.

Formats by suffix (MAVLink ``.tlog``; CAN ``.asc``, ``.blf``, ``.log``, ``.csv`` through
python-can), read back record for record; refusals in one line; a recording that never
slows the link's thread, survives a killed process with a readable prefix and gives up on a
full disk without stopping the run; ``swarm-runtime --record`` on a real run.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from runtime.errors import ConfigError
from runtime.links import open_link
from runtime.messages import Heartbeat, NeighbourState, Role, RobotStatus, SensorFrame, WheelCommand
from runtime.recording import (
    FLUSH_PERIOD_S,
    RECORDING_FORMATS,
    Recorder,
    RecordingLink,
    check_recording_path,
    record_link,
    robot_recording_path,
)
from runtime.recording_reader import read_recording
from tests.support.feeder import FrameFeeder
from tests.support.records import as_float32
from tests.support.recorded_runs import UNIX_EPOCH_S

SUFFIXES = sorted(RECORDING_FORMATS)
CAN_SUFFIXES = [s for s in SUFFIXES if RECORDING_FORMATS[s][0] == "can"]

RECORDS = [
    SensorFrame(3, 7, 1.4, (0.12, math.inf, 0.3, 0.05, math.inf, 0.45, 0.2, 0.33), as_float32((0.25, -0.5, 1.0)),
                status=RobotStatus.STOPPED_BY_TIMEOUT),
    NeighbourState(2, 7, 1.4, as_float32((0.1, 0.2, -3.0)), (0.1, 0.2, 0.3, 0.4, 0.5, math.inf, 0.0, 0.01)),
    Heartbeat(3, 7, Role.BRIDGE),
    WheelCommand(3, 7, 0.04, 0.0, 1),
    NeighbourState(3, 7, 1.4, as_float32((0.25, -0.5, 1.0)), (0.12, math.inf, 0.3, 0.05, math.inf, 0.45, 0.2, 0.33)),
    Heartbeat(3, 2, Role.RUNTIME, instance=0x1234ABCD),
    Heartbeat(3, 2, Role.FIRMWARE, RobotStatus.BOOTING),
    WheelCommand(3, 8, 0.0, -1.0, -1),
]


def _times(n: int) -> list[float]:
    return [UNIX_EPOCH_S + 0.25 * k for k in range(n)]


@pytest.mark.parametrize(("suffix", "fd"), [(s, False) for s in SUFFIXES] + [(s, True) for s in CAN_SUFFIXES])
def test_every_format_gives_back_every_record_in_order_with_its_time(suffix, fd, tmp_path):
    times = iter(_times(len(RECORDS)))
    recorder = Recorder(tmp_path / f"run{suffix}", can_fd=fd, clock=lambda: next(times))
    for k, record in enumerate(RECORDS):
        recorder.add(record, received=k % 2 == 0)
    recorder.close()
    recording = read_recording(tmp_path / f"run{suffix}")
    assert [e.record for e in recording.entries] == [recording.quantise(r) for r in RECORDS]
    assert recording.undecoded == 0 and recording.kind == RECORDING_FORMATS[suffix][0]
    got = np.array([e.time_s for e in recording.entries])
    offset = 0.0 if suffix != ".asc" else UNIX_EPOCH_S  # ASC keeps times relative to its first frame
    np.testing.assert_allclose(got + offset, _times(len(RECORDS)), atol=2e-6)


def test_a_tlog_is_pymavlinks_telemetry_log_and_a_can_log_python_cans(tmp_path):
    from pymavlink import mavutil

    import can
    from runtime.links.mavlogdump import register_swarm_dialect

    for suffix in (".tlog", ".blf"):
        recorder = Recorder(tmp_path / f"run{suffix}", can_fd=True)
        for record in RECORDS:
            recorder.add(record, received=True)
        recorder.close()
    register_swarm_dialect()
    log = mavutil.mavlink_connection(str(tmp_path / "run.tlog"), dialect="swarm")
    types = []
    while (msg := log.recv_match()) is not None:
        types.append((msg.get_type(), msg.get_srcSystem(), msg.get_srcComponent()))
    # the sender of each record speaks: firmware 1, runtime 191, bridge 240
    assert types[:11] == [("DISTANCE_SENSOR", 3, 1)] * 8 + [("LOCAL_POSITION_NED", 3, 1), ("ATTITUDE", 3, 1),
                                                           ("SWARM_SENSOR_FRAME", 3, 1)]
    assert types[11:] == [("SWARM_NEIGHBOUR_STATE", 2, 191), ("HEARTBEAT", 3, 240), ("SET_POSITION_TARGET_LOCAL_NED", 3, 191),
                          ("SWARM_NEIGHBOUR_STATE", 3, 191), ("HEARTBEAT", 3, 191), ("HEARTBEAT", 3, 1),
                          ("SET_POSITION_TARGET_LOCAL_NED", 3, 191)]
    frames = list(can.LogReader(str(tmp_path / "run.blf")))
    assert len(frames) == len(RECORDS) and all(f.is_fd and f.is_extended_id and f.is_rx for f in frames)


def test_refusals_name_the_option_and_list_the_known_formats(tmp_path):
    with pytest.raises(ConfigError) as bad_suffix:
        check_recording_path(tmp_path / "run.pcap")
    assert str(bad_suffix.value) == (f"--record {tmp_path / 'run.pcap'}: unknown recording format '.pcap'; known: "
                                     ".tlog (MAVLink), .asc, .blf, .log, .csv (CAN, python-can)")
    with pytest.raises(ConfigError, match=r"^--record .*/nope/run.tlog: cannot write .*: folder .*/nope does not exist$"):
        check_recording_path(tmp_path / "nope" / "run.tlog")
    with pytest.raises(ConfigError, match="unknown recording format"):
        check_recording_path(tmp_path / "run")
    assert robot_recording_path(tmp_path / "sil.asc", 12) == tmp_path / "sil.robot12.asc"


def test_the_wrapper_records_both_directions_and_is_otherwise_the_link(tmp_path):
    with open_link("memory:rec-wrap", role="bridge") as firmware:
        inner = open_link("memory:rec-wrap", robot_id=3, role="runtime")
        link = record_link(inner, tmp_path / "run.tlog")
        assert isinstance(link, RecordingLink) and link.stats is inner.stats and link.address == inner.address
        assert link.robot_id == 3 and link.fileno() == -1  # the transport's own attributes
        firmware.send(RECORDS[0])
        assert link.recv(1.0) == RECORDS[0]
        link.send(RECORDS[3])
        link.send_many(RECORDS[4:6])
        link.close()
        assert inner.closed and link.closed
        assert firmware.recv_all()[0] == RECORDS[3]
    recording = read_recording(tmp_path / "run.tlog")
    assert [e.record for e in recording.entries] == [recording.quantise(r) for r in (RECORDS[0], *RECORDS[3:6])]
    assert record_link(inner, None) is inner


def test_adding_never_waits_for_the_disk_and_a_full_queue_drops_and_counts(tmp_path, monkeypatch):
    recorder = Recorder(tmp_path / "run.log", queue_records=5)
    release = threading.Event()
    slow_write = recorder._file.write

    def blocked(*args):
        release.wait(10.0)
        slow_write(*args)

    monkeypatch.setattr(recorder._file, "write", blocked)
    start = time.perf_counter()
    for _ in range(200):
        recorder.add(RECORDS[0], received=True)
    elapsed = time.perf_counter() - start
    release.set()
    recorder.close()
    assert elapsed < 1.0, "add() waited for the writer"
    assert recorder.dropped >= 200 - 5 - 1 and recorder.recorded == 200 - recorder.dropped
    assert len(read_recording(tmp_path / "run.log").entries) == recorder.recorded


@pytest.mark.parametrize("suffix", [".tlog", ".blf", ".asc"])
def test_a_killed_recorder_leaves_a_readable_file_of_all_but_its_last_half_second(suffix, tmp_path):
    recorder = Recorder(tmp_path / f"run{suffix}")
    for record in RECORDS:
        recorder.add(record, received=True)
    time.sleep(2 * FLUSH_PERIOD_S + 0.3)
    shutil.copy(tmp_path / f"run{suffix}", tmp_path / f"copy{suffix}")  # the file as a SIGKILL would leave it
    recorder.close()
    copy = read_recording(tmp_path / f"copy{suffix}")
    assert [e.record for e in copy.entries] == [copy.quantise(r) for r in RECORDS]


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full (a disk that is always full)")
def test_a_full_disk_is_one_warning_then_the_link_goes_on_without_recording(tmp_path, caplog):
    full = tmp_path / "full.tlog"
    full.symlink_to("/dev/full")
    with open_link("memory:rec-full", role="bridge") as firmware:
        link = record_link(open_link("memory:rec-full", robot_id=3, role="runtime"), full)
        for k in range(50):
            firmware.send(SensorFrame(3, k, 0.2 * k, (0.1,) * 8, (0.0, 0.0, 0.0)))
            assert link.recv(1.0).seq == k
            link.send(WheelCommand(3, k, 0.0, 0.0, 0))
            if k == 0:
                time.sleep(2 * FLUSH_PERIOD_S)  # the first flush meets the full disk
        link.close()
        assert len([r for r in firmware.recv_all() if isinstance(r, WheelCommand)]) == 50  # every command went out
    assert link.recorder.failed
    warnings = [r for r in caplog.records if r.levelname == "WARNING" and "full.tlog" in r.getMessage()]
    assert len(warnings) == 1 and "goes on without it" in warnings[0].getMessage()


def test_swarm_runtime_refuses_a_bad_record_path_in_one_line_before_binding_a_port(policy_model, tmp_path, capsys):
    from runtime.cli import main

    base = ["--robot-id", "3", "--model", str(policy_model), "--firmware-link", "memory:rec-cli"]
    assert main([*base, "--record", str(tmp_path / "nope" / "run.tlog")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("swarm-runtime: error: --record ") and "does not exist" in err
    assert main([*base, "--record", str(tmp_path / "run.mf4")]) == 2
    err = capsys.readouterr().err
    assert err == ("swarm-runtime: error: --record " + str(tmp_path / "run.mf4") + ": unknown recording format "
                   "'.mf4'; known: .tlog (MAVLink), .asc, .blf, .log, .csv (CAN, python-can)\n")


def test_swarm_runtime_records_its_run_and_replays_identically(policy_model, tmp_path, capsys):
    """A real-time run over UDP: the runtime's own recording replays to the same commands."""
    from runtime.cli import main
    from runtime.replay_cli import main as replay

    def states(k: int) -> list[NeighbourState]:
        return [NeighbourState(5, k, round(0.2 * k, 3), as_float32((0.3 + 0.01 * k, 0.1, 0.5)), (0.2,) * 8)]

    record = tmp_path / "robot3.tlog"
    with FrameFeeder(3, frames=40, extra={k: states(k) for k in range(40) if k % 3}) as feeder:
        code = main(["--robot-id", "3", "--model", str(policy_model), "--port-base", str(feeder.port_base),
                     "--record", str(record), "--max-ticks", "12", "--guard", "off", "-q"])
    assert code == 0
    entries = read_recording(record).entries
    sent = [e.record for e in entries if isinstance(e.record, WheelCommand)]
    assert sent and [c for c in sent if c.action >= 0][:12] == [c for c in feeder.commands() if c.action >= 0][:12]
    assert any(isinstance(e.record, NeighbourState) and e.record.robot_id == 5 for e in entries)
    capsys.readouterr()
    assert replay([str(record), "--model", str(policy_model), "--guard", "off", "--realtime"]) == 0
    out = capsys.readouterr().out
    assert "12 commands compared, 12 identical, 0 differ" in out, out


def test_the_installed_runtime_writes_a_recording_even_when_stopped_by_a_signal(policy_model, tmp_path):
    """SIGTERM: the stop goes out, the recording is closed whole (its last entry is the exit stop)."""
    record = tmp_path / "robot3.blf"
    with FrameFeeder(3, frames=100) as feeder:
        proc = subprocess.Popen([sys.executable, "-m", "runtime.cli", "--robot-id", "3", "--model", str(policy_model),
                                 "--port-base", str(feeder.port_base), "--record", str(record), "-q"])
        deadline = time.monotonic() + 30.0
        while len([c for c in feeder.commands() if c.action >= 0]) < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        proc.terminate()
        assert proc.wait(10.0) == 0
    last = read_recording(record).entries[-1].record
    assert isinstance(last, WheelCommand) and last.action == -1
