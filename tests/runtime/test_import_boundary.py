"""What a robot runs never imports the training stack: torch, pybullet, sim_bridge, training, export.

Each case runs in a fresh interpreter (the test process itself has imported torch) and
prints which of those packages ended up in ``sys.modules``.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

#: top-level packages a robot's process must never load
FORBIDDEN = ("torch", "pybullet", "sim_bridge", "training", "export")

#: case -> code run with the test policy's path in ``MODEL``
CASES = {
    "import runtime and its links": """
        import runtime, runtime.links
        """,
    "run an ONNX policy": """
        import numpy as np
        from runtime.contract import CONTRACT_V1
        from runtime.policy import OnnxPolicy
        OnnxPolicy(MODEL).act(np.zeros(CONTRACT_V1.window_shape, np.float32))
        """,
    "a control loop tick on CAN and MAVLink links": """
        import runtime, runtime.loop, runtime.cli
        from runtime.links import open_link
        from runtime.policy import OnnxPolicy
        from runtime.loop import RobotRuntime, RuntimeConfig
        from runtime.messages import SensorFrame
        link = open_link("can:virtual:torchless", robot_id=3)
        rt = RobotRuntime(RuntimeConfig(3, lockstep=True, lockstep_timeout_s=0.01), OnnxPolicy(MODEL), link)
        rt.handle(SensorFrame(3, 0, 0.0, (0.1,) * 8, (0.0, 0.0, 0.0)), 0.0)
        rt.poll(1.0)
        assert rt.stats.ticks == 1
        link.close()
        open_link("mavlink:udpin:127.0.0.1:0", robot_id=3).close()
        """,
}

_REPORT = """
import json, sys
print("LOADED", json.dumps(sorted({m.split(".")[0] for m in sys.modules} & set(FORBIDDEN))))
"""


@pytest.mark.parametrize("case", list(CASES))
def test_the_runtime_never_imports_the_training_stack(case, policy_model):
    code = f"MODEL = {str(policy_model)!r}\nFORBIDDEN = {FORBIDDEN!r}\n" + textwrap.dedent(CASES[case]) + _REPORT
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    loaded = [json.loads(line.removeprefix("LOADED ")) for line in out.stdout.splitlines() if line.startswith("LOADED ")]
    assert loaded == [[]], f"{case}: loaded {loaded}"
