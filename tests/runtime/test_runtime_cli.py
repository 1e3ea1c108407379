"""``swarm-runtime``: defaults, help, one-line refusals (exit 2), clean stop on SIGINT/SIGTERM."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import onnx
import pytest

from runtime.cli import main
from runtime.protocol import sil_firmware_address
from runtime.contract import CONTRACT_V1
from runtime.links import open_link
from runtime.messages import Heartbeat, Role, WheelCommand
from tests.support.network import udp_port_is_free
from tests.support.records import sensor_frame

ROBOT = 3
TAU = CONTRACT_V1.tau_s
SCRIPT = str(Path(sys.executable).parent / "swarm-runtime")


@pytest.fixture
def foreign_contract_model(policy_model, tmp_path) -> Path:
    """The test policy with its embedded contract edited (tau_s 0.1): a model for another contract."""
    proto = onnx.load(str(policy_model))
    for entry in proto.metadata_props:
        if entry.key == "swarm.contract_json":
            data = json.loads(entry.value)
            data["tau_s"] = 0.1
            entry.value = json.dumps(data)
    path = tmp_path / "foreign.onnx"
    onnx.save_model(proto, str(path))
    return path


def test_default_links_point_at_the_local_sil_bridge():
    assert sil_firmware_address("mavlink", 3, "runtime") == "mavlink:udpout:127.0.0.1:14603"
    assert sil_firmware_address("can", 250, "runtime") == "can:udp_multicast:[ff11::239:74:163:2]:43450"
    assert sil_firmware_address("mavlink", 7, "runtime", port_base=20000) == "mavlink:udpout:127.0.0.1:20007"


def test_help_explains_every_address_form_with_an_example(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["--help"])
    assert stop.value.code == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    for form in ("mavlink:udpout:", "mavlink:udpin:", "mavlink:udpbcast:", "mavlink:mcast:", "mavlink:serial:",
                 "can:socketcan:", "can:udp_multicast:", "can:virtual:"):
        i = next(k for k, line in enumerate(lines) if form in line)
        assert "e.g." in lines[i] or "e.g." in lines[i + 1], f"{form} has no example"  # the form, then an example
    assert "14600" in text and "--signing-key" in text


def _refusals(model: Path, foreign: Path, busy_port: int, key: Path) -> dict[str, tuple[list[str], str]]:
    m = ["--model", str(model)]
    return {
        "robot id 0": (["--robot-id", "0", *m], "1..250"),
        "robot id 251": (["--robot-id", "251", *m], "1..250"),
        "robot id not a number": (["--robot-id", "three", *m], "invalid int value"),
        "unknown scheme": (["--robot-id", "3", *m, "--firmware-link", "zigbee:pan0"], "known schemes: can, mavlink"),
        "bad mavlink form": (["--robot-id", "3", *m, "--firmware-link", "mavlink:quic:1.2.3.4:5"], "valid forms"),  # tcp is a form (mavlink_tcp)
        "port in use": (["--robot-id", "3", *m, "--firmware-link", f"mavlink:udpin:127.0.0.1:{busy_port}"], "already in use"),
        "no such CAN interface": (["--robot-id", "3", *m, "--firmware-link", "can:socketcan:nosuchcan9"], "can:socketcan:nosuchcan9"),
        "model for another contract": (["--robot-id", "3", "--model", str(foreign)], "fields that differ from this runtime's: tau_s"),
        "missing model": (["--robot-id", "3", "--model", str(model.with_name("absent.onnx"))], "does not exist"),
        "port base too high": (["--robot-id", "3", *m, "--port-base", "65534"], "ports are 1..65535"),
        "port base with an address": (["--robot-id", "3", *m, "--port-base", "100", "--firmware-link", "can:virtual:x"], "--port-base"),
        "unknown rule": (["--robot-id", "3", "--model", "rule:flock"], "rules: rule:aggregation, rule:chain, rule:dispersion, rule:square_lattice"),
        "bad rule parameter": (["--robot-id", "3", "--model", "rule:chain:spacing=1"], "did you mean 'spacing_m'"),
        "unknown guard value": (["--robot-id", "3", *m, "--guard", "maybe"], "--guard must be one of on, off, fallback; got 'maybe'"),
    }


def test_bad_input_exits_2_with_one_line_naming_the_problem(policy_model, foreign_contract_model, tmp_path, capsys):
    key = tmp_path / "swarm.key"
    key.write_bytes(bytes(range(32)))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        cases = _refusals(policy_model, foreign_contract_model, busy.getsockname()[1], key)
        for name, (argv, needle) in cases.items():
            code = main(argv)
            err = capsys.readouterr().err
            assert code == 2, name
            assert err.count("\n") == 1 and err.startswith("swarm-runtime: error: "), f"{name}: {err!r}"
            assert needle in err, f"{name}: {err!r}"


def test_installed_console_script_refuses_robot_id_0_with_exit_2_and_one_line():
    out = subprocess.run([SCRIPT, "--robot-id", "0"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == ["swarm-runtime: error: --robot-id must be in 1..250; got 0"]


def _feeder(bridge, frames: int, stop: threading.Event, received: list) -> None:
    t = 0
    deadline = time.monotonic() + 10.0
    while bridge.peer is None and time.monotonic() < deadline:  # the runtime's start-up heartbeat
        bridge.recv(0.05)
    next_send = time.monotonic()
    while not stop.is_set():
        if t < frames and time.monotonic() >= next_send:
            bridge.send(sensor_frame(t, ROBOT))
            t += 1
            next_send += TAU
        r = bridge.recv(0.02)
        if r is not None:
            received.append((time.monotonic(), r))


def test_max_ticks_runs_the_loop_then_stops_cleanly_with_a_complete_log(policy_model, tmp_path):
    bridge = open_link("mavlink:udpin:127.0.0.1:0", role="bridge")
    stop, received = threading.Event(), []
    feeder = threading.Thread(target=_feeder, args=(bridge, 50, stop, received), daemon=True)
    feeder.start()
    log = tmp_path / "robot3.jsonl"
    try:
        port = bridge.local_address[1]
        code = main(["--robot-id", "3", "--model", str(policy_model), "--port-base", str(port - ROBOT),
                     "--log", str(log), "--max-ticks", "3", "-q"])
        time.sleep(0.1)
    finally:
        stop.set()
        feeder.join(2.0)
        bridge.close()
    assert code == 0
    cmds = [r for _, r in received if isinstance(r, WheelCommand)]
    assert [c.action >= 0 for c in cmds[:3]] == [True] * 3 and cmds[-1].action == -1
    entries = [json.loads(line) for line in log.read_text().splitlines()]
    assert [e["event"] for e in entries if e["event"] != "hold"] == ["start", "tick", "tick", "tick", "stop", "exit"]
    assert [e["frame_seq"] for e in entries if e["event"] == "tick"] == [c.seq for c in cmds[:3]]


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_sends_stop_exits_0_leaves_no_port_bound_and_loses_no_log_line(policy_model, tmp_path, sig):
    bridge = open_link("mavlink:udpin:127.0.0.1:0", role="bridge")
    log = tmp_path / "robot3.jsonl"
    port = bridge.local_address[1]
    proc = subprocess.Popen(
        [SCRIPT, "--robot-id", "3", "--model", str(policy_model), "--port-base", str(port - ROBOT), "--log", str(log), "-q"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    received: list = []
    try:
        deadline = time.monotonic() + 20.0
        while True:  # the runtime announces itself: its heartbeat tells the bridge its port
            assert time.monotonic() < deadline and proc.poll() is None, "runtime never sent its heartbeat"
            hb = bridge.recv(0.1)
            if isinstance(hb, Heartbeat):
                break
        assert hb.role is Role.RUNTIME and hb.robot_id == ROBOT
        runtime_port = bridge.peer[1]
        for t in range(4):
            bridge.send(sensor_frame(t, ROBOT))
            end = time.monotonic() + TAU
            while (left := end - time.monotonic()) > 0:
                r = bridge.recv(left)
                if r is not None:
                    received.append(r)
        assert any(isinstance(r, WheelCommand) and r.action >= 0 for r in received)
        proc.send_signal(sig)
        signalled = len(received)
        end = time.monotonic() + 10.0
        while proc.poll() is None and time.monotonic() < end:
            r = bridge.recv(0.05)
            if r is not None:
                received.append(r)
        while (r := bridge.recv(0.2)) is not None:
            received.append(r)
        code = proc.wait(5.0)
        stderr = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        bridge.close()
    assert code == 0, stderr
    assert "Traceback" not in stderr
    after = [r for r in received[signalled:] if isinstance(r, WheelCommand)]
    assert after and after[-1].is_stop and after[-1].action == -1
    assert udp_port_is_free(runtime_port)
    entries = [json.loads(line) for line in log.read_text().splitlines()]  # every line whole
    assert entries[0]["event"] == "start" and entries[-1]["event"] == "exit"
    assert entries[-2]["event"] == "stop" and entries[-2]["reason"] == "exit"
    ticks = [e for e in entries if e["event"] == "tick"]
    assert len(ticks) == entries[-1]["stats"]["ticks"] >= 1
