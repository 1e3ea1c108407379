"""The footprint report of a C export: flash, RAM, FLOPs per decision, time per decision."""

from __future__ import annotations

from dataclasses import dataclass

from runtime.contract import CONTRACT_V1, Contract
from export.c99.toolchain import DecisionTiming, M4FSize

__all__ = ["Footprint", "robot_state_bytes"]


def robot_state_bytes(contract: Contract = CONTRACT_V1) -> int:
    """sizeof(swarm_robot): the window (float32) plus two int32 (primed, previous action)."""
    return 4 * contract.history_k * contract.features_per_step + 4 + 4


@dataclass(frozen=True)
class Footprint:
    weights_format: str
    parameters: int
    weights_bytes: int  # the const weight arrays as embedded (int8 + scales, or float32)
    flops_per_decision: int  # the network, dense (see LstmQNetworkWeights.flops_per_decision)
    robot_bytes: int  # sizeof(swarm_robot): the only state, owned by the caller
    timing: DecisionTiming | None  # None: no host compiler
    m4f: M4FSize | None  # None: no arm-none-eabi-gcc

    def lines(self) -> list[str]:
        m4 = self.m4f.text() if self.m4f is not None else "Cortex-M4F: arm-none-eabi-gcc not found (apt install gcc-arm-none-eabi)"
        stack = f", stack {self.m4f.stack_bytes:,} B on a Cortex-M4F" if self.m4f is not None and self.m4f.stack_bytes else ""
        timing = self.timing.text() if self.timing is not None else "time per decision: not measured (no host C compiler)"
        return [
            f"footprint ({self.weights_format} weights, {self.parameters:,} parameters):",
            f"  flash: weights {self.weights_bytes:,} B as const arrays; {m4}",
            f"  RAM: {self.robot_bytes} B per robot (swarm_robot: window + previous action){stack}; no heap, "
            "no global that changes",
            f"  compute: {self.flops_per_decision:,} FLOP per decision ({self.flops_per_decision / 1e6:.3f} MFLOP, "
            "the network counted dense; the features add a few hundred)",
            f"  time: {timing}",
        ]

    def text(self) -> str:
        return "\n".join(self.lines())

    def to_dict(self) -> dict[str, object]:
        return {
            "weights_format": self.weights_format, "parameters": self.parameters, "weights_bytes": self.weights_bytes,
            "flops_per_decision": self.flops_per_decision, "robot_bytes": self.robot_bytes,
            "timing": self.timing.to_dict() if self.timing is not None else None,
            "cortex_m4f": self.m4f.to_dict() if self.m4f is not None else None,
        }
