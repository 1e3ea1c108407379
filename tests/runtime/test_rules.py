"""Rule policies: the same window in and the same actions out as a learned policy, pure numpy."""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from runtime.contract import CONTRACT_V1, Action, build_step_features, readings_from_distances
from runtime.errors import ConfigError, UnknownNameError
from runtime.policies import open_policy
from runtime.rules import DispersionRule, load_rule, rule_names

NOTHING = (np.inf,) * 8


def window(neighbours=(), readings_m=NOTHING) -> np.ndarray:
    """A [4, 33] window (padded) for a robot at the origin heading +x with neighbours at (x, y)."""
    own = readings_from_distances(np.array([readings_m]))
    m = len(neighbours)
    poses = np.array([[[x, y, 0.0] for x, y in neighbours]]).reshape(1, m, 3)
    step = build_step_features(own, np.zeros((1, 3)), poses, np.zeros((1, m, 8)), np.zeros((1, m)), np.array([0]))
    return np.repeat(step, CONTRACT_V1.history_k, axis=0)


def polar(d: float, deg: float) -> tuple[float, float]:
    return d * math.cos(math.radians(deg)), d * math.sin(math.radians(deg))


@pytest.mark.parametrize(
    ("neighbour", "expected"),
    [
        (polar(0.20, 0), Action.BACKWARD),  # too close, ahead: back off
        (polar(0.20, 180), Action.FORWARD),  # too close, behind: drive off
        (polar(0.60, 0), Action.FORWARD),  # too far, ahead: approach
        (polar(0.35, 0), Action.STOP),  # at the task's distance
        (polar(0.20, 100), Action.ROTATE_CW),  # too close, left behind: turn the nose to the way out (front right)
        (polar(0.60, 60), Action.ROTATE_CCW),  # too far, front left: turn toward it
    ],
)
def test_dispersion_rule_keeps_the_nearest_neighbour_at_the_task_distance(neighbour, expected):
    assert load_rule("rule:dispersion").act(window([neighbour])) == expected


def test_every_rule_stops_when_nobody_is_heard_and_never_drives_into_a_close_reading():
    for name in rule_names():
        rule = load_rule(name)
        assert rule.act(window()) == Action.STOP, name
    # approaching a neighbour 1 m ahead, but the front sensor reads 1 cm: stop
    blocked = (0.01, *NOTHING[1:])
    assert load_rule("rule:dispersion").act(window([polar(1.0, 0)], blocked)) == Action.STOP
    assert load_rule("rule:aggregation").act(window([polar(1.0, 0), polar(1.0, 5)], blocked)) == Action.STOP


def test_aggregation_rule_heads_for_the_midpoint_and_stops_when_both_are_close():
    rule = load_rule("rule:aggregation")
    assert rule.act(window([polar(0.5, 10), polar(0.5, -10)])) == Action.FORWARD
    assert rule.act(window([polar(0.09, 90), polar(0.09, -90)])) == Action.STOP


def test_chain_rule_goes_between_two_neighbours_and_extends_the_end():
    rule = load_rule("rule:chain")
    # neighbours at (0.3, 0.1) and (-0.3, 0.1): I am between, 10 cm below their line; the target
    # (0.28 m from the nearest, on the line) is on my left -> turn toward it
    assert rule.act(window([(0.3, 0.1), (-0.3, 0.1)])) == Action.ROTATE_CCW
    # end of a chain, already in line and at 0.28 m from the nearest: stay
    assert rule.act(window([(0.28, 0.0), (0.56, 0.0)])) == Action.STOP


def test_rule_parameters_are_settable_from_the_name_and_bad_ones_are_refused():
    rule = load_rule("rule:dispersion:spacing_m=0.2,tolerance_m=0.005")
    assert rule.params == DispersionRule(spacing_m=0.2, tolerance_m=0.005)
    assert rule.path == "rule:dispersion:tolerance_m=0.005,spacing_m=0.2"
    assert rule.act(window([polar(0.2, 0)])) == Action.STOP
    with pytest.raises(UnknownNameError, match="rule:aggregation, rule:chain, rule:dispersion, rule:square_lattice"):
        load_rule("rule:flocking")
    with pytest.raises(ConfigError, match="did you mean 'spacing_m'"):
        load_rule("rule:chain:spacing=0.3")
    with pytest.raises(ConfigError, match="must be a number"):
        load_rule("rule:chain:spacing_m=far")
    with pytest.raises(ConfigError, match="cone_deg"):
        load_rule("rule:chain:cone_deg=95")


def test_rules_act_on_batches_like_one_window_at_a_time():
    rng = np.random.default_rng(4)
    windows = np.stack([window([polar(rng.uniform(0.1, 1.5), rng.uniform(-180, 180)) for _ in range(k % 3)]) for k in range(30)])
    for name in rule_names():
        rule = load_rule(name)
        assert rule.act_batch(windows).tolist() == [rule.act(w) for w in windows]


def test_the_runtime_loads_a_rule_by_name_without_torch_or_onnxruntime():
    code = textwrap.dedent(
        """
        import sys
        sys.modules["torch"] = None
        sys.modules["onnxruntime"] = None
        from runtime.links import open_link
        from runtime.loop import RobotRuntime, RuntimeConfig
        from runtime.messages import NeighbourState, SensorFrame, WheelCommand
        from runtime.policies import open_policy
        policy = open_policy("rule:dispersion")
        link = open_link("can:virtual:rules-no-torch", robot_id=3)
        rt = RobotRuntime(RuntimeConfig(3, lockstep=True, lockstep_timeout_s=0.01), policy, link)
        rt.handle(NeighbourState(4, 0, 0.0, (0.2, 0.0, 0.0), (float("inf"),) * 8), 0.0)
        rt.handle(SensorFrame(3, 0, 0.0, (float("inf"),) * 8, (0.0, 0.0, 0.0)), 0.0)
        rt.poll(1.0)
        assert rt.stats.ticks == 1
        link.close()
        print("OK", sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "onnxruntime", "pybullet") and sys.modules[m] is not None))
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "OK []" in out.stdout


def test_open_policy_names_the_valid_rules():
    with pytest.raises(UnknownNameError, match="rules: rule:aggregation"):
        open_policy("rule:nope")
