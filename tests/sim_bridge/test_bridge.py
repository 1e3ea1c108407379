"""The SIL bridge in process: real sockets, scripted runtimes in threads (see scripted_runtime.py).

The suite with real ``swarm-runtime`` processes is ``hil_tests/``; these tests pin the
bridge's own behaviour fast: lockstep equals the in-process run, the radio relays exactly
the fault model's deliveries, silent robots hold still, the firmware timeout, signing.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from runtime.contract import CONTRACT_V1, readings_from_distances
from runtime.errors import ConfigError
from runtime.links import LinkError, open_link
from runtime.messages import RobotStatus, WheelCommand
from sim_bridge.sil.bridge import Bridge, BridgeConfig, link_plan, write_summary
from sim_bridge.world.episode import EpisodeMonitor
from sim_bridge.world.env import EnvConfig, SwarmEnv
from sim_bridge.world.faults import FaultProfile
from sim_bridge.sil.launcher import free_port_base
from tests.sim_bridge.scripted_runtime import LinearPolicy, ScriptedRuntime

KEY = bytes(range(32))


def _run(config: BridgeConfig, policy=None, *, runtimes: int | None = None, options: dict | None = None):
    """Run the bridge with scripted runtimes for robots 1..runtimes; returns (summary, runtimes)."""
    policy = policy or LinearPolicy(1)
    with Bridge(config) as bridge:
        count = config.n_robots if runtimes is None else runtimes
        rts = [
            ScriptedRuntime(config.plan.runtime_address(k), k, policy, lockstep=config.lockstep, **(options or {}).get(k, {}))
            for k in range(1, count + 1)
        ]
        for rt in rts:
            rt.start()
        for rt in rts:
            assert rt.ready.wait(5.0)
        try:
            summary = bridge.run()
        finally:
            for rt in rts:
                rt.stop()
    for rt in rts:
        assert rt.error is None, rt.error
    return summary, rts


def _config(link: str = "mavlink", **kw) -> BridgeConfig:
    n = kw.pop("n_robots", 4)
    base = free_port_base(n) if link == "mavlink" else int(np.random.default_rng().integers(30000, 40000))
    defaults = dict(task="dispersion", n_robots=n, link=link, port_base=base, lockstep=True, seed=5, max_steps=25,
                    join_timeout_s=10.0, stop_when_settled=False)
    defaults.update(kw)
    return BridgeConfig(**defaults)


def _in_process(config: BridgeConfig, policy, faults="none"):
    """The in-process reference: evaluate.run_test's loop without its settle rule."""
    from training.evaluate import EvalConfig, run_test

    cfg = EvalConfig(task=config.task, seed=config.seed, faults=faults, max_steps=config.max_steps,
                     settle_ticks=config.max_steps + 1)
    return run_test(policy, cfg, config.n_robots, 0, record=True)


# ---- the environment's velocity step ---------------------------------------------------------
def test_step_velocities_with_action_table_rows_moves_robots_exactly_as_step():
    profile = FaultProfile(name="t", reading_noise_std_m=0.01, message_loss_prob=0.2, robot_failure_prob=1.0,
                           robot_failure_tick_range=(3, 3))
    cfg = EnvConfig(task="aggregation", n_robots=5, max_steps=30, faults=profile, end_on_collision=False)
    table = np.asarray(CONTRACT_V1.action_table)
    rng = np.random.default_rng(0)
    with SwarmEnv(cfg) as a, SwarmEnv(cfg) as b:
        obs_a, _ = a.reset(seed=9)
        obs_b, _ = b.reset(seed=9)
        for _ in range(12):
            acts = rng.integers(0, 5, 5)
            obs_a, _, _, info_a = a.step(acts)
            obs_b, _, _, info_b = b.step_velocities(table[acts, 0], table[acts, 1], acts)
            np.testing.assert_array_equal(obs_a, obs_b)
            np.testing.assert_array_equal(info_a["poses"], info_b["poses"])
            np.testing.assert_array_equal(info_a["moved"], info_b["moved"])
            np.testing.assert_array_equal(info_a["collided"], info_b["collided"])


def test_step_velocities_freezes_a_failed_robot_whatever_it_is_commanded():
    profile = FaultProfile(name="t", robot_failure_prob=1.0, robot_failure_tick_range=(0, 0))
    with SwarmEnv(EnvConfig(task="dispersion", n_robots=3, faults=profile)) as env:
        env.reset(seed=1)
        dead = env.faults.episode.failed_robot
        before = env.sensing.poses.copy()
        _, _, _, info = env.step_velocities(np.full(3, 0.04), np.zeros(3))
        np.testing.assert_array_equal(info["poses"][dead], before[dead])
        assert not info["moved"][dead]
        assert info["moved"].sum() == 2


def test_sensing_holds_the_inputs_the_observation_was_built_from():
    with SwarmEnv(EnvConfig(task="chain", n_robots=4, faults="mild")) as env:
        obs, _ = env.reset(seed=3)
        for _ in range(3):
            obs, _, _, _ = env.step(np.array([1, 3, 0, 2]))
        s = env.sensing
        assert s.tick == env.tick == 3
        np.testing.assert_array_equal(readings_from_distances(s.distances_m), obs[:, -1, :8])
        assert not s.distances_m.flags.writeable and not s.delivered.flags.writeable


# ---- configuration -------------------------------------------------------------------------------
def test_link_plan_agrees_with_the_runtime_defaults():
    from runtime.protocol import sil_firmware_address  # what swarm-runtime uses without --firmware-link

    for link in ("mavlink", "can"):
        plan = link_plan(link)
        for robot_id in (1, 7, 50):
            assert plan.runtime_address(robot_id) == sil_firmware_address(link, robot_id, "runtime")
    assert link_plan("mavlink").bridge_address(3) == "mavlink:udpin:127.0.0.1:14603"
    assert link_plan("can:socketcan:vcan{id}").bridge_address(4) == "can:socketcan:vcan4"


@pytest.mark.parametrize(
    ("kw", "words"),
    [
        (dict(task="square_lattice", n_robots=7), "7 is prime"),
        (dict(n_robots=500), "2..200"),
        (dict(link="serial"), "valid: mavlink, can"),
        (dict(link="can", signing_key=b"short"), "must be 32 bytes"),
        (dict(cut_links=((9, 1),)), "robot id 1..4"),
        (dict(relay=False, lockstep=True), "lockstep needs the bridge as the radio"),
        (dict(relay=False, faults="mild"), "only the bridge's radio"),
    ],
)
def test_bad_bridge_configuration_is_one_clear_error(kw, words):
    base = dict(task="dispersion", n_robots=4)
    base.update(kw)
    with pytest.raises(ConfigError, match=words):
        BridgeConfig(**base)


def test_a_port_in_use_fails_when_the_bridge_opens_naming_the_port():
    cfg = _config(n_robots=3)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", cfg.port_base + 2))
        with pytest.raises(LinkError, match=str(cfg.port_base + 2)):
            Bridge(cfg).open()
    with Bridge(cfg):  # and nothing of the failed attempt is left bound
        pass


def test_the_fault_profile_is_resolved_once_in_the_config_and_the_bridge_never_loads_it_again(monkeypatch):
    import sim_bridge.sil.config
    import sim_bridge.world.env

    cfg = _config(n_robots=3, faults="mild")
    assert isinstance(cfg.faults, FaultProfile) and cfg.describe()["faults"] == "mild"

    def refuse(name):
        raise AssertionError(f"fault profile {name!r} loaded again")

    monkeypatch.setattr(sim_bridge.sil.config, "load_fault_profile", refuse)
    monkeypatch.setattr(sim_bridge.world.env, "load_fault_profile", refuse)
    with Bridge(cfg) as bridge:
        assert bridge.fault_profile is cfg.faults and bridge.env.config.faults is cfg.faults


# ---- lockstep -------------------------------------------------------------------------------------
@pytest.mark.parametrize("link", ["mavlink", "can"])
def test_lockstep_run_equals_the_in_process_run_tick_for_tick(link, tmp_path: Path):
    cfg = _config(link, seed=11)
    policy = LinearPolicy(4)
    summary, _ = _run(cfg, policy)
    ref = _in_process(cfg, policy)
    assert summary["steps"] == cfg.max_steps
    assert summary["actions"] == ref.actions
    np.testing.assert_array_equal(np.asarray(summary["trajectory"]), np.asarray(ref.trajectory))
    assert summary["final_discrepancy_per_robot"] == ref.final_discrepancy_per_robot
    assert len({a for tick in ref.actions for a in tick}) >= 2  # the policy really varies
    write_summary(tmp_path / "s.json", summary)
    assert (tmp_path / "s.json").stat().st_size > 0


def test_lockstep_relays_exactly_the_fault_models_deliveries_with_their_age(tmp_path: Path):
    profile = tmp_path / "lossy.toml"
    profile.write_text("message_loss_prob = 0.3\nmessage_latency_ticks = 1\n")
    cfg = _config(n_robots=5, faults=str(profile), max_steps=20)
    summary, rts = _run(cfg, LinearPolicy(2))
    # replay the episode in process with the bridge's own commands: the radio's verdicts per tick
    expected: set[tuple[int, int, int, float]] = set()
    table = np.asarray(CONTRACT_V1.action_table)
    with SwarmEnv(cfg.env_config()) as env:
        env.reset(seed=cfg.env_seed)
        for t in range(cfg.max_steps):
            s = env.sensing
            for i, j in zip(*np.nonzero(s.delivered)):
                expected.add((int(i) + 1, t, int(j) + 1, float(s.latency_ticks[i, j]) * CONTRACT_V1.tau_s))
            acts = np.asarray(summary["actions"][t])
            env.step_velocities(table[acts, 0], table[acts, 1], acts)
    got = {(rt.robot_id, tick, sender, round(age, 9)) for rt in rts for tick, sender, age in rt.received}
    assert got == {(r, t, j, round(a, 9)) for r, t, j, a in expected}
    radio = summary["radio"]
    assert 0.2 < radio["loss_fraction"] < 0.4
    assert radio["ages_ticks"] == {"1": radio["relayed"]}


def test_lockstep_with_pure_latency_equals_the_in_process_run(tmp_path: Path):
    profile = tmp_path / "late.toml"
    profile.write_text("message_latency_ticks = 1\n")
    cfg = _config(faults=str(profile), seed=2)
    policy = LinearPolicy(4)
    summary, _ = _run(cfg, policy)
    ref = _in_process(cfg, policy, faults=str(profile))
    assert summary["actions"] == ref.actions
    np.testing.assert_array_equal(np.asarray(summary["trajectory"]), np.asarray(ref.trajectory))


def test_a_silent_robot_holds_still_costs_one_timeout_and_the_others_carry_on():
    cfg = _config(n_robots=3, answer_timeout_s=0.3, max_steps=15)
    summary, _ = _run(cfg, LinearPolicy(4), options={3: {"mute_after_tick": 5}})
    traj = np.asarray(summary["trajectory"])
    assert np.array_equal(traj[5:, 2], np.repeat(traj[5:6, 2], len(traj) - 5, axis=0))
    assert np.abs(traj[-1, :2] - traj[5, :2]).max() > 0.01
    robot3 = summary["robots"][2]
    assert robot3["timeouts"] == 1 and robot3["missed_ticks"] == cfg.max_steps - 5
    assert summary["answered"][4:7] == [3, 2, 2]
    assert summary["wall_s"] < 15 * 0.3  # not one timeout per tick


def test_a_cut_link_carries_nothing_from_its_tick_and_the_robot_holds_still():
    cfg = _config(n_robots=3, cut_links=((2, 6),), answer_timeout_s=0.5, max_steps=14)
    summary, rts = _run(cfg, LinearPolicy(4))
    assert max(f.seq for f in rts[1].frames) == 5
    traj = np.asarray(summary["trajectory"])
    assert np.array_equal(traj[6:, 1], np.repeat(traj[6:7, 1], len(traj) - 6, axis=0))
    assert summary["answered"][6:] == [2] * (cfg.max_steps - 6)


def test_episode_monitor_counts_contact_onsets_and_settles_like_the_evaluation():
    m = EpisodeMonitor(settle_ticks=3, settle_distance_m=0.01)
    apart = np.array([[0.0, 0.0], [0.5, 0.0]])
    touching = np.array([[0.0, 0.0], [0.07, 0.0]])
    m.start(apart)
    assert not m.update(1, touching) and m.collisions == 1
    assert not m.update(2, touching) and m.collisions == 1  # still touching: one onset
    assert not m.update(3, apart)
    assert not m.update(4, touching) and m.collisions == 2
    assert not m.update(5, touching) and not m.update(6, touching)
    assert m.update(7, touching) and m.steps_to_end == 4


# ---- real time --------------------------------------------------------------------------------------
@pytest.mark.slow
def test_realtime_firmware_timeout_stops_the_wheels_half_a_second_after_the_last_command():
    cfg = _config(n_robots=2, lockstep=False, max_steps=12)
    forward = lambda window: 1  # noqa: E731  (always drive, so a stop is visible)
    summary, rts = _run(cfg, forward, options={2: {"mute_after_tick": 3}})
    traj = np.asarray(summary["trajectory"])
    step = CONTRACT_V1.action_table[1][0] * CONTRACT_V1.tau_s  # one tick of "forward"
    moved = np.linalg.norm(np.diff(traj[:, 1, :2], axis=0), axis=1)  # moved[k]: during tick k
    # its last command (frame 2) arrived during tick 2; the wheels turn on for 0.5 s, no longer
    assert moved[3] == pytest.approx(step)  # the firmware keeps driving while the watchdog runs
    assert moved[3:].sum() <= 0.5 / CONTRACT_V1.tau_s * step + 1e-9
    assert np.all(moved[6:] == 0.0)
    assert summary["robots"][1]["final_status"] == RobotStatus.STOPPED_BY_TIMEOUT.name
    assert any(f.status is RobotStatus.STOPPED_BY_TIMEOUT for f in rts[1].frames)
    assert np.linalg.norm(np.diff(traj[6:, 0, :2], axis=0), axis=1).sum() > step  # the other carries on


def _rogue(address: str, robot_id: int, stop: threading.Event, key: bytes | None) -> None:
    options = {"robot_id": robot_id, "role": "runtime"}
    if key is not None:
        options["signing_key"] = key
    with open_link(address, **options) as link:
        seq = 0
        while not stop.is_set():
            link.send(WheelCommand(robot_id=robot_id, seq=seq, linear_mps=0.04, angular_radps=0.0, action=1))
            seq += 1
            time.sleep(0.01)


@pytest.mark.slow
@pytest.mark.parametrize("signed", [True, False])
def test_with_signing_unsigned_and_forged_commands_move_no_robot(signed):
    cfg = _config(n_robots=2, lockstep=False, max_steps=6, join_timeout_s=0.0, signing_key=KEY if signed else None)
    stop = threading.Event()
    with Bridge(cfg) as bridge:
        address = cfg.plan.runtime_address(1)
        rogues = [threading.Thread(target=_rogue, args=(address, 1, stop, key)) for key in (None, bytes(32))]
        for r in rogues:
            r.start()
        try:
            summary = bridge.run()
        finally:
            stop.set()
            for r in rogues:
                r.join(5)
    traj = np.asarray(summary["trajectory"])
    moved = float(np.abs(traj[-1, 0, :2] - traj[0, 0, :2]).max())
    if signed:
        assert moved == 0.0
        assert summary["robots"][0]["link"]["rejected"] > 0
        assert summary["robots"][0]["commands"] == 0
    else:  # the control: without signing the same rogue drives the robot
        assert moved > 0.01
    assert np.array_equal(traj[-1, 1], traj[0, 1])
    assert math.isfinite(summary["final_discrepancy_per_robot"])
