"""Build the reference C firmware (``firmware/``) for this machine: the stand-in robot, the fuzzer.

The C library needs the MAVLink C headers of the ``swarm`` dialect.  They are generated here, at
build time, by pymavlink's own C generator (mavgen, the pymavlink the runtime runs with) from
``runtime/links/dialect/swarm.xml`` into the build folder -- never committed, never written by
hand; the protocol numbers the library uses come from ``firmware/include/swarm_generated.h``
(``scripts/gen_firmware_header.py``, committed and checked by a test).  ``firmware/Makefile``
does the same for people who build by hand (``make -C firmware``); :data:`LIBRARY_SOURCES` and
friends are the one list of sources (a test keeps the Makefile's in step).

Builds are cached in ``firmware/build/<target>-<digest>/``: the digest covers every source,
header, flag and the dialect XML, so a changed file gives a new build and an unchanged tree
reuses the last one (a second pytest run compiles nothing).  Only a C compiler (``cc``, or
``$CC``) is needed; :func:`compiler` says whether there is one.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import logging
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from runtime.errors import ConfigError

__all__ = [
    "FIRMWARE_DIR",
    "LIBRARY_SOURCES",
    "STANDIN_SOURCES",
    "FUZZ_SOURCES",
    "BuildTarget",
    "STANDIN",
    "FUZZ",
    "FUZZ_SANITIZED",
    "compiler",
    "generate_mavlink_headers",
    "build",
]

log = logging.getLogger(__name__)

#: the firmware's source tree
FIRMWARE_DIR = Path(__file__).resolve().parents[3] / "firmware"
#: the library: what goes on every robot (core, transports, SHA-256)
LIBRARY_SOURCES = ("src/fw_core.c", "src/fw_mavlink.c", "src/fw_can.c", "src/sha256.c")
#: the Linux stand-in robot: the library plus a HAL on sockets and the bridge's physics port
STANDIN_SOURCES = ("linux/standin.c", "linux/standin_links.c", "linux/physics_port.c", "linux/can_udp.c")
#: the fuzz and probe driver (runs the library on inputs from a generator or a file)
FUZZ_SOURCES = ("fuzz/fuzz_fw.c",)
#: the dialect the MAVLink C headers are generated from
DIALECT_XML = FIRMWARE_DIR.parent / "runtime" / "links" / "dialect" / "swarm.xml"
#: definitions swarm.xml includes, transitively (shipped inside pymavlink)
_INCLUDED_XML = ("common.xml", "standard.xml", "minimal.xml")
#: warnings are errors: the library is C99 and must build clean on every compiler a port uses
WARNINGS = ("-pedantic", "-Wall", "-Wextra", "-Werror", "-Wshadow", "-Wstrict-prototypes", "-Wmissing-prototypes")
_BUILD_TIMEOUT_S = 300.0


@dataclass(frozen=True)
class BuildTarget:
    """One program: its name, its sources besides the library, extra compiler flags, libraries."""

    name: str
    sources: tuple[str, ...]
    cflags: tuple[str, ...] = ("-O2", "-g")
    libs: tuple[str, ...] = ("-lm",)


#: the stand-in robot process (``swarm-fw-standin``, docs/firmware.md)
STANDIN = BuildTarget("swarm-fw-standin", STANDIN_SOURCES)
#: the fuzz / probe driver, optimised
FUZZ = BuildTarget("swarm-fw-fuzz", FUZZ_SOURCES)
#: the same under AddressSanitizer and UndefinedBehaviorSanitizer: any finding aborts
FUZZ_SANITIZED = BuildTarget(
    "swarm-fw-fuzz-asan", FUZZ_SOURCES,
    cflags=("-O1", "-g", "-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-fno-omit-frame-pointer"),
    libs=("-lm", "-fsanitize=address,undefined"),
)


def compiler() -> str | None:
    """The C compiler to use (``$CC``, else ``cc``, ``gcc`` or ``clang`` on the PATH), or None."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return name
    return None


def generate_mavlink_headers(out: Path) -> Path:
    """mavgen's C headers of the swarm dialect (MAVLink 2) into ``out``; returns ``out``.

    ``out/swarm/mavlink.h`` is what the library includes.  pymavlink's own message definitions
    (common.xml and what it includes) are copied beside swarm.xml, as for the Python module.
    """
    import pymavlink
    from pymavlink.generator import mavgen, mavparse

    definitions = Path(pymavlink.__file__).resolve().parent / "dialects" / "v20"
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        shutil.copy(DIALECT_XML, work / DIALECT_XML.name)
        for name in _INCLUDED_XML:
            shutil.copy(definitions / name, work / name)
        opts = mavgen.Opts(str(out), wire_protocol=mavparse.PROTOCOL_2_0, language="C", validate=True)
        chatter = io.StringIO()
        with contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter):
            ok = mavgen.mavgen(opts, [str(work / DIALECT_XML.name)])
    if ok is False or not (out / "swarm" / "mavlink.h").exists():
        raise ConfigError(f"mavgen could not generate the MAVLink C headers from {DIALECT_XML}: {chatter.getvalue()[-500:]}")
    return out


def _digest(target: BuildTarget, cc: str) -> str:
    h = hashlib.sha256()
    h.update(repr((target, cc)).encode())
    files = sorted(p for p in FIRMWARE_DIR.rglob("*") if p.suffix in (".c", ".h") and "build" not in p.parts)
    for path in [*files, DIALECT_XML]:
        h.update(str(path.relative_to(FIRMWARE_DIR.parent)).encode())
        h.update(path.read_bytes())
    import pymavlink

    h.update(str(getattr(pymavlink, "__version__", "")).encode())
    return h.hexdigest()[:16]


def build(target: BuildTarget = STANDIN, *, build_root: Path | None = None) -> Path:
    """Compile ``target`` (cached, see the module docstring) and return the program's path.

    Raises :class:`~runtime.errors.ConfigError` with the compiler's complaint when there is no
    compiler or the build fails.
    """
    cc = compiler()
    if cc is None:
        raise ConfigError("no C compiler found (set $CC, or install gcc): the C firmware cannot be built")
    root = build_root if build_root is not None else FIRMWARE_DIR / "build"
    folder = root / f"{target.name}-{_digest(target, cc)}"
    program = folder / target.name
    if program.exists():
        return program
    root.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}-", dir=root))
    try:
        headers = generate_mavlink_headers(staging / "mavlink")
        argv = [
            cc, "-std=c99", *WARNINGS, *target.cflags, "-D_POSIX_C_SOURCE=200809L",
            "-I", str(FIRMWARE_DIR / "include"), "-I", str(FIRMWARE_DIR / "src"),
            # the generated library is not ours to warn about: a system include
            "-isystem", str(headers),
            *(str(FIRMWARE_DIR / s) for s in (*LIBRARY_SOURCES, *target.sources)),
            "-o", str(staging / target.name), *target.libs,
        ]
        log.info("building %s: %s", target.name, " ".join(argv))
        done = subprocess.run(argv, capture_output=True, text=True, timeout=_BUILD_TIMEOUT_S)
        if done.returncode != 0:
            raise ConfigError(f"building the C firmware ({target.name}) failed:\n{done.stderr[-4000:]}")
        try:
            staging.rename(folder)  # atomic: a concurrent build of the same digest wins or loses whole
        except OSError:
            if not program.exists():
                raise
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    return program
