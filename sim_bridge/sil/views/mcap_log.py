"""An MCAP recording of a bridge run: ground truth, wheel commands, per-robot events, D_T/n.

``swarm-sim --mcap FILE`` (and ``swarm-sil --mcap FILE``, which hands it to its bridge)
writes one `MCAP <https://mcap.dev>`_ file with JSON-encoded channels, each with a JSON
schema, so the ``mcap`` Python package, the ``mcap`` CLI and Foxglove read it:

==========================  ======================  ===============================================
topic                       schema                  one message ...
==========================  ======================  ===============================================
``/swarm/ground_truth``     ``swarm.GroundTruth``   per tick (tick 0 included): every robot's x, y,
                                                    yaw, alive, link up, firmware status
``/swarm/commands``         ``swarm.WheelCommands`` per tick from tick 1: the command that drove
                                                    each robot (null fields: none did)
``/swarm/events``           ``swarm.RobotEvent``    per event (:data:`sim_bridge.sil.views.observe.EVENT_KINDS`)
``/swarm/discrepancy``      ``swarm.Discrepancy``   per tick: D_T, D_T/n, collisions, answered
``/swarm/scene``            ``foxglove.SceneUpdate`` per tick: robots as cylinders, headings as
                                                    arrows, neighbour links as lines (Foxglove's 3D panel)
==========================  ======================  ===============================================

Times: a message's ``log_time`` is the run's start (wall clock, when tick 0 was observed) plus
``tick x tau``, so a lockstep run plays back at the twin's own pace; ``publish_time`` is when the
bridge observed the tick.  Metadata records ``swarm-run`` (the run's settings) and, at the end,
``swarm-end`` (end reason, steps, final D_T/n).

:class:`McapRecorder` is a :class:`sim_bridge.sil.views.observe.TickObserver`: ``observe`` puts the
snapshot on a queue; a thread of its own encodes and writes, so the disk never holds the
bridge's pacing.  The file is written as the run goes (a killed run leaves a file without its
summary section, which mcap's non-seeking reader still reads); :meth:`McapRecorder.close`
writes the summary.  Needs the ``mcap`` package (the ``view`` extra).
"""

from __future__ import annotations

import importlib.util
import json
import logging
import math
import queue
import threading
import time
from pathlib import Path
from typing import Any, BinaryIO

from runtime.contract import CONTRACT_V1, Contract
from runtime.errors import ConfigError
from runtime.files import check_output_path
from sim_bridge.sil.views.observe import EVENT_KINDS, TickSnapshot
from sim_bridge.world.top_view import neighbour_links

__all__ = ["McapRecorder", "TOPICS", "check_mcap_available"]

log = logging.getLogger(__name__)

_FRAME = "world"  # the one coordinate frame: the twin's floor, metres, z up
_NUMBER_OR_NULL = {"type": ["number", "null"]}
_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}


def _object(title: str, properties: dict[str, Any]) -> dict[str, Any]:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "type": "object",
            "properties": properties}


def _array_of(properties: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": {"type": "object", "properties": properties}}


_TICK = {"tick": {"type": "integer"}, "time_s": {"type": "number", "description": "tick x tau, seconds"},
         "timestamp": _TIME}

#: topic -> (schema name, JSON schema) of every channel a recording has
TOPICS: dict[str, tuple[str, dict[str, Any]]] = {
    "/swarm/ground_truth": ("swarm.GroundTruth", _object("swarm.GroundTruth", {
        **_TICK, "frame_id": {"type": "string"},
        "robots": _array_of({"robot_id": {"type": "integer"}, "x_m": {"type": "number"}, "y_m": {"type": "number"},
                             "yaw_rad": {"type": "number"}, "alive": {"type": "boolean"},
                             "link_up": {"type": "boolean"}, "status": {"type": "string"}}),
    })),
    "/swarm/commands": ("swarm.WheelCommands", _object("swarm.WheelCommands", {
        **_TICK,
        "commands": _array_of({"robot_id": {"type": "integer"}, "answered": {"type": "boolean"},
                               "linear_mps": _NUMBER_OR_NULL, "angular_radps": _NUMBER_OR_NULL,
                               "action": {"type": ["integer", "null"]}}),
    })),
    "/swarm/events": ("swarm.RobotEvent", _object("swarm.RobotEvent", {
        **_TICK, "robot_id": {"type": "integer"}, "kind": {"type": "string", "enum": sorted(EVENT_KINDS)},
        "detail": {"type": "string"},
    })),
    "/swarm/discrepancy": ("swarm.Discrepancy", _object("swarm.Discrepancy", {
        **_TICK, "total_discrepancy": _NUMBER_OR_NULL, "discrepancy_per_robot": _NUMBER_OR_NULL,
        "collisions": {"type": "integer"}, "answered": {"type": "integer"}, "live": {"type": "integer"},
    })),
    "/swarm/scene": ("foxglove.SceneUpdate", _object("foxglove.SceneUpdate", {
        "deletions": {"type": "array"},
        "entities": _array_of({
            "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": _TIME,
            "frame_locked": {"type": "boolean"}, "metadata": {"type": "array"},
            "cylinders": _array_of({"pose": _POSE, "size": _VEC3, "bottom_scale": {"type": "number"},
                                    "top_scale": {"type": "number"}, "color": _COLOR}),
            "arrows": _array_of({"pose": _POSE, "shaft_length": {"type": "number"}, "shaft_diameter": {"type": "number"},
                                 "head_length": {"type": "number"}, "head_diameter": {"type": "number"},
                                 "color": _COLOR}),
            "lines": _array_of({"type": {"type": "integer"}, "pose": _POSE, "thickness": {"type": "number"},
                                "scale_invariant": {"type": "boolean"}, "points": {"type": "array", "items": _VEC3},
                                "color": _COLOR, "colors": {"type": "array"}, "indices": {"type": "array"}}),
            "texts": _array_of({"pose": _POSE, "billboard": {"type": "boolean"}, "font_size": {"type": "number"},
                                "scale_invariant": {"type": "boolean"}, "color": _COLOR, "text": {"type": "string"}}),
            "cubes": {"type": "array"}, "spheres": {"type": "array"}, "triangles": {"type": "array"},
            "models": {"type": "array"},
        }),
    })),
}

_LINE_LIST = 2  # foxglove.LineType: every pair of points is one segment
_STATUS_COLOUR = {"OK": (0.1, 0.1, 0.1, 1.0), "STOPPED_BY_TIMEOUT": (0.75, 0.22, 0.17, 1.0)}
_FAILED_COLOUR = (0.65, 0.65, 0.65, 1.0)
_CUT_COLOUR = (0.9, 0.49, 0.13, 1.0)


def check_mcap_available(path: str | Path) -> Path:
    """``path`` if a recording can be written there (the ``mcap`` package, the folder); else :class:`ConfigError`."""
    if importlib.util.find_spec("mcap") is None:
        raise ConfigError(f"--mcap {path}: the mcap package is missing; pip install 'swarm-deploy[view]'")
    return check_output_path(path)


class McapRecorder:
    """Record a run's snapshots into an MCAP file (see the module docstring)."""

    def __init__(self, path: str | Path, *, run: dict[str, Any], contract: Contract = CONTRACT_V1) -> None:
        self.path = check_mcap_available(path)
        self.contract = contract
        self._run = run
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._file: BinaryIO | None = None
        self._writer: Any = None
        self._channels: dict[str, int] = {}
        self._start_ns: int | None = None
        self.counts: dict[str, int] = dict.fromkeys(TOPICS, 0)

    # ---- lifetime ------------------------------------------------------------------------------
    def start(self) -> "McapRecorder":
        from mcap.writer import Writer

        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise ConfigError(f"cannot write --mcap {self.path}: {exc.strerror or exc}") from None
        self._writer = Writer(self._file)
        self._writer.start(profile="", library="swarm-deploy")
        for topic, (name, schema) in TOPICS.items():
            schema_id = self._writer.register_schema(name=name, encoding="jsonschema",
                                                     data=json.dumps(schema).encode())
            self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding="json",
                                                                  schema_id=schema_id)
        self._writer.add_metadata("swarm-run", {k: str(v) for k, v in self._run.items()})
        self._thread = threading.Thread(target=self._drain, name="mcap-recorder", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Write what is queued and the summary section; close the file (idempotent).  Raises a write error."""
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
            self._thread = None
        if self._writer is not None:
            try:
                self._writer.finish()
            finally:
                self._writer = None
                if self._file is not None:
                    self._file.close()
                    self._file = None
        if self._error is not None:
            error, self._error = self._error, None
            raise ConfigError(f"writing --mcap {self.path} failed: {error}") from error

    def __enter__(self) -> "McapRecorder":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- the bridge's side (its thread: a queue put) -------------------------------------------
    def observe(self, snapshot: TickSnapshot) -> None:
        self._queue.put(("tick", snapshot, time.time_ns()))

    def finish(self, summary: dict[str, Any]) -> None:
        self._queue.put(("end", summary, time.time_ns()))

    # ---- the writer thread ---------------------------------------------------------------------
    def _drain(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            if self._error is not None:
                continue  # keep draining so the bridge's puts never pile up
            kind, payload, observed_ns = item
            try:
                if kind == "tick":
                    self._write_tick(payload, observed_ns)
                else:
                    self._write_end(payload)
            except Exception as exc:  # reported by close(); the run goes on
                log.error("MCAP recording %s failed: %s", self.path, exc)
                self._error = exc

    def _add(self, topic: str, log_ns: int, publish_ns: int, message: dict[str, Any]) -> None:
        self._writer.add_message(channel_id=self._channels[topic], log_time=log_ns, publish_time=publish_ns,
                                 data=json.dumps(message, separators=(",", ":")).encode(),
                                 sequence=self.counts[topic])
        self.counts[topic] += 1

    def _write_tick(self, snap: TickSnapshot, observed_ns: int) -> None:
        if self._start_ns is None:
            self._start_ns = observed_ns - round(snap.time_s * 1e9)
        log_ns = self._start_ns + round(snap.time_s * 1e9)
        stamp = {"sec": log_ns // 1_000_000_000, "nsec": log_ns % 1_000_000_000}
        head = {"tick": snap.tick, "time_s": snap.time_s, "timestamp": stamp}
        robots = [
            {"robot_id": k + 1, "x_m": float(p[0]), "y_m": float(p[1]), "yaw_rad": float(p[2]),
             "alive": bool(snap.alive[k]), "link_up": bool(snap.link_up[k]), "status": snap.statuses[k]}
            for k, p in enumerate(snap.poses)
        ]
        self._add("/swarm/ground_truth", log_ns, observed_ns, {**head, "frame_id": _FRAME, "robots": robots})
        if snap.tick > 0:
            commands = [
                {"robot_id": k + 1, "answered": c is not None, "linear_mps": None if c is None else c.linear_mps,
                 "angular_radps": None if c is None else c.angular_radps, "action": None if c is None else c.action}
                for k, c in enumerate(snap.commands)
            ]
            self._add("/swarm/commands", log_ns, observed_ns, {**head, "commands": commands})
        for event in snap.events:
            self._add("/swarm/events", log_ns, observed_ns, {**head, **event.as_dict()})
        self._add("/swarm/discrepancy", log_ns, observed_ns, {
            **head, "total_discrepancy": _finite(snap.total_discrepancy),
            "discrepancy_per_robot": _finite(snap.discrepancy_per_robot), "collisions": snap.collisions,
            "answered": snap.answered, "live": int((snap.alive & snap.link_up).sum()),
        })
        self._add("/swarm/scene", log_ns, observed_ns, self._scene(snap, stamp))

    def _write_end(self, summary: dict[str, Any]) -> None:
        keys = ("end_reason", "steps", "settled", "initial_discrepancy_per_robot", "final_discrepancy_per_robot",
                "collisions", "wall_s")
        self._writer.add_metadata("swarm-end", {k: str(summary.get(k)) for k in keys})

    def _scene(self, snap: TickSnapshot, stamp: dict[str, int]) -> dict[str, Any]:
        """The tick as a ``foxglove.SceneUpdate``: one entity, replaced every tick."""
        c = self.contract
        height = 0.05
        cylinders, arrows, texts = [], [], []
        for k, (x, y, yaw) in enumerate(snap.poses.tolist()):
            colour = (_FAILED_COLOUR if not snap.alive[k] else _CUT_COLOUR if not snap.link_up[k]
                      else _STATUS_COLOUR.get(snap.statuses[k], _STATUS_COLOUR["STOPPED_BY_TIMEOUT"]))
            cylinders.append({"pose": _pose(x, y, height / 2, 0.0),
                              "size": {"x": c.body_diameter_m, "y": c.body_diameter_m, "z": height},
                              "bottom_scale": 1.0, "top_scale": 1.0, "color": _rgba(colour)})
            arrows.append({"pose": _pose(x, y, height + 0.005, yaw), "shaft_length": c.body_diameter_m * 0.6,
                           "shaft_diameter": 0.008, "head_length": 0.02, "head_diameter": 0.018,
                           "color": _rgba((0.75, 0.22, 0.17, 1.0))})
            texts.append({"pose": _pose(x, y, height + 0.04, 0.0), "billboard": True, "font_size": 14.0,
                          "scale_invariant": True, "color": _rgba((0.2, 0.2, 0.2, 1.0)), "text": str(k + 1)})
        points = []
        for i, j in neighbour_links(snap.poses, snap.alive & snap.link_up, snap.delivered, c):
            for m in (i, j):
                points.append({"x": float(snap.poses[m, 0]), "y": float(snap.poses[m, 1]), "z": height})
        lines = [{"type": _LINE_LIST, "pose": _pose(0.0, 0.0, 0.0, 0.0), "thickness": 0.006, "scale_invariant": False,
                  "points": points, "color": _rgba((0.18, 0.44, 0.71, 0.8)), "colors": [], "indices": []}]
        entity = {"timestamp": stamp, "frame_id": _FRAME, "id": "swarm", "lifetime": {"sec": 0, "nsec": 0},
                  "frame_locked": False, "metadata": [], "cylinders": cylinders, "arrows": arrows, "lines": lines,
                  "texts": texts, "cubes": [], "spheres": [], "triangles": [], "models": []}
        return {"deletions": [], "entities": [entity]}


def _pose(x: float, y: float, z: float, yaw: float) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": z},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}


def _rgba(colour: tuple[float, float, float, float]) -> dict[str, float]:
    r, g, b, a = colour
    return {"r": r, "g": g, "b": b, "a": a}


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None
