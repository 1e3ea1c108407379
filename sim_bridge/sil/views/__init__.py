"""The views of a bridge run, with every firmware side: what they watch and how the commands take them.

The bridge hands each tick's snapshot to its observers (:mod:`.observe`): the live top view
(:mod:`.live_view`, ``--live-view``), the MCAP recording (:mod:`.mcap_log`, ``--mcap``) and the
ground-station feeds (:mod:`.ground_station`, ``--gcs``).  Here, one home for the options, so
``swarm-sim`` and ``swarm-sil`` read alike:

* :func:`add_view_options` adds ``--live-view``, ``--mcap`` and (where the command has the
  whole trajectory at the end: ``swarm-sil``) ``--animation`` to a parser;
* :func:`check_view_options` refuses, before anything starts, a malformed or busy
  ``--live-view`` address, an ``--mcap`` the machine cannot write (no ``mcap`` package, no
  folder), an ``--animation`` of an unknown kind (one-line :class:`ConfigError`);
* :func:`attach_views` (``swarm-sim``, in the bridge process) starts the live view, the
  recorder and the feeds as the bridge's observers;
* :func:`bridge_view_argv` is what ``swarm-sil`` hands its bridge process;
* :func:`write_run_animation` turns a bridge summary's trajectory into the animation.
"""

from __future__ import annotations

import argparse
import socket
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from runtime.errors import ConfigError

if TYPE_CHECKING:  # kept light: the command lines build their parsers from this module
    from sim_bridge.sil.views.observe import BridgeObservers

__all__ = ["add_view_options", "attach_views", "bridge_view_argv", "check_view_options", "write_run_animation"]


def add_view_options(parser: argparse.ArgumentParser, *, animation: bool) -> None:
    parser.add_argument("--live-view", metavar="[HOST:]PORT", default=None,
                        help="serve a live top view of the run at http://HOST:PORT/ (host default 127.0.0.1; "
                             "port 0: any free port); docs/seeing_runs.md")
    parser.add_argument("--mcap", type=Path, metavar="FILE", default=None,
                        help="record ground truth, wheel commands, per-robot events and D_T/n as MCAP "
                             "(Foxglove reads it; needs the mcap package, extra 'view')")
    if animation:
        parser.add_argument("--animation", type=Path, metavar="FILE.gif|mp4", default=None,
                            help="write the run's top view as an animation (GIF; MP4 needs ffmpeg)")


def check_view_options(*, live_view: str | None, mcap: Path | None, animation: Path | None = None,
                       pick_port: bool = False) -> str | None:
    """Refuse what cannot work (see the module docstring); returns ``--live-view`` as ``HOST:PORT``.

    ``pick_port``: a port 0 becomes a free port chosen now (``swarm-sil`` must tell its
    bridge process, and the user, one port).
    """
    from sim_bridge.sil.views.live_view import parse_live_view_address

    address = None
    if live_view is not None:
        host, port = parse_live_view_address(live_view)
        free = _probe_tcp_port(host, port)
        if pick_port:
            port = free
        address = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    if mcap is not None:
        from sim_bridge.sil.views.mcap_log import check_mcap_available

        check_mcap_available(mcap)
    if animation is not None:
        from sim_bridge.world.animation import check_animation_path

        check_animation_path(animation)
    return address


def _probe_tcp_port(host: str, port: int) -> int:
    """Bind ``host:port`` once (port 0: any free one) and close it: a busy port or a foreign host fails now."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError as exc:
            raise ConfigError(f"--live-view {host}:{port}: cannot listen there ({exc.strerror or exc}); "
                              "choose another port (0: any free one)") from None
        return int(sock.getsockname()[1])


def attach_views(observers: "BridgeObservers", *, run: dict[str, Any], live_view: str | None,
                 mcap: Path | None, gcs: Sequence[str] = (), origin: Any = None) -> str | None:
    """Start the live view, the MCAP recorder and the ground-station feeds as ``observers``; returns the URL.

    ``run``: the bridge's settings (``BridgeConfig.describe``); the URL is the live view's (or
    None).  On a failure whatever started is closed again.
    """
    from sim_bridge.sil.views.live_view import LiveView, parse_live_view_address

    url = None
    try:
        if live_view is not None:
            host, port = parse_live_view_address(live_view)
            heading = {k: run.get(k) for k in ("task", "n_robots", "mode", "faults")}
            url = observers.add(LiveView(host, port, run=heading).start()).url
        if mcap is not None:
            from sim_bridge.sil.views.mcap_log import McapRecorder

            observers.add(McapRecorder(mcap, run=run).start())
        if gcs:
            from sim_bridge.sil.views.ground_station import GroundStationFeed

            for address in gcs:
                observers.add(GroundStationFeed(address, int(run["n_robots"]), origin, observers.contract))
    except BaseException:
        observers.close()
        raise
    return url


def bridge_view_argv(live_view: str | None, mcap: Path | None) -> list[str]:
    """The ``swarm-sim`` options that give a bridge process the live view and the recording."""
    argv: list[str] = []
    if live_view is not None:
        argv += ["--live-view", live_view]
    if mcap is not None:
        argv += ["--mcap", str(Path(mcap).resolve())]
    return argv


def write_run_animation(summary: dict[str, Any], path: Path) -> Path:
    """The bridge summary's trajectory (tick 0 on) as an animation at ``path``."""
    from sim_bridge.world.animation import write_animation

    trajectory = summary.get("trajectory") or []
    if not trajectory:
        raise ConfigError("the run recorded no trajectory to animate")
    n = int(summary["n_robots"])
    series = [float(summary["initial_discrepancy_per_robot"])] + [float(d) / n for d in summary["total_discrepancy"]]
    title = (f"{summary['task']}, n={n}, {summary.get('mode', '')}, faults {summary.get('faults', 'none')}: "
             f"D_T/n {series[0]:.2f} -> {series[-1]:.2f}")
    return write_animation(trajectory, path, task=str(summary["task"]), title=title,
                           discrepancy_per_robot=series[: len(trajectory)])
