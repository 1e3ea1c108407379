"""``swarm-runtime`` on trust: signing by default off loopback, a duplicate robot id, a changed model, a full disk.

Each runs the real ``main()`` in this process against a scripted firmware
(:class:`tests.support.feeder.FrameFeeder`) on loopback.
"""

from __future__ import annotations

import hashlib
import json

import onnx
import pytest

from runtime.cli import main
from runtime.cli_args import EXIT_DUPLICATE_ID
from runtime.messages import Heartbeat, Role
from tests.support.feeder import FrameFeeder
from tests.support.network import ANY_INTERFACE, free_udp_port

ROBOT = 3


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("swarm-runtime: error: ")]
    assert len(lines) == 1, err
    return lines[0]


def test_an_unsigned_link_other_machines_reach_is_refused_without_insecure(policy_model, capsys):
    port = free_udp_port()
    for address in (f"mavlink:udpin:0.0.0.0:{port}", "mavlink:udpout:192.0.2.7:14550", "can:udp_multicast:239.74.163.2:43203"):
        code = main(["--robot-id", "3", "--model", str(policy_model), "--firmware-link", address])
        line = one_line_error(capsys)
        assert code == 2 and address in line and "--signing-key" in line and "--insecure" in line, line


def test_insecure_runs_a_non_loopback_neighbour_link_with_a_loud_warning(policy_model, capsys):
    # listening on every interface is reachable from other machines; with no peer it sends nothing
    radio = f"mavlink:udpin:0.0.0.0:{free_udp_port(ANY_INTERFACE)}"
    with FrameFeeder(ROBOT, frames=10) as fw:
        code = main(["--robot-id", "3", "--model", str(policy_model), "--port-base", str(fw.port_base),
                     "--neighbour-link", radio, "--insecure", "--max-ticks", "2", "-q"])
    assert code == 0
    err = capsys.readouterr().err
    assert err.count("INSECURE") == 1 and radio in err
    assert [c.action >= 0 for c in fw.commands()[:2]] == [True, True]


def test_another_runtime_with_this_robot_id_stops_the_robot_and_exits_3(policy_model, capsys):
    other = Heartbeat(ROBOT, 0, Role.RUNTIME, instance=0x0BADF00D)
    with FrameFeeder(ROBOT, frames=10, extra={3: [other]}) as fw:
        code = main(["--robot-id", "3", "--model", str(policy_model), "--port-base", str(fw.port_base), "-q"])
    assert code == EXIT_DUPLICATE_ID
    line = one_line_error(capsys)
    assert "robot id 3 is used by another runtime (instance 0badf00d" in line
    commands = fw.commands()
    assert commands and commands[-1].is_stop and commands[-1].action == -1
    assert max(c.seq for c in commands if c.action >= 0) <= 3  # no policy step after the duplicate was heard


def _edited(model, tmp_path, edit) -> str:
    proto = onnx.load(str(model))
    edit(proto)
    out = tmp_path / "edited.onnx"
    onnx.save_model(proto, str(out))
    return str(out)


def _bump_a_weight(proto) -> None:
    tensor = proto.graph.initializer[0]
    values = onnx.numpy_helper.to_array(tensor).copy()
    values.flat[0] += 0.5
    tensor.CopyFrom(onnx.numpy_helper.from_array(values, tensor.name))


def _relabel(proto) -> None:
    for entry in proto.metadata_props:
        if entry.key == "swarm.task":
            entry.value = "chain"


@pytest.mark.parametrize("edit", [_bump_a_weight, _relabel], ids=["weight", "task label"])
def test_an_edited_model_is_refused_with_one_line_and_exit_2(policy_model, tmp_path, capsys, edit):
    code = main(["--robot-id", "3", "--model", _edited(policy_model, tmp_path, edit)])
    line = one_line_error(capsys)
    assert code == 2 and "was changed after export" in line and "edited.onnx" in line


def test_model_sha256_pins_the_file(policy_model, capsys):
    digest = hashlib.sha256(policy_model.read_bytes()).hexdigest()
    code = main(["--robot-id", "3", "--model", str(policy_model), "--model-sha256", "0" * 64])
    line = one_line_error(capsys)
    assert code == 2 and digest in line and "--model-sha256" in line
    code = main(["--robot-id", "3", "--model", str(policy_model), "--model-sha256", "abc"])
    assert code == 2 and "64 hex digits" in one_line_error(capsys)
    code = main(["--robot-id", "3", "--model", "rule:dispersion", "--model-sha256", digest])
    assert code == 2 and "rule policy" in one_line_error(capsys)
    with FrameFeeder(ROBOT, frames=10) as fw:
        code = main(["--robot-id", "3", "--model", str(policy_model), "--model-sha256", digest.upper(),
                     "--port-base", str(fw.port_base), "--max-ticks", "1", "-q"])
    assert code == 0


def test_a_full_log_disk_costs_one_warning_the_stop_still_goes_out_and_exit_is_0(policy_model, capsys):
    with FrameFeeder(ROBOT, frames=10) as fw:
        code = main(["--robot-id", "3", "--model", str(policy_model), "--port-base", str(fw.port_base),
                     "--log", "/dev/full", "--max-ticks", "3", "--guard", "off", "-q"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "Traceback" not in err and err.count("WARNING") == 1 and "No space left on device" in err
    commands = fw.commands()
    assert [c.action >= 0 for c in commands[:3]] == [True] * 3 and commands[-1].action == -1


def test_the_tick_log_still_works_on_a_normal_disk(policy_model, tmp_path):
    log = tmp_path / "robot3.jsonl"
    with FrameFeeder(ROBOT, frames=10) as fw:
        assert main(["--robot-id", "3", "--model", str(policy_model), "--port-base", str(fw.port_base),
                     "--log", str(log), "--max-ticks", "1", "-q"]) == 0
    events = [json.loads(line)["event"] for line in log.read_text().splitlines()]
    assert events[0] == "start" and events[-1] == "exit"
