"""A SIL run stays on its machine: no packet leaves the host, and two runs side by side never meet (issue 20).

* An ``AF_PACKET`` capture (root or CAP_NET_RAW; skipped with the reason elsewhere) counts the
  frames the host sends out of its non-loopback interfaces while a CAN SIL run (every robot's bus
  on the default interface-local group) and a MAVLink SIL run whose runtimes share a multicast
  neighbour radio run: 0 of them may be the run's (:class:`tests.support.capture.OffHostCapture`).
* Two ``swarm-sil`` started at the same moment, each with every default: one runs, the other
  refuses in one line naming ``--port-base``; the one that ran heard none of the other's frames.
"""

from __future__ import annotations

import json
import sys
import time

import pytest

from runtime.protocol import CAN_UDP_GROUP, SIL_HOST, SIL_PORT_BASE
from sim_bridge.sil.launcher import SilConfig, free_port_base, run_sil
from sim_bridge.sil.config import link_plan
from tests.support.capture import OffHostCapture, capture_unavailable
from tests.support.logs import read_jsonl
from tests.support.network import radio_address

pytestmark = [pytest.mark.twin, pytest.mark.slow]

#: after a run, the capture thread gets this long to read what is still queued
_DRAIN_S = 0.5


@pytest.fixture
def can_capture() -> None:
    reason = capture_unavailable()
    if reason is not None:
        pytest.skip(f"cannot count off-host packets: {reason}")


def _control(port: int) -> None:
    """One datagram to ``port`` on loopback: the capture must see it (it is known to work)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.sendto(b"capture control", (SIL_HOST, port))


def _records(report) -> dict[str, int]:
    return {"bridge_to_runtimes": sum(r.down_sent for r in report.robots),
            "runtimes_to_bridge": sum(r.up_sent for r in report.robots)}


def test_a_can_sil_run_on_the_default_group_sends_no_packet_off_this_host(can_capture, varied_model, used, tmp_path):
    n = 3
    base = free_port_base(n)
    used.ports += [base + k for k in range(1, n + 1)]
    config = SilConfig(task="dispersion", n_robots=n, link="can", steps=20, seed=2, lockstep=True, model=varied_model,
                       port_base=base, stop_when_settled=False)
    assert link_plan("can", base, n).runtime_address(1) == f"can:udp_multicast:[{CAN_UDP_GROUP}]:{base + 1}"
    with OffHostCapture(ports=range(base, base + n + 1), groups=[CAN_UDP_GROUP]) as capture:
        report = run_sil(config)
        _control(base + 1)
        time.sleep(_DRAIN_S)
    figures = {**_records(report), "off_host_packets": capture.off_host, "loopback_control": capture.loopback,
               "outgoing_by_interface_any_process": dict(capture.outgoing)}
    print("\nCAN SIL, default group: " + json.dumps(figures))
    assert report.ok, report.crashed
    assert report.summary["steps"] == 20 and min(r.down_sent for r in report.robots) >= 20
    assert min(r.up_sent for r in report.robots) >= 20
    assert capture.loopback >= 1, "the capture did not see the control datagram: it counts nothing"
    assert capture.off_host == 0, f"the CAN SIL sent {capture.off_host} packets off this host: {dict(capture.ours)}"


def test_a_sil_run_on_a_multicast_neighbour_radio_sends_no_packet_off_this_host(can_capture, varied_model, used,
                                                                              tmp_path):
    n = 3
    base = free_port_base(n)
    used.ports += [base + k for k in range(1, n + 1)]
    radio = radio_address()
    group, radio_port = radio.split(":[", 1)[1].split("]:")
    logs = tmp_path / "logs"
    config = SilConfig(task="dispersion", n_robots=n, steps=15, model=varied_model, port_base=base,
                       stop_when_settled=False, neighbour_link=radio, work_dir=logs, keep_logs=True)
    with OffHostCapture(ports=[*range(base, base + n + 1), int(radio_port)], groups=[group]) as capture:
        report = run_sil(config)
        time.sleep(_DRAIN_S)
    heard = {k: read_jsonl(logs / f"robot{k}.jsonl")[-1]["links"]["neighbour"] for k in range(1, n + 1)}
    figures = {**_records(report), "radio_states_received": {k: h["received"] for k, h in heard.items()},
               "radio_states_sent": {k: h["sent"] for k, h in heard.items()},
               "off_host_packets": capture.off_host, "loopback_frames_of_the_run": capture.loopback,
               "outgoing_by_interface_any_process": dict(capture.outgoing)}
    print(f"\nMAVLink SIL, neighbour radio {radio}: " + json.dumps(figures))
    assert report.ok, report.crashed
    assert report.summary["radio"]["relayed"] == 0  # the runtimes' own radio, not the bridge's
    assert all(h["received"] > 0 and h["sent"] > 0 for h in heard.values()), heard
    assert capture.loopback > 0, "the capture saw none of the run's loopback traffic: it counts nothing"
    assert capture.off_host == 0, f"the radio SIL sent {capture.off_host} packets off this host: {dict(capture.ours)}"


def test_a_c_firmware_can_sil_with_its_default_radio_sends_no_packet_off_this_host(can_capture, varied_model, used,
                                                                                   tmp_path):
    """``swarm-sil --firmware c --link can``: the C stand-ins on the default CAN group, the runtimes on the radio it picks."""
    from sim_bridge.sil.fitl.c_firmware import CFirmware
    from tests.support.firmware import built

    built()  # the stand-in robot program (skips without a C compiler)
    n = 3
    base = free_port_base(n + 1) + 1  # base: the physics port; base + k: robot k's bus
    used.ports += [base + k for k in range(0, n + 1)]
    logs = tmp_path / "logs"
    config = CFirmware().prepare(SilConfig(task="dispersion", n_robots=n, link="can", steps=15, model=varied_model,
                                           port_base=base, stop_when_settled=False, firmware="c", work_dir=logs,
                                           keep_logs=True))
    radio = config.neighbour_link  # what a run with no --neighbour-link gets: the same call SilRun makes
    assert radio is not None
    group, radio_port = radio.split(":[", 1)[1].split("]:")
    with OffHostCapture(ports=[*range(base, base + n + 1), int(radio_port)], groups=[CAN_UDP_GROUP, group]) as capture:
        report = run_sil(config)
        time.sleep(_DRAIN_S)
    counters = [robot["firmware_counters"] for robot in report.summary["robots"]]
    heard = [read_jsonl(logs / f"robot{k}.jsonl")[-1]["links"]["neighbour"]["received"] for k in range(1, n + 1)]
    figures = {"firmware_frames_sent": [c["frames_sent"] for c in counters],
               "firmware_commands": [c["commands"] for c in counters], "radio_states_received": heard,
               "off_host_packets": capture.off_host, "loopback_frames_of_the_run": capture.loopback,
               "outgoing_by_interface_any_process": dict(capture.outgoing)}
    print(f"\nC firmware CAN SIL, radio {radio}: " + json.dumps(figures))
    assert report.ok, report.crashed
    assert min(c["frames_sent"] for c in counters) >= 10 and min(c["commands"] for c in counters) >= 10
    assert min(heard) > 0, "the runtimes heard each other on the radio"
    assert capture.loopback > 0, "the capture saw none of the physics port's loopback traffic: it counts nothing"
    assert capture.off_host == 0, f"the run sent {capture.off_host} packets off this host: {dict(capture.ours)}"


@pytest.mark.parametrize("link", ["can", "mavlink"])
def test_two_sil_runs_started_together_on_one_layout_never_exchange_a_frame(link, varied_model, processes, used,
                                                                            tmp_path):
    """Two ``swarm-sil`` with every default but one ``--port-base``, started at the same moment.

    Two runs with no ``--port-base`` meet on the default ports (43200 / 14600) exactly like this;
    the test takes a free base instead because the README chain test (the same suite, maybe at
    the same time on another worker) runs ``swarm-sil --link can`` on the default layout.
    """
    n = 2
    base = free_port_base(n)
    used.ports += [base + k for k in range(1, n + 1)]
    argv = [sys.executable, "-c", "from sim_bridge.sil.cli import sil_main; raise SystemExit(sil_main())"]
    options = ["--robots", str(n), "--link", link, "--model", str(varied_model), "--steps", "20", "--lockstep",
               "--no-settle-stop", "--port-base", str(base)]
    runs = [processes.start([*argv, *options, "--json", str(tmp_path / f"run{i}.json")], f"run{i}") for i in (0, 1)]
    codes = [run.wait(180) for run in runs]
    outputs = [processes.output(f"run{i}") for i in (0, 1)]
    assert sorted(codes) == [0, 2], (codes, outputs)
    winner, loser = (0, 1) if codes[0] == 0 else (1, 0)
    refusal = [line for line in outputs[loser].splitlines() if line.startswith("swarm-sil: error: ")]
    assert len(refusal) == 1 and "--port-base" in refusal[0] and "in use by another run" in refusal[0], outputs[loser]
    report = json.loads((tmp_path / f"run{winner}.json").read_text())
    print(f"\n{link}, one layout (port base {base}): run {winner} ran; run {loser}: {refusal[0]}")
    assert report["ok"] and report["steps"] == 20 and not report["crashed"], report
    for robot in report["robots"]:  # each robot heard its own runtime only: one process, no duplicate, nothing refused
        assert robot["processes"] == 1 and robot["duplicate_heartbeats"] == 0, robot
        assert robot["rejected"] == 0 and robot["malformed"] == 0 and robot["up_sent"] >= 20, robot
    assert not (tmp_path / f"run{loser}.json").exists()


@pytest.mark.parametrize("link", ["can", "mavlink"])
def test_a_run_with_no_port_base_claims_the_default_layout(link) -> None:
    """What the side-by-side test shows for one base holds for the defaults: they are the ports claimed."""
    n = 7
    assert link_plan(link, None, n).ports(n) == [SIL_PORT_BASE[link] + k for k in range(1, n + 1)]
    assert SilConfig(link=link, n_robots=n).plan.ports(n) == link_plan(link, None, n).ports(n)
