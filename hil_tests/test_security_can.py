"""Attacks on the CAN links by a rogue process on a robot's bus, against real processes, and what each achieves.

Each attack runs inside a real-time ``swarm-sil --link can`` episode (one ``udp_multicast``
bus per robot, the bridge as every robot's firmware, one ``swarm-runtime`` per robot); the
rogue (:mod:`tests.support.can_rogue`) joins robot 1's bus as a plain python-can node.
The figures (per robot, over the same number of bridge ticks before and during the attack:
SensorFrames the runtime took, failsafe entries, restarts, ticks acted on the rogue's
frames, and the firmware link's received / malformed / rejected counts) are printed
(``pytest -s``).

* A rogue that sends each SensorFrame again under the genuine sender's next link sequence
  number used to have every following genuine frame refused as a duplicate (the runtime
  starved into its failsafe); now only exact repeats are refused.  Unauthenticated, a
  spoofer's own frames are still acted on (what plain CAN cannot prevent); with the swarm
  key they are refused.
* A rogue that slips forged first frames into every SensorFrame transfer used to destroy
  each one; now transfers are reassembled side by side and the forged ones are counted,
  with and without authentication.
* Authenticated: unauthenticated, forged and replayed frames are refused by the runtime and
  by the bridge, and a lockstep authenticated swarm equals the in-process run.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from runtime.protocol import CAN_UDP_GROUP
from tests.support import can_rogue
from tests.support.attacks import format_figures, run_attack
from tests.support.can_rogue import ROGUE_SEQ
from tests.support.keys import write_key_file

pytestmark = [pytest.mark.slow, pytest.mark.twin]

#: bridge ticks (0.2 s) of each measuring window, before and during an attack
WINDOW_TICKS = 15
#: a robot keeps at least this share of its SensorFrames during an attack (load on a shared
#: machine costs a few; the attacks reproduced here used to cost most or all of them)
KEPT_SHARE = 0.7
_NAMES = ("frames", "failsafe_entries", "restarts", "rogue_actions", "link_received", "link_malformed",
          "link_rejected")


#: the rogue runs as a script: ``-m tests.support.can_rogue`` would import all of tests.support first
_RUN_ROGUE = f"import runpy; runpy.run_path({str(Path(can_rogue.__file__))!r}, run_name='__main__')"


def _rogue(attack: str, authenticated: bool = False):
    def argv(ready: Path, base: int) -> list[str]:
        extra = ["--authenticated-bus"] if authenticated else []
        return [sys.executable, "-c", _RUN_ROGUE, attack, str(ready), CAN_UDP_GROUP, str(base + 1), "1", *extra]

    return argv


def _run(tmp_path, processes, used, model, attack: str, *, signed: bool, n_robots: int = 2):
    key = write_key_file(tmp_path / "swarm.key") if signed else None
    run = run_attack(tmp_path, processes, used, model, n_robots, _rogue(attack, signed), link="can", key_file=key,
                     rogue_seq_from=ROGUE_SEQ, window_ticks=WINDOW_TICKS, rogue_start_s=10.0)
    figures = run.window.figures()
    print("\n" + format_figures(f"{attack}, {'authenticated' if signed else 'unauthenticated'} CAN, "
                                f"{n_robots}-robot swarm-sil, rogue on robot 1's bus", figures, _NAMES))
    print("  rogue: " + json.dumps(run.rogue_said) + f"  ok: {run.report.ok}")
    assert run.report.ok, run.report.crashed
    return run, figures


def _assert_kept_their_frames(figures: dict) -> None:
    for k, f in figures.items():
        assert f["frames_before"] >= WINDOW_TICKS // 2, f"robot {k} was not running before the attack: {f}"
        assert f["frames_during"] >= KEPT_SHARE * f["frames_before"], f"robot {k} lost its SensorFrames: {f}"
        assert f["failsafe_entries_during"] == 0, f"robot {k} went to failsafe during the attack: {f}"


# ---- next link sequence number --------------------------------------------------------------------
def test_a_rogue_taking_the_next_link_sequence_no_longer_locks_the_genuine_frames_out(
        varied_model, processes, used, tmp_path):
    run, figures = _run(tmp_path, processes, used, varied_model, "next-seq-copy", signed=False)
    assert run.rogue_said.get("forged_records", 0) >= WINDOW_TICKS, "the rogue took the next number of each frame"
    _assert_kept_their_frames(figures)
    first = figures[1]
    assert first["link_rejected_during"] <= 2, f"genuine frames were refused as duplicates: {first}"
    assert first["link_received_during"] >= 2 * KEPT_SHARE * first["frames_before"], \
        f"the link should have taken the genuine frames and the rogue's copies: {first}"


def test_unauthenticated_a_spoofers_own_frames_are_still_acted_on_but_lock_no_genuine_frame_out(
        varied_model, processes, used, tmp_path):
    # what plain CAN cannot prevent: any node may send SensorFrames in robot 1's name
    run, figures = _run(tmp_path, processes, used, varied_model, "next-seq-ahead", signed=False)
    first = figures[1]
    assert run.rogue_said.get("forged_records", 0) >= WINDOW_TICKS
    assert first["rogue_actions_during"] > 0, f"the spoofer's frames reach the policy without authentication: {first}"
    assert first["link_rejected_during"] <= 2, f"genuine frames were refused as duplicates: {first}"
    assert first["failsafe_entries_during"] == 0, f"robot 1 starved: {first}"


def test_authenticated_a_spoofer_taking_the_next_link_sequence_achieves_nothing(
        varied_model, processes, used, tmp_path):
    run, figures = _run(tmp_path, processes, used, varied_model, "next-seq-ahead", signed=True)
    first = figures[1]
    sent = run.rogue_said.get("forged_records", 0)
    assert sent >= WINDOW_TICKS
    _assert_kept_their_frames(figures)
    assert first["rogue_actions_during"] == 0 and first["restarts_during"] == 0, f"the rogue was acted on: {first}"
    assert first["link_rejected_during"] >= WINDOW_TICKS // 2, f"the rogue's frames were not refused: {first}"


# ---- forged first frames inside genuine transfers ----------------------------------------------------
@pytest.mark.parametrize("signed", [False, True], ids=["unauthenticated", "authenticated"])
def test_forged_first_frames_slipped_into_every_transfer_cost_no_sensor_frame(
        varied_model, processes, used, tmp_path, signed):
    run, figures = _run(tmp_path, processes, used, varied_model, "jam", signed=signed)
    said = run.rogue_said
    assert said.get("genuine_transfers", 0) >= WINDOW_TICKS and said.get("interleaved", 0) >= WINDOW_TICKS // 3, \
        f"the rogue's forged first frames did not land inside the genuine transfers: {said}"
    _assert_kept_their_frames(figures)
    first = figures[1]
    assert first["link_malformed_during"] > 0, f"the forged frames were not counted: {first}"
    assert first["rogue_actions_during"] == 0


# ---- authenticated CAN: refusals at the runtime and at the bridge ---------------------------------------
def test_authenticated_unauthenticated_forged_and_replayed_frames_are_refused_by_the_runtime_and_the_bridge(
        varied_model, processes, used, tmp_path):
    run, figures = _run(tmp_path, processes, used, varied_model, "refused", signed=True)
    said = run.rogue_said
    assert min(said.get(k, 0) for k in ("unauthenticated", "forged", "replayed")) >= WINDOW_TICKS, said
    _assert_kept_their_frames(figures)
    first = figures[1]
    assert first["rogue_actions_during"] == 0 and first["restarts_during"] == 0, f"the rogue was acted on: {first}"
    # per genuine SensorFrame: an unauthenticated copy, a forged one, two replays
    assert first["link_rejected_during"] >= 2 * WINDOW_TICKS, f"the runtime did not refuse them: {first}"
    at_bridge = run.report.summary["robots"][0]["link"]
    print(f"  bridge, robot 1's link: {json.dumps(at_bridge)}")
    assert at_bridge["rejected"] >= 2 * WINDOW_TICKS, f"the bridge did not refuse the rogue's WheelCommands: {at_bridge}"


@pytest.mark.parametrize("n", [3])
def test_an_authenticated_can_swarm_runs_every_tick_and_equals_the_in_process_run(varied_model, used, tmp_path, n):
    import numpy as np

    from runtime.guard import GuardConfig
    from runtime.policy import OnnxPolicy
    from sim_bridge.sil.launcher import SilConfig, free_port_base, run_sil
    from training.evaluate import EvalConfig, run_test

    base = free_port_base(n)
    used.ports += [base + k for k in range(1, n + 1)]
    steps, seed = 20, 7
    report = run_sil(SilConfig(task="dispersion", n_robots=n, link="can", steps=steps, seed=seed, lockstep=True,
                               model=varied_model, port_base=base, signing_key_file=write_key_file(tmp_path / "k")))
    ref = run_test(OnnxPolicy(varied_model), EvalConfig(guard=GuardConfig(), task="dispersion", seed=seed,
                                                        max_steps=steps), n, 0, record=True)
    s = report.summary
    assert report.ok, report.crashed
    assert s["signing"] is True
    assert s["actions"] == ref.actions
    np.testing.assert_array_equal(np.asarray(s["trajectory"]), np.asarray(ref.trajectory))
    assert all(r.ticks == s["steps"] and r.rejected == 0 and r.malformed == 0 for r in report.robots)
