"""The per-robot runtime: the observation contract, links and the ONNX policy.

Importing this package never imports torch or pybullet: it is what a robot installs.
"""

from runtime.contract import CONTRACT_V1, Action, Contract, ObservationWindow, build_step_features, readings_from_distances
from runtime.errors import ConfigError, ContractError, SwarmError, UnknownNameError

__version__ = "0.1.0"

__all__ = [
    "CONTRACT_V1",
    "Action",
    "Contract",
    "ObservationWindow",
    "build_step_features",
    "readings_from_distances",
    "ConfigError",
    "ContractError",
    "SwarmError",
    "UnknownNameError",
    "__version__",
]
