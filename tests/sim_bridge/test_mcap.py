"""MCAP recordings of bridge runs, read back with the ``mcap`` package; the per-robot events they carry."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from runtime.errors import ConfigError
from runtime.messages import RobotStatus, WheelCommand
from sim_bridge.sil.bridge import Bridge, BridgeConfig
from sim_bridge.sil.launcher import free_port_base
from sim_bridge.sil.views.mcap_log import TOPICS, McapRecorder
from sim_bridge.sil.views.observe import EVENT_KINDS, EventTracker
from tests.sim_bridge.scripted_runtime import LinearPolicy, ScriptedRuntime

pytest.importorskip("mcap", reason="the mcap package (extra 'view') reads the recordings back")


def _read(path):
    """(channel counts by topic, schema names by topic, decoded messages by topic, metadata by name)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        counts = {c.topic: summary.statistics.channel_message_counts.get(c.id, 0) for c in summary.channels.values()}
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        messages: dict[str, list] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            messages.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    return counts, schemas, messages, metadata


def test_a_recorded_run_reads_back_with_every_topic_its_counts_and_its_events(tmp_path, capsys):
    """Lockstep, 4 robots, 15 ticks; robot 3's runtime falls silent at tick 5, robot 2's link is cut at tick 8."""
    n, steps = 4, 15
    config = BridgeConfig(task="dispersion", n_robots=n, link="mavlink", port_base=free_port_base(n), lockstep=True,
                          seed=5, max_steps=steps, join_timeout_s=10.0, stop_when_settled=False, answer_timeout_s=0.3,
                          cut_links=((2, 8),))
    path = tmp_path / "run.mcap"
    with Bridge(config) as bridge:
        recorder = bridge.observers.add(McapRecorder(path, run=config.describe()).start())
        rts = [ScriptedRuntime(config.plan.runtime_address(k), k, LinearPolicy(1), lockstep=True,
                               mute_after_tick=5 if k == 3 else None) for k in range(1, n + 1)]
        for rt in rts:
            rt.start()
        for rt in rts:
            assert rt.ready.wait(5.0)
        try:
            summary = bridge.run()
            bridge.observers.finish(summary)
            bridge.observers.close()
        finally:
            for rt in rts:
                rt.stop()
    counts, schemas, messages, metadata = _read(path)
    with capsys.disabled():
        print(f"\nMCAP {path}: {counts}")
    assert set(counts) == set(TOPICS)
    assert schemas == {topic: name for topic, (name, _) in TOPICS.items()}
    assert schemas["/swarm/scene"] == "foxglove.SceneUpdate"
    assert counts["/swarm/ground_truth"] == counts["/swarm/discrepancy"] == counts["/swarm/scene"] == steps + 1
    assert counts["/swarm/commands"] == steps
    assert counts == recorder.counts

    truth = [m for _, m in messages["/swarm/ground_truth"]]
    assert [m["tick"] for m in truth] == list(range(steps + 1))
    poses = np.array([[[r["x_m"], r["y_m"], r["yaw_rad"]] for r in m["robots"]] for m in truth])
    np.testing.assert_allclose(poses, np.asarray(summary["trajectory"]))  # the ground truth is the twin's
    assert [r["link_up"] for r in truth[-1]["robots"]] == [True, False, True, True]
    times = [t for t, _ in messages["/swarm/ground_truth"]]
    assert np.allclose(np.diff(times), 0.2e9, atol=1)  # log time: tick x tau after the start

    commands = [m for _, m in messages["/swarm/commands"]]
    assert [m["tick"] for m in commands] == list(range(1, steps + 1))
    answered = [[c["answered"] for c in m["commands"]] for m in commands]
    assert answered[:5] == [[True] * 4] * 5
    assert all(not a[2] for a in answered[5:]) and all(not a[1] for a in answered[8:])
    assert [sum(a) for a in answered] == summary["answered"]
    first = commands[0]["commands"][0]
    assert first["action"] == summary["actions"][0][0] and isinstance(first["linear_mps"], float)

    events = [(m["tick"], m["robot_id"], m["kind"]) for _, m in messages["/swarm/events"]]
    assert events[:4] == [(0, k, "joined") for k in range(1, n + 1)]
    assert (6, 3, "silent") in events and (8, 2, "link_cut") in events and len(events) == 6, events

    d = [m for _, m in messages["/swarm/discrepancy"]]
    assert d[0]["discrepancy_per_robot"] == pytest.approx(summary["initial_discrepancy_per_robot"])
    assert [m["total_discrepancy"] for m in d[1:]] == pytest.approx(summary["total_discrepancy"])

    entity = messages["/swarm/scene"][-1][1]["entities"][0]
    assert len(entity["cylinders"]) == len(entity["arrows"]) == len(entity["texts"]) == n
    assert len(entity["lines"][0]["points"]) % 2 == 0 and entity["frame_id"] == "world"

    assert metadata["swarm-run"]["task"] == "dispersion" and metadata["swarm-run"]["n_robots"] == str(n)
    assert metadata["swarm-end"]["end_reason"] == "step_limit" and metadata["swarm-end"]["steps"] == str(steps)


def _firmware(n: int) -> list[SimpleNamespace]:
    return [SimpleNamespace(heard=False, timeouts=0, status=RobotStatus.OK, duplicates=0)
            for _ in range(n)]


def test_every_event_kind_is_read_from_the_firmware_state_once_when_it_changes():
    fw = _firmware(3)
    tracker = EventTracker(3)
    alive, up = np.ones(3, bool), np.ones(3, bool)
    drive = [WheelCommand(k + 1, 0, 0.04, 0.0, 1) for k in range(3)]

    def kinds(tick, commands=drive):
        return [(e.robot_id, e.kind) for e in tracker.update(tick, fw, alive, up, commands)]

    assert kinds(0) == []
    for r in fw:
        r.heard = True
    assert kinds(1) == [(1, "joined"), (2, "joined"), (3, "joined")]
    assert kinds(2) == []  # nothing changed: nothing reported again
    fw[0].heard, fw[0].timeouts = False, 1  # lockstep: no answer within the timeout
    fw[1].timeouts, fw[1].status = 1, RobotStatus.STOPPED_BY_TIMEOUT  # real time: the watchdog
    assert kinds(3, [None, None, drive[2]]) == [(1, "silent"), (2, "watchdog_stop")]
    fw[0].heard = True
    fw[1].status = RobotStatus.OK
    assert kinds(4) == [(1, "joined"), (2, "watchdog_clear")]
    stop = WheelCommand(3, 5, 0.0, 0.0, -1)
    assert kinds(5, [drive[0], drive[1], stop]) == [(3, "failsafe_stop")]
    assert kinds(6, [drive[0], drive[1], stop]) == []
    up[1] = False
    alive[2] = False
    fw[0].duplicates = 1
    assert sorted(kinds(7)) == [(1, "duplicate_id"), (2, "link_cut"), (3, "failed")]
    assert kinds(8) == []
    assert {k for k in EVENT_KINDS} == {"joined", "silent", "watchdog_stop", "watchdog_clear", "failsafe_stop",
                                        "failed", "link_cut", "duplicate_id"}


def test_mcap_without_the_package_is_refused_with_the_extra_to_install(monkeypatch, tmp_path):
    import importlib.util

    from sim_bridge.sil.views import mcap_log

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "mcap" else real(name, *a))
    with pytest.raises(ConfigError, match=r"mcap package is missing; pip install 'swarm-deploy\[view\]'"):
        mcap_log.check_mcap_available(tmp_path / "x.mcap")
    with pytest.raises(ConfigError, match="folder"):
        monkeypatch.undo()
        mcap_log.check_mcap_available(tmp_path / "missing" / "x.mcap")


@pytest.mark.slow
def test_swarm_sil_records_mcap_serves_the_live_view_and_writes_an_animation(tmp_path, capsys):
    """The whole rig (bridge process, 3 swarm-runtime processes): the files the options promise."""
    from PIL import Image

    from sim_bridge.sil.cli import sil_main

    mcap_path, gif = tmp_path / "sil.mcap", tmp_path / "sil.gif"
    code = sil_main(["--robots", "3", "--steps", "12", "--lockstep", "--port-base", str(free_port_base(3)),
                     "--live-view", "0", "--mcap", str(mcap_path), "--animation", str(gif)])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "swarm-sil: live view at http://127.0.0.1:" in out
    assert f"recording: {mcap_path}" in out and f"animation: {gif}" in out
    counts, _, messages, _ = _read(mcap_path)
    assert counts["/swarm/ground_truth"] == 13 and counts["/swarm/commands"] == 12
    assert [m["kind"] for _, m in messages["/swarm/events"]][:3] == ["joined"] * 3
    with Image.open(gif) as im:
        assert im.format == "GIF" and im.n_frames == 13
