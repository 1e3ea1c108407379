"""Connecting to Ray: a local one, or a cluster at an address, refused in one line when unreachable.

Ray is an optional extra (``pip install swarm-deploy[cluster]``); nothing imports it until a
command asks for it (``swarm-sweep``, ``swarm-train --ray``).  Two machines::

    head$   ray start --head --port 6379          # prints the address to give the others
    other$  ray start --address HEAD_IP:6379      # same virtual environment, same checkout path
    head$   swarm-sweep sweep.toml --out runs/sweep --ray HEAD_IP:6379   # or --ray auto
"""

from __future__ import annotations

import logging
import os
import socket
from typing import Any

from runtime.errors import ConfigError

__all__ = ["connect_ray", "REACH_TIMEOUT_S"]

log = logging.getLogger(__name__)

#: how long an address may take to answer before it counts as unreachable
REACH_TIMEOUT_S = 5.0


def _check_reachable(address: str) -> None:
    """A TCP connect to ``host:port`` (``ray://host:port`` too) within :data:`REACH_TIMEOUT_S`.

    Ray's own connect retries for a minute or more; a typo in an address should cost seconds.
    """
    target = address.removeprefix("ray://")
    host, sep, port_text = target.rpartition(":")
    if not sep or not port_text.isdigit() or not host:
        raise ConfigError(f"--ray {address!r}: give HOST:PORT (e.g. 10.0.0.5:6379), ray://HOST:PORT or auto")
    try:
        with socket.create_connection((host.strip("[]"), int(port_text)), timeout=REACH_TIMEOUT_S):
            pass
    except OSError as exc:
        raise ConfigError(
            f"--ray {address}: cannot reach a Ray cluster there ({exc.strerror or exc}); start one with "
            "'ray start --head' on that machine, or drop --ray ADDRESS for a local Ray"
        ) from None


def connect_ray(address: str | None, *, num_cpus: int | None = None) -> Any:
    """The ``ray`` module, initialised: a local Ray (``address`` None; ``num_cpus`` caps it) or the cluster."""
    try:
        import ray
    except ImportError:
        raise ConfigError("Ray is not installed; pip install 'swarm-deploy[cluster]' (or pip install ray)") from None
    if ray.is_initialized():
        return ray
    # Ray reports usage statistics to its vendor over the internet unless told not to; nothing this
    # project runs may send a packet off the machine unasked.  A user who wants them sets it to 1.
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if address is not None and address != "auto":
        _check_reachable(address)
    try:
        if address is None:
            # small object store: results are small dicts, and CI machines have little /dev/shm
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False,
                     object_store_memory=100 * 1024 * 1024)
        else:
            ray.init(address=address, log_to_driver=False)
    except ConnectionError as exc:
        raise ConfigError(f"--ray {address}: {' '.join(str(exc).split())}") from None
    log.info("Ray: %s, %s CPUs", address or "local", ray.cluster_resources().get("CPU", "?"))
    return ray
