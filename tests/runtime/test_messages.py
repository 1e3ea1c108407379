"""The link records refuse what no transport should carry, with messages that say what is valid."""

from __future__ import annotations

import math

import pytest

from runtime.messages import (
    HEARTBEAT_ROLES,
    MAX_ROBOT_ID,
    Heartbeat,
    MessageError,
    NeighbourState,
    Role,
    RobotStatus,
    SensorFrame,
    WheelCommand,
)

READINGS = (0.1,) * 8
POSE = (0.0, 0.0, 0.0)


def sensor(**changes: object) -> SensorFrame:
    fields = dict(robot_id=1, seq=0, time_s=0.0, readings_m=READINGS, pose=POSE)
    fields.update(changes)
    return SensorFrame(**fields)  # type: ignore[arg-type]


def neighbour(**changes: object) -> NeighbourState:
    fields = dict(robot_id=1, seq=0, time_s=0.0, pose=POSE, readings_m=READINGS)
    fields.update(changes)
    return NeighbourState(**fields)  # type: ignore[arg-type]


def wheel(**changes: object) -> WheelCommand:
    fields = dict(robot_id=1, seq=0, linear_mps=0.0, angular_radps=0.0)
    fields.update(changes)
    return WheelCommand(**fields)  # type: ignore[arg-type]


def heartbeat(**changes: object) -> Heartbeat:
    fields = dict(robot_id=1, seq=0)
    fields.update(changes)
    return Heartbeat(**fields)  # type: ignore[arg-type]


MAKERS = [sensor, neighbour, wheel, heartbeat]


@pytest.mark.parametrize("make", MAKERS, ids=lambda m: m.__name__)
@pytest.mark.parametrize("robot_id", [0, MAX_ROBOT_ID + 1, -1, 3.0, True])
def test_robot_ids_outside_1_to_250_are_refused(make, robot_id) -> None:
    with pytest.raises(MessageError, match=r"robot_id must be an integer in 1\.\.250"):
        make(robot_id=robot_id)


@pytest.mark.parametrize("make", MAKERS, ids=lambda m: m.__name__)
def test_robot_ids_1_and_250_are_valid(make) -> None:
    assert make(robot_id=1).robot_id == 1
    assert make(robot_id=MAX_ROBOT_ID).robot_id == MAX_ROBOT_ID


@pytest.mark.parametrize("make", MAKERS, ids=lambda m: m.__name__)
@pytest.mark.parametrize("seq", [-1, 1 << 32])
def test_seq_must_fit_32_bits(make, seq) -> None:
    with pytest.raises(MessageError, match="seq must be an integer in 0..4294967295"):
        make(seq=seq)


@pytest.mark.parametrize(
    "make, field, value",
    [
        (sensor, "time_s", math.nan),
        (sensor, "time_s", math.inf),
        (neighbour, "time_s", math.nan),
        (wheel, "linear_mps", math.nan),
        (wheel, "angular_radps", math.inf),
    ],
)
def test_non_finite_numbers_are_refused(make, field, value) -> None:
    with pytest.raises(MessageError, match=f"{field} must be a finite number"):
        make(**{field: value})


@pytest.mark.parametrize("make", [sensor, neighbour], ids=lambda m: m.__name__)
@pytest.mark.parametrize("index", [0, 1, 2])
def test_nan_in_a_pose_is_refused(make, index) -> None:
    pose = [0.0, 0.0, 0.0]
    pose[index] = math.nan
    with pytest.raises(MessageError, match=r"pose\.(x_m|y_m|yaw_rad) must be a finite number"):
        make(pose=tuple(pose))


@pytest.mark.parametrize("make", [sensor, neighbour], ids=lambda m: m.__name__)
def test_poses_outside_their_limits_are_refused(make) -> None:
    with pytest.raises(MessageError, match=r"pose\.x_m must be within"):
        make(pose=(1e5, 0.0, 0.0))
    with pytest.raises(MessageError, match=r"pose\.yaw_rad must be within"):
        make(pose=(0.0, 0.0, 13.0))
    with pytest.raises(MessageError, match=r"pose must be \(x_m, y_m, yaw_rad\)"):
        make(pose=(0.0, 0.0))


@pytest.mark.parametrize("make", [sensor, neighbour], ids=lambda m: m.__name__)
@pytest.mark.parametrize("count", [0, 7, 9])
def test_readings_must_be_eight(make, count) -> None:
    with pytest.raises(MessageError, match=f"readings must hold 8 distances; got {count}"):
        make(readings_m=(0.1,) * count)


@pytest.mark.parametrize("make", [sensor, neighbour], ids=lambda m: m.__name__)
@pytest.mark.parametrize("bad", [-0.01, math.nan, -math.inf])
def test_negative_or_nan_distances_are_refused(make, bad) -> None:
    readings = list(READINGS)
    readings[5] = bad
    with pytest.raises(MessageError, match=r"readings\[5\] must be a distance >= 0 m or inf"):
        make(readings_m=tuple(readings))


@pytest.mark.parametrize("make", [sensor, neighbour], ids=lambda m: m.__name__)
def test_inf_means_nothing_seen_and_is_allowed(make) -> None:
    record = make(readings_m=(math.inf,) * 4 + (0.0, 0.2, 0.5, 3.0))
    assert record.readings_m[:4] == (math.inf,) * 4
    assert all(isinstance(d, float) for d in record.readings_m)


def test_wheel_command_limits_and_action_range() -> None:
    with pytest.raises(MessageError, match=r"linear_mps must be within \+-1\.0"):
        wheel(linear_mps=1.5)
    with pytest.raises(MessageError, match=r"angular_radps must be within \+-20\.0"):
        wheel(angular_radps=-21.0)
    with pytest.raises(MessageError, match=r"action must be -1 \(none\) or 0\.\.127"):
        wheel(action=128)
    with pytest.raises(MessageError, match=r"action must be -1"):
        wheel(action=-2)
    assert wheel().is_stop and not wheel(linear_mps=0.04).is_stop


def test_enum_fields_accept_values_and_list_valid_ones_when_wrong() -> None:
    assert sensor(status=2).status is RobotStatus.FAULT
    assert heartbeat(role=0).role is Role.FIRMWARE
    with pytest.raises(MessageError, match=r"status must be one of 0 \(OK\), 1 \(STOPPED_BY_TIMEOUT\)"):
        sensor(status=9)
    with pytest.raises(MessageError, match=r"role must be one of 0 \(FIRMWARE\), 1 \(RUNTIME\), 2 \(BRIDGE\)"):
        heartbeat(role=5)


def test_one_role_vocabulary_spelled_by_its_labels_and_only_senders_in_heartbeats() -> None:
    assert [r.label for r in Role] == ["firmware", "runtime", "bridge", "neighbour", "monitor"]
    assert all(Role.parse(r.label) is r and Role.parse(r) is r for r in Role)
    for wrong in ("pilot", "RUNTIME", 1, None):
        with pytest.raises(ValueError, match="firmware, runtime, bridge, neighbour, monitor"):
            Role.parse(wrong)
    assert [r for r in Role if not r.needs_robot_id] == [Role.BRIDGE, Role.MONITOR]
    assert HEARTBEAT_ROLES == (Role.FIRMWARE, Role.RUNTIME, Role.BRIDGE)
    for listener in (Role.NEIGHBOUR, Role.MONITOR):  # they listen; they send no Heartbeat of their own
        with pytest.raises(MessageError, match=r"role must be one of 0 \(FIRMWARE\), 1 \(RUNTIME\), 2 \(BRIDGE\)"):
            heartbeat(role=listener)


def test_sequences_are_normalised_to_float_tuples() -> None:
    record = sensor(readings_m=[0, 1, 2, 3, 4, 5, 6, 7], pose=[1, 2, 3])
    assert record.readings_m == (0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0)
    assert record.pose == (1.0, 2.0, 3.0)
    assert all(isinstance(v, float) for v in record.pose)


def test_message_error_is_a_value_error() -> None:
    with pytest.raises(ValueError):
        heartbeat(robot_id=0)
