"""Compilers for the generated C: the host library, the strict-warning builds, the Cortex-M4F object.

The flags have one home here: the generated Makefile is rendered from them and the export
runs the very command the Makefile's default target runs, so ``make -C DIR`` rebuilds the
library swarm-export built, byte for byte, with the same compiler.

The Cortex-M4F figures come from ``arm-none-eabi-gcc`` (Debian's ``gcc-arm-none-eabi``) when
it is installed: the object's section sizes (``-ffunction-sections -fdata-sections``: code,
const data, and proof that nothing lands in ``.data``/``.bss``), the stack of the deepest
call chain of ``swarm_robot_decide`` (``-fcallgraph-info=su``; libm's own frames are not in
it), and the flash of a whole program that makes one decision, linked with newlib's libm,
minus the same program without the decision.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from runtime.errors import SwarmError
from runtime.policy_c_manifest import HEADER_NAME, LIBRARY_NAME, SOURCE_NAME

__all__ = [
    "HOST_CFLAGS",
    "LIBRARY_FLAGS",
    "STRICT_CFLAGS",
    "M4F_CFLAGS",
    "BuildError",
    "find_host_compiler",
    "find_arm_compiler",
    "compiler_version",
    "library_command",
    "build_library",
    "compile_object",
    "M4FSize",
    "m4f_size",
    "section_sizes",
    "sum_sections",
    "writable_bytes",
    "DecisionTiming",
    "time_decisions",
]

log = logging.getLogger(__name__)

#: the host library: for this machine's CPU (-march=native: AVX2/AVX-512 lanes for the accumulate
#: loops); no FMA contraction, so every CPU computes the same bits; -fno-trapping-math lets the
#: compiler vectorise the gate loop's clamps (values are IEEE either way)
HOST_CFLAGS = ("-std=c99", "-O3", "-march=native", "-ffp-contract=off", "-fno-trapping-math", "-Wall", "-Wextra",
               "-pedantic")
LIBRARY_FLAGS = ("-fPIC", "-shared")
STRICT_CFLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic")
M4F_CFLAGS = ("-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard", "-Os", "-std=c99",
              "-Wall", "-Wextra", "-pedantic", "-ffunction-sections", "-fdata-sections")
_COMPILE_TIMEOUT_S = 120.0


class BuildError(SwarmError):
    """A compiler refused the generated C (a defect of the generator, or a broken toolchain)."""


def find_host_compiler() -> str | None:
    """``$CC``, else cc, gcc or clang on the PATH."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return name
    return None


def find_arm_compiler() -> str | None:
    return shutil.which("arm-none-eabi-gcc")


def compiler_version(compiler: str) -> str:
    try:
        out = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return out.strip().splitlines()[0] if out.strip() else "unknown"


def _run(argv: list[str], cwd: Path, what: str) -> subprocess.CompletedProcess:
    try:
        done = subprocess.run(argv, cwd=cwd, capture_output=True, text=True, timeout=_COMPILE_TIMEOUT_S)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise BuildError(f"{what}: {' '.join(argv[:1])} failed to run ({exc})") from None
    if done.returncode != 0:
        text = (done.stderr or done.stdout).strip().splitlines()
        first = next((line for line in text if "error" in line), text[0] if text else f"exit {done.returncode}")
        raise BuildError(f"{what}: {' '.join(argv)} failed: {first}")
    return done


def library_command(compiler: str) -> list[str]:
    """What ``make`` runs in the folder (the Makefile's default target)."""
    return [compiler, *HOST_CFLAGS, *LIBRARY_FLAGS, "-o", LIBRARY_NAME, SOURCE_NAME, "-lm"]


def build_library(folder: Path, compiler: str) -> Path:
    """Build ``folder/libswarm_policy.so`` for this machine (in the folder, as make would)."""
    _run(library_command(compiler), folder, f"building {LIBRARY_NAME}")
    return folder / LIBRARY_NAME


def compile_object(folder: Path, compiler: str, flags: tuple[str, ...] | list[str], out: Path) -> Path:
    """Compile the folder's swarm_policy.c to the object ``out`` with ``flags`` (warnings as the flags say)."""
    _run([compiler, *flags, "-c", "-o", str(out), SOURCE_NAME], folder, f"compiling {SOURCE_NAME} ({' '.join(flags)})")
    return out


# ---- Cortex-M4F -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class M4FSize:
    """Bytes of the Cortex-M4F build (arm-none-eabi-gcc, M4F_CFLAGS)."""

    compiler: str
    code_bytes: int  # .text* of swarm_policy.o
    const_bytes: int  # .rodata* (the weights)
    data_bytes: int  # .data* + .bss* (0: no globals that change)
    stack_bytes: int | None  # deepest call chain of swarm_robot_decide, libm frames excluded
    linked_flash_bytes: int | None  # a program making one decision minus one that makes none (newlib libm included)

    def text(self) -> str:
        linked = f", {self.linked_flash_bytes:,} B flash linked with newlib's libm" if self.linked_flash_bytes else ""
        stack = f", stack {self.stack_bytes:,} B (deepest call chain, libm frames excluded)" if self.stack_bytes else ""
        return (f"Cortex-M4F ({self.compiler}, -mcpu=cortex-m4 -mfpu=fpv4-sp-d16 -mfloat-abi=hard -Os): "
                f"code {self.code_bytes:,} B + const data {self.const_bytes:,} B = {self.code_bytes + self.const_bytes:,} B "
                f"flash in swarm_policy.o, .data+.bss {self.data_bytes} B{linked}{stack}")

    def to_dict(self) -> dict[str, object]:
        return {"compiler": self.compiler, "code_bytes": self.code_bytes, "const_bytes": self.const_bytes,
                "data_bytes": self.data_bytes, "stack_bytes": self.stack_bytes,
                "linked_flash_bytes": self.linked_flash_bytes}


def section_sizes(size_tool: str, obj: Path) -> dict[str, int]:
    """``size -A``: bytes per section name."""
    out = subprocess.run([size_tool, "-A", str(obj)], capture_output=True, text=True, timeout=30, check=True).stdout
    sizes: dict[str, int] = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[1].isdigit() and parts[0].startswith("."):
            sizes[parts[0]] = sizes.get(parts[0], 0) + int(parts[1])
    return sizes


def sum_sections(sizes: dict[str, int], *prefixes: str) -> int:
    return sum(v for k, v in sizes.items() if any(k == p or k.startswith(p + ".") for p in prefixes))


def writable_bytes(sizes: dict[str, int]) -> int:
    """Bytes of .data and .bss sections: RAM a program writes (``.data.rel.ro``, const after relocation, is not)."""
    return sum(v for k, v in sizes.items()
               if (k in (".data", ".bss") or k.startswith((".data.", ".bss."))) and not k.startswith(".data.rel.ro"))


def _deepest_stack(ci_file: Path, root: str) -> int | None:
    """The largest sum of frame sizes along a call chain from ``root`` in a -fcallgraph-info=su file."""
    if not ci_file.is_file():
        return None
    text = ci_file.read_text(errors="replace")
    frames: dict[str, int] = {}
    for title, label in re.findall(r'node:\s*\{\s*title:\s*"([^"]+)"\s*label:\s*"([^"]*)"', text):
        found = re.search(r"(\d+) bytes \((?:static|dynamic)", label)
        frames[title] = int(found.group(1)) if found else 0
    calls: dict[str, list[str]] = {}
    for source, target in re.findall(r'edge:\s*\{\s*sourcename:\s*"([^"]+)"\s*targetname:\s*"([^"]+)"', text):
        calls.setdefault(source, []).append(target)
    roots = [t for t in frames if t == root or t.endswith(":" + root)]
    if not roots:
        return None

    def depth(node: str, seen: frozenset[str]) -> int:
        below = [depth(t, seen | {t}) for t in calls.get(node, []) if t not in seen]
        return frames.get(node, 0) + max(below, default=0)

    return depth(roots[0], frozenset(roots))


def _template_text(name: str) -> str:
    return resources.files("export.c99").joinpath("templates", name).read_text(encoding="utf-8")


def _linked_flash(compiler: str, size_tool: str, folder: Path, tmp: Path) -> int | None:
    """Flash of a minimal program making one decision, less the same program making none."""
    folder = folder.resolve()  # the compiler runs in a temporary folder
    program = tmp / "m4_main.c"
    program.write_text(_template_text("m4_main.c"), encoding="utf-8")
    totals = []
    for decide in ("1", "0"):
        elf = tmp / f"m4_{decide}.elf"
        argv = [compiler, *M4F_CFLAGS, f"-DSWARM_M4_DECIDE={decide}", f"-I{folder}", "--specs=nano.specs",
                "--specs=nosys.specs", "-Wl,--gc-sections", "-o", str(elf), str(program), str(folder / SOURCE_NAME), "-lm"]
        try:
            _run(argv, tmp, "linking a Cortex-M4F program")
        except BuildError as exc:
            log.info("no linked Cortex-M4F size: %s", exc)
            return None
        sizes = section_sizes(size_tool, elf)
        totals.append(sum_sections(sizes, ".text", ".rodata", ".data", ".ARM.exidx", ".init_array", ".fini_array"))
    return totals[0] - totals[1]


def m4f_size(folder: Path) -> M4FSize | None:
    """The Cortex-M4F figures, or None when arm-none-eabi-gcc is not installed."""
    compiler = find_arm_compiler()
    size_tool = shutil.which("arm-none-eabi-size")
    if compiler is None or size_tool is None:
        return None
    with tempfile.TemporaryDirectory(prefix="swarm-m4-") as tmp_name:
        tmp = Path(tmp_name)
        obj = tmp / "swarm_policy.o"
        shutil.copy(folder / SOURCE_NAME, tmp / SOURCE_NAME)
        shutil.copy(folder / HEADER_NAME, tmp / HEADER_NAME)
        compile_object(tmp, compiler, (*M4F_CFLAGS, "-fcallgraph-info=su"), obj)
        sizes = section_sizes(size_tool, obj)
        stack = _deepest_stack(tmp / "swarm_policy.ci", "swarm_robot_decide")
        linked = _linked_flash(compiler, size_tool, folder, tmp)
    return M4FSize(
        compiler=compiler_version(compiler),
        code_bytes=sum_sections(sizes, ".text"),
        const_bytes=sum_sections(sizes, ".rodata"),
        data_bytes=writable_bytes(sizes),
        stack_bytes=stack,
        linked_flash_bytes=linked,
    )


# ---- timing on this machine ------------------------------------------------------------------------
@dataclass(frozen=True)
class DecisionTiming:
    """Nanoseconds per call, measured in C (clock_gettime around each call) on one pinned core."""

    decisions: int
    messages: int
    decide_ns: tuple[float, float]  # p50, p99: swarm_robot_decide (features + window + network)
    features_ns: tuple[float, float]  # swarm_features_step
    network_ns: tuple[float, float]  # swarm_policy_act
    robot_bytes: int  # sizeof(swarm_robot)
    compiler: str
    flags: str

    def text(self) -> str:
        d, f, n = self.decide_ns, self.features_ns, self.network_ns
        return (f"on this machine ({self.compiler}, {self.flags}, one core, {self.messages} neighbour messages): "
                f"decision p50 {d[0] / 1000:.2f} us, p99 {d[1] / 1000:.2f} us "
                f"(features p50 {f[0] / 1000:.2f} us, network p50 {n[0] / 1000:.2f} us; {self.decisions} decisions)")

    def to_dict(self) -> dict[str, object]:
        return {"decisions": self.decisions, "messages": self.messages, "decide_ns": list(self.decide_ns),
                "features_ns": list(self.features_ns), "network_ns": list(self.network_ns),
                "robot_bytes": self.robot_bytes, "compiler": self.compiler, "flags": self.flags}


def time_decisions(folder: Path, compiler: str, *, decisions: int = 20000, messages: int = 6,
                   core: int | None = None) -> DecisionTiming:
    """Compile the timing program against the folder's sources and run it (pinned to ``core``)."""
    folder = folder.resolve()  # the compiler runs in a temporary folder
    with tempfile.TemporaryDirectory(prefix="swarm-bench-") as tmp_name:
        tmp = Path(tmp_name)
        program = tmp / "bench_main.c"
        program.write_text(_template_text("bench_main.c"), encoding="utf-8")
        exe = tmp / "bench"
        _run([compiler, *HOST_CFLAGS, f"-I{folder}", "-o", str(exe), str(program), str(folder / SOURCE_NAME), "-lm"],
             tmp, "building the timing program")

        def pin() -> None:
            if core is not None and hasattr(os, "sched_setaffinity"):
                os.sched_setaffinity(0, {core})

        done = subprocess.run([str(exe), str(decisions), str(messages)], capture_output=True, text=True, timeout=300,
                              preexec_fn=pin if core is not None else None)
        if done.returncode != 0:
            raise BuildError(f"the timing program failed: {done.stderr.strip()[:200]}")
    result = json.loads(done.stdout)
    return DecisionTiming(
        decisions=int(result["decisions"]), messages=int(result["messages"]),
        decide_ns=(result["decide_ns"][0], result["decide_ns"][1]),
        features_ns=(result["features_ns"][0], result["features_ns"][1]),
        network_ns=(result["network_ns"][0], result["network_ns"][1]),
        robot_bytes=int(result["robot_bytes"]), compiler=compiler_version(compiler), flags=" ".join(HOST_CFLAGS),
    )
