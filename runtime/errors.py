"""The toolkit's one exception tree.

Every package (runtime, sim_bridge, training, export) raises subclasses of
:class:`SwarmError`, so a command-line entry point can catch one type and print a
one-line message.  Each subclass that is about bad input also derives from
``ValueError`` so callers that only know the standard library still catch it.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Mapping
from typing import Any


class SwarmError(Exception):
    """Base of every error the toolkit raises on purpose."""


class ConfigError(SwarmError, ValueError):
    """A configuration value, preset, file or command-line argument is invalid."""


def check_known_keys(data: Mapping[str, Any] | Iterable[str], valid: Iterable[str], where: str) -> None:
    """Refuse the first key of ``data`` not in ``valid``, naming the closest valid key and all of them.

    ``where`` names the table for the message (``"learner"``, ``"fault profile"``, ...).
    """
    valid = list(valid)
    for key in data:
        if key not in valid:
            close = difflib.get_close_matches(str(key), valid, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ";"
            raise ConfigError(f"unknown {where} key {key!r}{hint} valid keys: {', '.join(valid)}")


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
