"""Faults in SIL: message loss and latency through the bridge's radio, a runtime killed, a
firmware link cut, a runtime restarted mid-run.  Real processes, real sockets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from tests.support.logs import read_jsonl

from runtime.contract import CONTRACT_V1
from runtime.policy import OnnxPolicy
from sim_bridge.sil.launcher import SilConfig, free_port_base, run_sil
from runtime.guard import GuardConfig
from training.evaluate import EvalConfig, run_test

pytestmark = [pytest.mark.twin, pytest.mark.slow]

TAU = CONTRACT_V1.tau_s


def _config(used, model: Path, n: int = 4, **kw) -> SilConfig:
    base = free_port_base(n)
    used.ports += [base + k for k in range(1, n + 1)]
    defaults = dict(task="dispersion", n_robots=n, steps=30, seed=3, lockstep=True, model=model, port_base=base,
                    stop_when_settled=False, answer_timeout_s=1.0)
    defaults.update(kw)
    return SilConfig(**defaults)


def _held_still_from(traj: np.ndarray, robot: int, tick: int) -> bool:
    return bool(np.all(traj[tick:, robot] == traj[tick, robot]))


def test_thirty_percent_neighbour_message_loss_is_applied_and_every_robot_keeps_acting(varied_model, used, tmp_path):
    profile = tmp_path / "loss30.toml"
    profile.write_text("message_loss_prob = 0.3\n")
    logs = tmp_path / "logs"
    report = run_sil(_config(used, varied_model, n=5, faults=str(profile), work_dir=logs, keep_logs=True))
    s = report.summary
    assert report.ok and s["steps"] == 30
    radio = s["radio"]
    assert 0.22 < radio["loss_fraction"] < 0.38  # 600 draws of p = 0.3
    assert radio["relayed"] == radio["delivered"]
    # what the runtimes heard is exactly what the radio relayed: the links themselves lost nothing
    heard = sum(read_jsonl(logs / f"robot{k}.jsonl")[-1]["stats"]["neighbour_states"] for k in range(1, 6))
    assert heard == radio["relayed"]
    assert all(r.ticks == 30 and r.dropped == 0 and r.lockstep_timeouts == 0 for r in report.robots)
    assert all(a == 5 for a in s["answered"])
    # a lost state leaves the previous one in use, in the runtime as in the training
    # environment, so lockstep SIL under loss equals the in-process run tick for tick
    ref = run_test(OnnxPolicy(varied_model), EvalConfig(guard=GuardConfig(), task="dispersion", seed=3, faults=str(profile), max_steps=30), 5, 0,
                   record=True)
    assert len(ref.actions) >= 10
    assert s["actions"][: len(ref.actions)] == ref.actions
    np.testing.assert_array_equal(np.asarray(s["trajectory"])[: len(ref.trajectory)], np.asarray(ref.trajectory))


def test_200_ms_latency_delivers_states_one_tick_old_and_matches_the_in_process_run(varied_model, used, tmp_path):
    profile = tmp_path / "late.toml"
    profile.write_text("message_latency_ticks = 1\n")  # 1 tick = 200 ms
    logs = tmp_path / "logs"
    config = _config(used, varied_model, faults=str(profile), work_dir=logs, keep_logs=True, stop_when_settled=True)
    report = run_sil(config)
    ref = run_test(OnnxPolicy(varied_model), EvalConfig(guard=GuardConfig(), task="dispersion", seed=3, faults=str(profile), max_steps=30), 4, 0, record=True)
    s = report.summary
    assert s["radio"]["ages_ticks"] == {"1": s["radio"]["relayed"]}
    ages = {n["age_s"] for line in read_jsonl(logs / "robot1.jsonl") if line.get("event") == "tick"
            for n in line["neighbours"]}
    assert ages == {round(TAU, 6)}
    assert s["actions"] == ref.actions
    np.testing.assert_array_equal(np.asarray(s["trajectory"]), np.asarray(ref.trajectory))


def test_a_killed_runtime_leaves_its_robot_still_and_the_others_carry_on(forward_model, used):
    report = run_sil(_config(used, forward_model, kill=((2, 5),), steps=20))
    s = report.summary
    assert report.ok, "a scheduled kill is not a crash"
    traj = np.asarray(s["trajectory"])
    killed_at = int(report.robots[1].events[0].split()[-1])
    assert killed_at >= 5
    assert _held_still_from(traj, 1, killed_at + 1)
    assert s["answered"][-1] == 3 and s["steps"] == 20
    others = np.delete(traj, 1, axis=1)
    assert np.all(np.linalg.norm(others[-1, :, :2] - others[killed_at + 1, :, :2], axis=1) > 0.0)
    assert report.robots[1].missed_ticks >= 20 - killed_at - 1


def test_a_cut_firmware_link_stops_its_wheels_within_half_a_second_and_the_others_carry_on(forward_model, used):
    config = _config(used, forward_model, n=3, lockstep=False, cut_links=((2, 6),), steps=16)
    report = run_sil(config)
    s = report.summary
    traj = np.asarray(s["trajectory"])
    step = np.linalg.norm(np.diff(traj[:, :, :2], axis=0), axis=2)  # [tick, robot]
    assert step[5, 1] > 0.0, "robot 2 was driving when its link was cut"
    # no command after tick 6 began: the firmware stops 0.5 s (2.5 ticks) after the last one at most
    stop_tick = 6 + int(np.ceil(0.5 / TAU))
    assert np.all(step[stop_tick:, 1] == 0.0)
    assert step[6:stop_tick, 1].sum() <= 0.5 / TAU * CONTRACT_V1.action_table[1][0] * TAU + 1e-9
    assert s["robots"][1]["final_status"] == "STOPPED_BY_TIMEOUT"
    moving = step[stop_tick:, [0, 2]].sum(axis=0)
    assert np.all(moving > 0.0), "the robots with intact links keep driving"


def test_a_restarted_runtime_rejoins_and_drives_its_robot_again(forward_model, used):
    # real time: the episode goes on while the new process starts, as on a robot
    report = run_sil(_config(used, forward_model, lockstep=False, kill=((3, 4),), restart=((3, 8),), steps=30))
    s = report.summary
    robot = report.robots[2]
    assert report.ok
    assert robot.processes == 2 and robot.events[0].startswith("killed") and robot.events[1].startswith("restarted")
    answered = s["answered"]
    assert min(answered[6:9]) == 3, "robot 3's wheels stopped while its runtime was dead"
    assert answered[-5:] == [4] * 5, "and it is driven again after the restart"
    traj = np.asarray(s["trajectory"])
    assert np.linalg.norm(traj[-1, 2, :2] - traj[-4, 2, :2]) > 0.0
