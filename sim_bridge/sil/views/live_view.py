"""The live top view of a bridge run: a web page served by the bridge process itself.

``swarm-sim --live-view [HOST:]PORT`` (and ``swarm-sil --live-view``, which hands it to its
bridge) serves, with the standard library's HTTP server in threads of its own:

* ``/`` -- one self-contained page (``live_view.html`` beside this module: a canvas, no
  script from elsewhere) drawing the robots with their headings and neighbour links, D_T/n
  over the ticks so far, and the latest per-robot events;
* ``/state.json?since=K`` -- the newest world state as JSON (robot poses, headings, status,
  neighbour links of :func:`sim_bridge.world.top_view.neighbour_links`, D_T/n, collisions,
  answered robots, the last events) and the D_T/n history from entry ``K`` on, so a page
  polling every tick downloads each tick's figure once.

:class:`LiveView` is a :class:`sim_bridge.sil.views.observe.TickObserver`: ``observe`` (called by the
bridge's loop) keeps a reference to the tick's frozen snapshot and appends one history entry;
turning that into JSON happens in the serving thread of each request, so however slow (or
many) the browsers, the bridge's pacing does not change.  The view is read-only: nothing a
browser sends reaches the bridge.  It listens on 127.0.0.1 unless told otherwise; another
host address is reachable from other machines, which a warning says once.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import threading
from collections import deque
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any
from urllib.parse import parse_qs, urlsplit

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError
from runtime.protocol import SIL_HOST
from sim_bridge.sil.views.observe import RobotEvent, TickSnapshot
from sim_bridge.world.top_view import neighbour_links

__all__ = ["LiveView", "parse_live_view_address", "LIVE_VIEW_HOST"]

log = logging.getLogger(__name__)

#: where the live view listens when ``--live-view`` names only a port
LIVE_VIEW_HOST = SIL_HOST
#: events the page lists (the newest)
_EVENTS_SHOWN = 30
#: a browser that stalls a request longer than this loses its connection (its thread ends)
_REQUEST_TIMEOUT_S = 10.0


def parse_live_view_address(text: str) -> tuple[str, int]:
    """``"[HOST:]PORT"`` -> ``(host, port)``; port 0 picks a free port.  A bad value is a :class:`ConfigError`."""
    host, sep, port_text = str(text).strip().rpartition(":")
    host = host.strip("[]") if sep else LIVE_VIEW_HOST
    if not port_text.isdigit() or not 0 <= int(port_text) <= 65535 or (sep and not host):
        raise ConfigError(f"--live-view takes [HOST:]PORT with a port 0..65535 (0: any free port), "
                          f"e.g. 8765 or 0.0.0.0:8765; got {text!r}")
    return host, int(port_text)


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class LiveView:
    """Serve the live top view of one run; ``start()`` binds (a busy port is a :class:`ConfigError`)."""

    def __init__(self, host: str, port: int, *, run: dict[str, Any], contract: Contract = CONTRACT_V1) -> None:
        """``run``: what the page's heading says (``task``, ``n_robots``, ``mode``, ``faults``)."""
        self.host = host
        self.port = port
        self.contract = contract
        self._run = dict(run)
        self._latest: TickSnapshot | None = None
        self._history: list[float] = []  # D_T/n of tick 0, 1, 2, ... (one entry per observed tick)
        self._history_ticks: list[int] = []
        self._events: deque[RobotEvent] = deque(maxlen=_EVENTS_SHOWN)
        self._ended: dict[str, Any] | None = None
        self._server: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None
        self._page = resources.files("sim_bridge.sil.views").joinpath("live_view.html").read_bytes()

    # ---- lifetime ------------------------------------------------------------------------------
    def start(self) -> "LiveView":
        view = self

        class Handler(_Handler):
            live_view = view

        try:
            self._server = ThreadingHTTPServer((self.host, self.port), Handler)
        except OSError as exc:
            raise ConfigError(f"cannot serve the live view on {self.host}:{self.port}: {exc.strerror or exc}; "
                              "choose another port (0: any free one)") from None
        self._server.daemon_threads = True
        self.port = self._server.server_address[1]
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="live-view", daemon=True)
        self._thread.start()
        if not _is_loopback(self.host):
            log.warning("the live view on %s:%d is reachable from other machines (it is read-only)", self.host, self.port)
        log.info("live view at %s", self.url)
        return self

    @property
    def url(self) -> str:
        host = self.host if self.host not in ("", "0.0.0.0", "::") else LIVE_VIEW_HOST
        return f"http://{f'[{host}]' if ':' in host else host}:{self.port}/"

    def close(self) -> None:
        """Stop serving (idempotent)."""
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def __enter__(self) -> "LiveView":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- the bridge's side (its thread: cheap) -------------------------------------------------
    def observe(self, snapshot: TickSnapshot) -> None:
        self._history_ticks.append(snapshot.tick)
        self._history.append(snapshot.discrepancy_per_robot)
        self._events.extend(snapshot.events)
        self._latest = snapshot  # one reference swap: the page reads whichever snapshot is newest

    def finish(self, summary: dict[str, Any]) -> None:
        self._ended = {"end_reason": summary.get("end_reason"), "steps": summary.get("steps")}

    # ---- the serving side (request threads) ----------------------------------------------------
    def state(self, since: int = 0) -> dict[str, Any]:
        """What ``/state.json?since=K`` answers (see the module docstring)."""
        snap = self._latest
        ticks, values = self._history_ticks[:], self._history[:]  # list copies: the bridge appends meanwhile
        count = min(len(ticks), len(values))
        since = max(0, min(since, count))
        state: dict[str, Any] = {
            **self._run, "body_radius_m": self.contract.body_diameter_m / 2, "tau_s": self.contract.tau_s,
            "tick": None, "robots": [], "links": [], "events": [e.as_dict() for e in list(self._events)],
            "history": {"from": since, "ticks": ticks[since:count], "values": [_finite(v) for v in values[since:count]]},
            "ended": self._ended,
        }
        if snap is None:
            return state
        links = neighbour_links(snap.poses, snap.alive & snap.link_up, snap.delivered, self.contract)
        state.update(
            tick=snap.tick, time_s=snap.time_s, discrepancy_per_robot=_finite(snap.discrepancy_per_robot),
            collisions=snap.collisions, answered=snap.answered, n_robots=snap.n_robots,
            links=[[i + 1, j + 1] for i, j in links],
            robots=[_robot(k, snap) for k in range(snap.n_robots)],
        )
        return state


def _robot(k: int, snap: TickSnapshot) -> dict[str, Any]:
    x, y, yaw = (float(v) for v in snap.poses[k])
    cmd = snap.commands[k]
    return {
        "id": k + 1, "x": x, "y": y, "yaw": yaw, "alive": bool(snap.alive[k]), "link_up": bool(snap.link_up[k]),
        "status": snap.statuses[k], "driven": cmd is not None or snap.tick == 0,  # a command drove it this tick
        "action": None if cmd is None else cmd.action,
        "linear_mps": None if cmd is None else cmd.linear_mps, "angular_radps": None if cmd is None else cmd.angular_radps,
    }


def _finite(value: float) -> float | None:
    return value if value == value and abs(value) != float("inf") else None


class _Handler(BaseHTTPRequestHandler):
    """GET ``/`` (the page) and ``/state.json``; nothing else."""

    live_view: LiveView
    timeout = _REQUEST_TIMEOUT_S
    server_version = "swarm-live-view"

    def do_GET(self) -> None:  # noqa: N802 (the standard library's name)
        url = urlsplit(self.path)
        if url.path in ("/", "/index.html"):
            self._send(200, "text/html; charset=utf-8", self.live_view._page)
        elif url.path == "/state.json":
            try:
                since = int(parse_qs(url.query).get("since", ["0"])[0])
            except ValueError:
                since = 0
            body = json.dumps(self.live_view.state(since), separators=(",", ":")).encode()
            self._send(200, "application/json", body)
        else:
            self._send(404, "text/plain; charset=utf-8", b"not found: the live view serves / and /state.json\n")

    def _send(self, code: int, content_type: str, body: bytes) -> None:
        try:
            self.send_response(code)
            self.send_header("Content-Type", content_type)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the browser went away

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (the standard library's name)
        log.debug("live view: %s", format % args)
