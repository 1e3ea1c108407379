"""A small in-process runtime that follows the SIL protocol, for the bridge's own tests.

It is not ``runtime.loop``: it is the protocol written down once more, as simply as
possible, so the bridge can be tested without the deployed runtime (and so a bridge
defect cannot hide behind a matching runtime defect).  Lockstep: on SensorFrame(t) send
NeighbourState(t); on the round marker Heartbeat(t, BRIDGE) act and send
WheelCommand(t).  Real time: act on every SensorFrame after a short wait for neighbours.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from runtime.contract import CONTRACT_V1, Action, ObservationWindow, build_step_features, readings_from_distances
from runtime.links import open_link
from runtime.messages import Heartbeat, NeighbourState, Role, SensorFrame, WheelCommand

Policy = Callable[[np.ndarray], int]  # window [4, 33] -> action


class LinearPolicy:
    """A fixed random linear Q-function: deterministic, cheap, varied actions."""

    def __init__(self, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        k, f = CONTRACT_V1.window_shape
        self.weights = rng.normal(size=(k * f, CONTRACT_V1.n_actions)).astype(np.float32)

    def q_values(self, windows: np.ndarray) -> np.ndarray:
        w = np.asarray(windows, dtype=np.float32).reshape(len(windows), -1)
        return w @ self.weights

    def __call__(self, window: np.ndarray) -> int:
        return int(np.argmax(self.q_values(window[None])[0]))


class ScriptedRuntime(threading.Thread):
    """One robot's runtime on ``address`` (the runtime side of its firmware link)."""

    def __init__(
        self,
        address: str,
        robot_id: int,
        policy: Policy,
        *,
        lockstep: bool = True,
        signing_key: bytes | None = None,
        mute_after_tick: int | None = None,
        neighbour_wait_s: float = 0.03,
    ) -> None:
        super().__init__(daemon=True, name=f"scripted-runtime-{robot_id}")
        self.address = address
        self.robot_id = robot_id
        self.policy = policy
        self.lockstep = lockstep
        self.signing_key = signing_key
        self.mute_after_tick = mute_after_tick
        self.neighbour_wait_s = neighbour_wait_s
        self.stop_event = threading.Event()
        self.ready = threading.Event()
        self.received: list[tuple[int, int, float]] = []  # (my tick, sender id, age_s)
        self.actions: dict[int, int] = {}
        self.frames: list[SensorFrame] = []
        self.error: BaseException | None = None

    def stop(self) -> None:
        self.stop_event.set()
        self.join(5.0)

    def run(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # surfaced by the test
            self.error = exc
            self.ready.set()

    def _run(self) -> None:
        options = {"robot_id": self.robot_id, "role": "runtime"}
        if self.signing_key is not None:
            options["signing_key"] = self.signing_key
        with open_link(self.address, **options) as link:
            window = ObservationWindow(1)
            prev = Action.STOP
            frame: SensorFrame | None = None
            states: dict[int, NeighbourState] = {}
            hello_at = 0.0
            self.ready.set()
            acted_on = -1
            frame_at = 0.0
            while not self.stop_event.is_set():
                now = time.monotonic()
                if frame is None and now - hello_at > 0.2:
                    link.send(Heartbeat(robot_id=self.robot_id, seq=0, role=Role.RUNTIME))
                    hello_at = now
                record = link.recv(0.01)
                if isinstance(record, SensorFrame):
                    frame, frame_at = record, time.monotonic()
                    self.frames.append(record)
                    if self.mute_after_tick is not None and record.seq >= self.mute_after_tick:
                        continue
                    link.send(NeighbourState(robot_id=self.robot_id, seq=record.seq, time_s=record.time_s,
                                             pose=record.pose, readings_m=record.readings_m))
                elif isinstance(record, NeighbourState):
                    states[record.robot_id] = record
                act_now = False
                if frame is not None and acted_on != frame.seq:
                    if self.mute_after_tick is not None and frame.seq >= self.mute_after_tick:
                        act_now = False
                    elif self.lockstep:
                        act_now = (
                            isinstance(record, Heartbeat) and record.role == Role.BRIDGE and record.seq == frame.seq
                        )
                    else:
                        act_now = time.monotonic() - frame_at >= self.neighbour_wait_s
                if not act_now:
                    continue
                assert frame is not None
                acted_on = frame.seq
                ages = np.array([frame.time_s - s.time_s for s in states.values()], dtype=np.float64)
                for sender, age in zip(states, ages):
                    self.received.append((frame.seq, sender, float(age)))
                m = len(states)
                nb_pose = np.array([s.pose for s in states.values()], dtype=np.float64).reshape(1, m, 3)
                nb_read = readings_from_distances(
                    np.array([s.readings_m for s in states.values()], dtype=np.float64).reshape(1, m, 8)
                )
                step = build_step_features(
                    readings_from_distances(np.array([frame.readings_m])), np.array([frame.pose]),
                    nb_pose, nb_read, ages.reshape(1, m), np.array([prev]),
                )
                action = self.policy(window.push(step)[0])
                v, w = CONTRACT_V1.action_table[action]
                link.send(WheelCommand(robot_id=self.robot_id, seq=frame.seq, linear_mps=v, angular_radps=w,
                                       action=action))
                self.actions[frame.seq] = action
                prev = action
                if self.lockstep:
                    states = {}  # lockstep: every round brings the states of its tick
