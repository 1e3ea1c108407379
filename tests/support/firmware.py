"""The reference C firmware in tests: building it, probing its library, running stand-in robots.

* :func:`built` compiles a program of ``firmware/`` (cached; see
  :mod:`sim_bridge.sil.fitl.firmware_build`) or skips the test when this machine has no C compiler.
* :func:`probe` runs the library on a script of line commands (``swarm-fw-fuzz probe``) and
  returns what it sent and printed; :func:`replay` runs it on a list of inputs and returns, per
  input, what each did (the counters it moved, the command it acted on).
* :func:`standin_argv` is the command line of one stand-in robot process.
"""

from __future__ import annotations

import json
import struct
import subprocess
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import pytest

from runtime.cli_args import SIGNING_KEY_OPTION
from sim_bridge.sil.fitl.firmware_build import STANDIN, BuildTarget, build, compiler

__all__ = [
    "built",
    "config_text",
    "Probed",
    "probe",
    "Input",
    "datagram",
    "stream_bytes",
    "can_frame",
    "advance",
    "write_inputs",
    "Outcome",
    "replay",
    "standin_argv",
]


def built(target: BuildTarget = STANDIN) -> Path:
    """The program of ``target``, built (or from the cache); skips the test without a C compiler."""
    if compiler() is None:
        pytest.skip("no C compiler on this machine: the C firmware cannot be built")
    return build(target)


def config_text(robot_id: int = 1, transport: str = "mavlink", key: bytes | None = None, *, test_commands: bool = False,
                frames_on_demand: bool = False) -> str:
    """The CONFIG argument of ``swarm-fw-fuzz``."""
    parts = [f"robot={robot_id}", f"transport={transport}", f"key={key.hex() if key is not None else 'none'}",
             f"test={int(test_commands)}", f"demand={int(frames_on_demand)}"]
    return ",".join(parts)


@dataclass
class Probed:
    """What a probe script did: datagrams sent, CAN frames sent (id, data, fd), wheel settings, counters printed."""

    sent: list[bytes]
    can_sent: list[tuple[int, bytes, bool]]
    wheels: list[tuple[float, float]]
    counters: list[dict]
    reboots: int


def probe(program: Path, config: str, script: Sequence[str]) -> Probed:
    """Run ``swarm-fw-fuzz probe CONFIG`` on ``script`` (one command a line; see firmware/fuzz/fuzz_fw.c)."""
    done = subprocess.run([str(program), "probe", config], input="\n".join(script) + "\n", capture_output=True,
                          text=True, timeout=60, check=True)
    out = Probed([], [], [], [], 0)
    for line in done.stdout.splitlines():
        word, _, rest = line.partition(" ")
        if word == "tx":
            out.sent.append(bytes.fromhex(rest))
        elif word == "cantx":
            can_id, data, fd = rest.split(" ")
            out.can_sent.append((int(can_id, 16), bytes.fromhex(data), fd == "1"))
        elif word == "wheels":
            left, right = rest.split()
            out.wheels.append((float(left), float(right)))
        elif word == "counters":
            out.counters.append(json.loads(rest))
        elif word == "reboot":
            out.reboots += 1
    return out


@dataclass(frozen=True)
class Input:
    """One input of a replay or fuzz corpus: kind 0 datagram, 1 stream bytes, 2 CAN frame, 3 clocks, 4 monotonic clock."""

    kind: int
    data: bytes


def datagram(data: bytes) -> Input:
    return Input(0, bytes(data))


def stream_bytes(data: bytes) -> Input:
    return Input(1, bytes(data))


def can_frame(can_id: int, data: bytes, fd: bool = False) -> Input:
    return Input(2, struct.pack("<IB", can_id, int(fd)) + bytes(data))


def advance(ms: int, *, wall_clock: bool = True) -> Input:
    """The firmware's clocks advance by ``ms`` (``wall_clock=False``: its monotonic clock only)."""
    return Input(3 if wall_clock else 4, struct.pack("<I", ms))


def write_inputs(path: Path, inputs: Iterable[Input]) -> Path:
    with open(path, "wb") as f:
        for item in inputs:
            f.write(struct.pack("<BI", item.kind, len(item.data)) + item.data)
    return path


@dataclass(frozen=True)
class Outcome:
    """What one input did to the firmware: counter deltas and the command acted on, if any."""

    malformed: int
    rejected: int
    ignored: int
    commands: int
    heartbeats: int
    echoes: int
    dropped: int
    oversize: int
    over_budget: int
    command: tuple[float, float, int, int] | None  # linear_mps, angular_radps, action, seq


def replay(program: Path, config: str, inputs: Sequence[Input], folder: Path) -> list[Outcome]:
    """Every input in order through one firmware instance; one :class:`Outcome` each."""
    path = write_inputs(folder / "inputs.bin", inputs)
    done = subprocess.run([str(program), "replay", config, str(path)], capture_output=True, text=True, timeout=300,
                          check=True)
    outcomes = []
    for line in done.stdout.splitlines():
        f = line.split()
        numbers = [int(x) for x in f[:9]]
        command = (float(f[9]), float(f[10]), int(f[11]), int(f[12])) if len(f) > 9 else None
        outcomes.append(Outcome(*numbers, command))
    assert len(outcomes) == len(inputs), done.stderr
    return outcomes


def standin_argv(program: Path, robot_id: int, link: str, *, key_file: Path | None = None, physics: str | None = None,
                 fd: bool = False, test_commands: bool = False, log: Path | None = None) -> list[str]:
    """The command line of one stand-in robot (``swarm-fw-standin``; docs/firmware.md)."""
    argv = [str(program), "--robot-id", str(robot_id), "--link", link, "--die-with-parent"]
    if key_file is not None:
        argv += [SIGNING_KEY_OPTION, str(key_file)]
    if physics is not None:
        argv += ["--physics", physics]
    if fd:
        argv.append("--fd")
    if test_commands:
        argv.append("--test-commands")
    if log is not None:
        argv += ["--log", str(log)]
    return argv
