"""The toolkit's one exception tree.

Every package (runtime, sim_bridge, training, export) raises subclasses of
:class:`SwarmError`, so a command-line entry point can catch one type and print a
one-line message.  Each subclass that is about bad input also derives from
``ValueError`` so callers that only know the standard library still catch it.
"""

from __future__ import annotations


class SwarmError(Exception):
    """Base of every error the toolkit raises on purpose."""


class ConfigError(SwarmError, ValueError):
    """A configuration value, preset, file or command-line argument is invalid."""


class UnknownNameError(ConfigError, KeyError):
    """A name (task, preset, fault profile, link scheme, ...) is not registered.

    The message lists the valid names.
    """

    def __str__(self) -> str:  # KeyError would otherwise repr() the message
        return str(self.args[0]) if self.args else ""


class ContractError(SwarmError, ValueError):
    """Data does not follow the observation/action contract (shape, range, version)."""


class SimulationError(SwarmError, RuntimeError):
    """The twin could not do what was asked (e.g. no valid start configuration)."""
