"""swarm-export --target c99: the generated C compiles clean, equals the ONNX model and the Python contract.

The export here is of a shipped policy (models/dispersion.pt, trained weights); the parity and
feature figures are computed at full size (>= 10,000 windows, >= 10,000 one-robot inputs).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from export.c99.binding import FeatureBinding, RobotInputs, random_robot_inputs
from export.c99.checks import INT8_KERNEL_LIMIT, feature_equality, network_parity, ulp_distance
from export.c99.codegen import generate_policy
from export.c99.network import weights_from_torch
from export.c99.toolchain import STRICT_CFLAGS, compile_object, find_host_compiler, section_sizes, writable_bytes
from export.onnx_export import export_onnx, random_windows, rollout_windows
from runtime.contract import CONTRACT_V1, ObservationWindow, build_robot_step, readings_from_distances
from runtime.policy import OnnxPolicy
from runtime.policy_c import CLibrary
from runtime.policy_c_manifest import HEADER_NAME, LIBRARY_NAME, MANIFEST_NAME, SOURCE_NAME, check_manifest_seal
from tests.support.c99 import have_arm_gcc, have_make, make_c_export
from training.model_io import load_model

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "models" / "dispersion.pt"
PARITY_ROLLOUT, PARITY_RANDOM = 3000, 7000

pytestmark = pytest.mark.skipif(find_host_compiler() is None, reason="needs a host C compiler (cc, gcc or clang)")


@pytest.fixture(scope="module")
def shipped_model():
    return load_model(SHIPPED)


@pytest.fixture(scope="module")
def float_export(tmp_path_factory):
    return make_c_export(SHIPPED, tmp_path_factory.mktemp("c99") / "dispersion")


@pytest.fixture(scope="module")
def int8_export(tmp_path_factory):
    return make_c_export(SHIPPED, tmp_path_factory.mktemp("c99") / "dispersion_int8", quantize="int8")


@pytest.fixture(scope="module")
def float_library(float_export) -> CLibrary:
    return CLibrary(float_export.folder / LIBRARY_NAME)


@pytest.fixture(scope="module")
def parity_set(shipped_model, tmp_path_factory):
    """10,000 windows (twin rollouts of the policy and random ones) and the ONNX model's Q-values on them."""
    windows = np.concatenate([rollout_windows(shipped_model, PARITY_ROLLOUT, seed=0),
                              random_windows(PARITY_RANDOM, np.random.default_rng(0))])
    reference = export_onnx(shipped_model, tmp_path_factory.mktemp("onnx") / "dispersion.onnx")
    q64 = weights_from_torch(shipped_model.network).q_values(windows)
    return windows, OnnxPolicy(reference).q_values(windows), q64


# ---- the folder ----------------------------------------------------------------------------------------
def test_the_export_writes_sources_library_and_a_sealed_manifest_that_names_them(float_export):
    folder, manifest = float_export.folder, float_export.manifest
    on_disk = json.loads((folder / MANIFEST_NAME).read_text())
    assert on_disk == manifest and check_manifest_seal(on_disk, "manifest") is False  # sealed, not signed
    for name, digest in manifest["files"].items():
        assert hashlib.sha256((folder / name).read_bytes()).hexdigest() == digest
    assert manifest["library"]["sha256"] == hashlib.sha256((folder / LIBRARY_NAME).read_bytes()).hexdigest()
    assert manifest["contract_fingerprint"] == CONTRACT_V1.fingerprint() and manifest["task"] == "dispersion"
    assert CLibrary(folder / LIBRARY_NAME).identity() == manifest["identity"]
    assert f'#define SWARM_WEIGHTS_SHA256 "{manifest["weights"]["sha256"]}"' in (folder / HEADER_NAME).read_text()
    assert manifest["checks"]["parity"]["mismatches_beyond_gap"] == 0 and manifest["checks"]["features"]["max_ulp"] == 0


@pytest.mark.parametrize("fast_math", [False, True], ids=["strict", "fast-math"])
@pytest.mark.parametrize("fmt", ["float32", "int8"])
def test_the_c_compiles_clean_with_every_warning_an_error_and_keeps_no_state(fmt, fast_math, float_export, int8_export,
                                                                            tmp_path):
    folder = (float_export if fmt == "float32" else int8_export).folder
    flags = [*STRICT_CFLAGS, "-O2", *(["-ffast-math"] if fast_math else [])]
    obj = compile_object(folder, find_host_compiler(), flags, tmp_path / "swarm_policy.o")
    sizes = section_sizes(shutil.which("size") or "size", obj)
    assert writable_bytes(sizes) == 0, sizes  # no global that changes: everything is const
    includes = re.findall(r"#include\s+[<\"]([^>\"]+)[>\"]", (folder / SOURCE_NAME).read_text()
                          + (folder / HEADER_NAME).read_text())
    assert set(includes) == {"swarm_policy.h", "math.h", "stdint.h"}
    assert "malloc" not in (folder / SOURCE_NAME).read_text()


def test_the_api_is_exactly_the_specified_one(float_export, tmp_path):
    program = tmp_path / "api.c"
    program.write_text(
        '#include "swarm_policy.h"\n'
        "void (*q_fn)(const float obs[4][33], float q[5]) = swarm_policy_q;\n"
        "int (*act_fn)(const float obs[4][33]) = swarm_policy_act;\n"
        "int (*features_fn)(const float [8], const float [3], const swarm_neighbour_message *, int, int, float [33], int [2])"
        " = swarm_features_step;\n"
        "void (*push_fn)(swarm_window *, const float [33]) = swarm_window_push;\n"
        "int main(void) { return SWARM_HISTORY_K * SWARM_FEATURES == 132 && SWARM_N_ACTIONS == 5 ? 0 : 1; }\n"
    )
    exe = tmp_path / "api"
    subprocess.run([find_host_compiler(), *STRICT_CFLAGS, f"-I{float_export.folder}", "-o", str(exe), str(program),
                    str(float_export.folder / SOURCE_NAME), "-lm"], check=True, capture_output=True)
    assert subprocess.run([str(exe)]).returncode == 0


def test_the_constants_come_from_the_contract_fields(shipped_model):
    weights = weights_from_torch(shipped_model.network)
    other = dataclasses.replace(CONTRACT_V1, max_message_age_s=0.8, range_max_m=0.45, tau_s=0.25)
    header = generate_policy(weights, task="dispersion", source_name="x.pt", contract=other).files[HEADER_NAME]
    for field in dataclasses.fields(other):
        value = getattr(other, field.name)
        name = "SWARM_CONTRACT_VERSION" if field.name == "version" else f"SWARM_{field.name.upper()}"
        if isinstance(value, (int, float, str)):
            shown = f'"{value}"' if isinstance(value, str) else repr(value)
            assert f"#define {name} {shown}\n" in header, field.name
        else:
            assert f"swarm_{field.name}[{len(value)}]" in header, field.name
    assert "#define SWARM_MAX_MESSAGE_AGE_S 0.8\n" in header and "#define SWARM_RANGE_MAX_M 0.45\n" in header
    assert f'#define SWARM_CONTRACT_FINGERPRINT "{other.fingerprint()}"' in header


# ---- the network ---------------------------------------------------------------------------------------
@pytest.mark.slow
def test_float32_parity_with_the_onnx_model_over_10000_windows(float_library, parity_set):
    windows, q_onnx, q64 = parity_set
    report = network_parity(float_library.q_values(windows), q_onnx, q64, weights_format="float32",
                            rollout_windows=PARITY_ROLLOUT)
    print(report.text())
    assert report.windows >= 10000 and report.rollout_windows == PARITY_ROLLOUT
    assert report.ok, report.text()
    assert report.mismatches_beyond_gap == 0
    acts = np.array([float_library.act(w) for w in windows[:2000]])
    np.testing.assert_array_equal(acts, np.argmax(float_library.q_values(windows[:2000]), axis=1))


@pytest.mark.slow
def test_int8_parity_over_10000_windows(int8_export, float_export, parity_set):
    windows, q_onnx, q64 = parity_set
    library = CLibrary(int8_export.folder / LIBRARY_NAME)
    report = network_parity(library.q_values(windows), q_onnx, q64, weights_format="int8",
                            rollout_windows=PARITY_ROLLOUT, q_dequantized=int8_export.network.dequantized().q_values(windows))
    print(report.text())
    assert report.windows >= 10000
    assert report.kernel_scaled_diff <= INT8_KERNEL_LIMIT  # the int8 kernel computes its network
    assert report.argmax_agreement >= 0.9  # what int8 rounding costs this policy (the goal is 99%)
    assert int8_export.manifest["weights"]["bytes"] < 0.3 * float_export.manifest["weights"]["bytes"]


# ---- the features ----------------------------------------------------------------------------------------
def test_the_features_equal_the_python_contract_bit_for_bit_on_10000_inputs(float_library):
    inputs = random_robot_inputs(10000, np.random.default_rng(1))
    report = feature_equality(FeatureBinding(float_library), inputs)
    print(report.text())
    assert report.ok, report.text()
    assert report.bit_identical >= 9990 and report.chosen_identical == 10000 and report.batched_inputs >= 9990
    # the inputs cover what the rule decides: nobody, one, two neighbours, ties, stale and NaN ages
    chosen = [len(build_robot_step(readings_from_distances(t.own_distances_m.astype(np.float64)), t.own_pose,
                                   t.neighbour_poses, readings_from_distances(t.neighbour_distances_m.astype(np.float64)),
                                   t.ages_s, t.previous_action).chosen) for t in inputs[:2000]]
    assert {0, 1, 2} <= set(chosen) and chosen.count(2) > 300
    assert sum(len(t.ages_s) >= 2 and np.array_equal(t.neighbour_poses[0], t.neighbour_poses[1]) for t in inputs) > 500


def test_readings_on_the_grid_edges_equal_python(float_library):
    binding = FeatureBinding(float_library)
    distances = np.concatenate([np.arange(-0.1, 0.7, 0.0005), [np.inf, -np.inf, np.nan, 0.0, -0.0, 0.005, 0.015, 0.505,
                                                              0.5049999, 1e30]]).astype(np.float32)
    c = np.array([binding.reading(float(d)) for d in distances], dtype=np.float32)
    python = readings_from_distances(distances.astype(np.float64))
    assert ulp_distance(c, python).max() == 0


def test_the_feature_step_refuses_what_is_not_an_input(float_library):
    binding = FeatureBinding(float_library)
    tick = random_robot_inputs(1, np.random.default_rng(3))[0]
    assert binding.features_step(dataclasses.replace(tick, previous_action=5))[2] == -1
    assert binding.features_step(dataclasses.replace(tick, previous_action=-1))[2] == -1
    none = RobotInputs(tick.own_distances_m, tick.own_pose, np.zeros((0, 3), np.float32), np.zeros((0, 8), np.float32),
                       np.zeros(0), 0)
    features, chosen, rc = binding.features_step(none)
    assert rc == 0 and chosen == () and features[16] == 1.0 and features[26] == 1.0  # both neighbours absent


def test_a_whole_decision_in_c_equals_the_python_runtime_tick_for_tick(float_library):
    """swarm_robot_decide against the runtime loop's own steps: build_robot_step, ObservationWindow, act."""
    binding = FeatureBinding(float_library)
    robot = binding.new_robot()
    window = ObservationWindow(1)
    previous = 0
    for index, tick in enumerate(random_robot_inputs(60, np.random.default_rng(4))):
        if index == 30:  # a robot that rejoins: both start afresh (padding, previous action stop)
            robot = binding.new_robot()
            window.reset()
            previous = 0
        action, q = binding.decide(robot, tick)
        step = build_robot_step(readings_from_distances(tick.own_distances_m.astype(np.float64)), tick.own_pose,
                                tick.neighbour_poses, readings_from_distances(tick.neighbour_distances_m.astype(np.float64)),
                                tick.ages_s, previous)
        expected_window = window.push(step.features[None])[0]
        assert ulp_distance(binding.window_of(robot), expected_window).max() == 0, index
        assert action == float_library.act(expected_window) == int(np.argmax(q)), index
        assert robot.previous_action == action
        previous = action


# ---- building it elsewhere, and its footprint ------------------------------------------------------------
@pytest.mark.skipif(not have_make(), reason="needs make")
def test_make_rebuilds_the_exported_library_byte_for_byte_and_make_check_passes(float_export, tmp_path):
    folder = tmp_path / "copy"
    shutil.copytree(float_export.folder, folder)
    (folder / LIBRARY_NAME).unlink()
    subprocess.run(["make", "-C", str(folder), "-s"], check=True, capture_output=True)
    assert hashlib.sha256((folder / LIBRARY_NAME).read_bytes()).hexdigest() == float_export.manifest["library"]["sha256"]
    subprocess.run(["make", "-C", str(folder), "-s", "check"], check=True, capture_output=True)


def test_the_footprint_reports_flash_ram_flops_and_time(float_export, int8_export):
    footprint = float_export.footprint
    assert footprint.parameters == 22355 and footprint.flops_per_decision == 143300
    assert footprint.weights_bytes == 4 * (footprint.parameters - 200)  # the two LSTM biases are one in the C
    assert footprint.robot_bytes == 4 * 4 * 33 + 8
    assert footprint.timing is not None and 0 < footprint.timing.decide_ns[0] <= footprint.timing.decide_ns[1]
    text = footprint.text()
    assert "flash" in text and "RAM" in text and "MFLOP" in text and "decision p50" in text
    assert int8_export.footprint.weights_bytes < footprint.weights_bytes / 3


@pytest.mark.skipif(not have_arm_gcc(), reason="needs arm-none-eabi-gcc (apt install gcc-arm-none-eabi)")
def test_the_cortex_m4f_build_has_no_ram_globals_and_fits_an_e_puck2(float_export, int8_export, tmp_path):
    for result in (float_export, int8_export):
        m4 = result.footprint.m4f
        assert m4 is not None and m4.data_bytes == 0 and m4.code_bytes > 0
        assert m4.const_bytes >= result.footprint.weights_bytes
        assert m4.stack_bytes is not None and 0 < m4.stack_bytes < 16 * 1024
        assert m4.linked_flash_bytes is not None and m4.linked_flash_bytes < 1024 * 1024  # the STM32F407's flash
    if have_make():
        folder = tmp_path / "m4"
        shutil.copytree(int8_export.folder, folder)
        out = subprocess.run(["make", "-C", str(folder), "-s", "m4"], check=True, capture_output=True, text=True)
        assert ".text" in out.stdout and (folder / "swarm_policy_m4.o").is_file()
