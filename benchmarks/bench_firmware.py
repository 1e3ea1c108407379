"""The reference C firmware's figures: code size, watchdog, fuzzing, and swarms where every robot runs it.

Sections (``--only NAME``, several allowed; default all):

* ``size``: the library built for a Cortex-M4F with ``arm-none-eabi-gcc -Os`` (Debian's
  gcc-arm-none-eabi): text/data/bss of each library object, and of three linked images
  (MAVLink only, CAN only, both) with HAL stubs, newlib-nano and ``--gc-sections``; beside the
  policy's C99 export footprint (docs/c99_export.md) when ``swarm-export --target c99`` is here;
* ``watchdog``: one stand-in robot (``swarm-fw-standin``) gets WheelCommands at 5 Hz for 1 s,
  then none, ``--runs`` times; per run, how long after the last command the firmware stopped the
  wheels (its own log, CLOCK_MONOTONIC, the clock Python's ``time.monotonic`` reads) and after
  the last send; the protocol's bound is 0.5 s + one tick;
* ``fuzz``: ``--fuzz`` inputs (1,000,000 by default) through the C parsers under
  AddressSanitizer + UndefinedBehaviorSanitizer, in six classes: MAVLink signed with only
  unsigned and forged input (nothing may be acted on), MAVLink signed with genuine input and
  mutations, MAVLink unsigned (datagrams and a serial stream), CAN classic authenticated with
  only unauthenticated and forged input (nothing acted on), CAN classic and CAN FD plain;
  crashes (any sanitizer finding aborts the driver) and inputs that left no count;
* ``sil``: dispersion with 7 robots, real time, the shipped policy, seeds ``--seeds``: every
  robot the C firmware (``swarm-sil --firmware c``) against the Python-emulated firmware
  (``swarm-sil``), both with the twin as the radio, final D_T/n of each and the relative
  difference of their means (the goal: within 10 %), and the lockstep emulated run as the
  deterministic reference.

Usage::

    python benchmarks/bench_firmware.py
    python benchmarks/bench_firmware.py --only size --only watchdog
    python benchmarks/bench_firmware.py --only fuzz --fuzz 1000000
    python benchmarks/bench_firmware.py --only sil --seeds 0,1,2
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_bridge.sil.fitl.firmware_build import FIRMWARE_DIR, FUZZ_SANITIZED, LIBRARY_SOURCES, STANDIN, build  # noqa: E402

TAU_S = 0.2
WATCHDOG_S = 0.5


def _load() -> str:
    try:
        return "load average %.2f %.2f %.2f" % os.getloadavg()
    except OSError:
        return "load average n/a"


# ---- size ------------------------------------------------------------------------------------------
def bench_size(args: argparse.Namespace) -> None:
    print("== Cortex-M4F code size (arm-none-eabi-gcc -mcpu=cortex-m4 -mfloat-abi=hard -Os, --gc-sections)")
    if shutil.which("arm-none-eabi-gcc") is None:
        print("  arm-none-eabi-gcc not found: apt install gcc-arm-none-eabi")
        return
    with tempfile.TemporaryDirectory() as tmp:
        build_dir = Path(tmp)
        done = subprocess.run(["make", "-s", "-C", str(FIRMWARE_DIR), "m4f-size", f"BUILD={build_dir}",
                               f"PYTHON={sys.executable}"], capture_output=True, text=True)
        if done.returncode != 0:
            print(done.stdout + done.stderr)
            raise SystemExit(1)
        version = subprocess.run(["arm-none-eabi-gcc", "--version"], capture_output=True, text=True).stdout.split("\n")[0]
        print(f"  {version}")
        flags = ["-std=c99", "-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16", "-Os",
                 "-ffunction-sections", "-fdata-sections", "-I", str(FIRMWARE_DIR / "include"), "-I",
                 str(FIRMWARE_DIR / "src"), "-isystem", str(build_dir / "mavlink")]
        print(f"  {'object':16s} {'text':>7s} {'data':>6s} {'bss':>6s}")
        total = [0, 0, 0]
        for source in LIBRARY_SOURCES:
            obj = build_dir / (Path(source).stem + ".o")
            subprocess.run(["arm-none-eabi-gcc", *flags, "-c", str(FIRMWARE_DIR / source), "-o", str(obj)], check=True)
            sizes = subprocess.run(["arm-none-eabi-size", str(obj)], capture_output=True, text=True).stdout
            text, data, bss = (int(x) for x in sizes.splitlines()[1].split()[:3])
            total = [total[0] + text, total[1] + data, total[2] + bss]
            print(f"  {Path(source).name:16s} {text:7,d} {data:6,d} {bss:6,d}")
        print(f"  {'library':16s} {total[0]:7,d} {total[1]:6,d} {total[2]:6,d}   (every function, before --gc-sections)")
        print("  linked images (library + HAL stubs + newlib-nano + libgcc soft-double; state: the swarm_fw_t in bss):")
        for line in done.stdout.strip().splitlines():
            print("    " + line)
    policy = FIRMWARE_DIR.parent / "docs" / "c99_export.md"
    if policy.exists():
        rows = [line for line in policy.read_text().splitlines() if "Cortex-M4F" in line and line.startswith("|")]
        print("  the policy's C99 export (docs/c99_export.md, float32 | int8 weights):")
        for row in rows:
            print("    " + row)


# ---- watchdog --------------------------------------------------------------------------------------
def bench_watchdog(args: argparse.Namespace) -> None:
    from runtime.links import open_link
    from runtime.messages import Heartbeat, Role, WheelCommand
    from tests.support.logs import read_jsonl
    from tests.support.network import free_udp_port

    print(f"== the C firmware's wheel watchdog: {args.runs} runs, commands at 5 Hz for 1 s then none ({_load()})")
    program = build(STANDIN)
    port = free_udp_port()
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "fw.jsonl"
        proc = subprocess.Popen([str(program), "--robot-id", "1", "--link", f"mavlink:udpin:127.0.0.1:{port}",
                                 "--log", str(log)], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        last_sent: list[float] = []
        try:
            time.sleep(0.3)
            with open_link(f"mavlink:udpout:127.0.0.1:{port}", robot_id=1, role="runtime") as link:
                link.send(Heartbeat(1, 0, Role.RUNTIME))
                for run in range(args.runs):
                    for k in range(5):
                        link.send(WheelCommand(1, 10 * run + k, 0.04, 0.0, 1))
                        sent = time.monotonic()
                        time.sleep(TAU_S)
                    last_sent.append(sent)
                    time.sleep(1.2)  # silence: the watchdog fires, frames go on
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(10)
        events = read_jsonl(log)
    commands = [e for e in events if e["event"] == "command"]
    stops = [e for e in events if e["event"] == "status" and e["status"] == "STOPPED_BY_TIMEOUT"]
    wheels_zero = [e for e in events if e["event"] == "wheels" and e["left_mps"] == 0.0 and e["right_mps"] == 0.0]
    bound = WATCHDOG_S + TAU_S
    ok = 0
    print(f"  {'run':>3s} {'last command -> stop':>22s} {'last send -> stop':>18s} {'wheels 0 at stop':>17s}")
    for run in range(args.runs):
        in_run = [c for c in commands if 10 * run <= c["seq"] < 10 * run + 5]
        stop = next((s for s in stops if s["t_s"] > in_run[-1]["t_s"]), None) if in_run else None
        if stop is None:
            print(f"  {run + 1:3d}  no stop seen")
            continue
        after_command = stop["t_s"] - in_run[-1]["t_s"]
        after_send = stop["t_s"] - last_sent[run]
        zero = any(abs(w["t_s"] - stop["t_s"]) < 0.002 for w in wheels_zero)
        ok += after_command <= bound and after_send <= bound and zero
        print(f"  {run + 1:3d} {after_command * 1000:19.1f} ms {after_send * 1000:15.1f} ms {str(zero):>17s}")
    print(f"  wheels stopped within {bound:.1f} s (0.5 s + one tick) of the last command in {ok} of {args.runs} runs")


# ---- fuzz ------------------------------------------------------------------------------------------
def bench_fuzz(args: argparse.Namespace) -> None:
    from tests.support.firmware_corpus import fuzz_classes, run_fuzz_class

    program = build(FUZZ_SANITIZED)
    print(f"== fuzz: {args.fuzz:,} inputs through the C parsers under AddressSanitizer + UBSan ({_load()})")
    total = crashes = broken = uncounted = 0
    started = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        for seed, cls in enumerate(fuzz_classes(), start=1):
            r = run_fuzz_class(program, cls, int(args.fuzz * cls.share), seed, tmp)
            s = r.summary
            crashes += r.crashed
            broken += r.returncode == 1
            uncounted += s.get("uncounted_datagrams", 0)
            total += s.get("inputs", 0)
            print(f"  {cls.name:48s} {r.inputs:9,d} inputs {r.seconds:6.1f} s: acted on {s.get('acted_on', '?')}, "
                  f"malformed {s.get('malformed', '?')}, rejected {s.get('rejected', '?')}, "
                  f"oversize {s.get('oversize', '?')}, over budget {s.get('over_budget', '?')}"
                  f"{'  CRASH: ' + r.stderr[-400:] if r.crashed else ''}")
    print(f"  {total:,} inputs in {time.monotonic() - started:.1f} s: {crashes} crashes, {broken} classes broke an "
          f"invariant (acted on unsigned or forged input, or left a datagram uncounted), {uncounted} uncounted")


# ---- sil -------------------------------------------------------------------------------------------
def bench_sil(args: argparse.Namespace) -> None:
    from sim_bridge.sil.launcher import SilConfig, free_port_base, run_sil

    seeds = [int(s) for s in args.seeds.split(",")]
    print(f"== dispersion, 7 robots, the shipped policy, real time: every robot the C firmware vs the Python "
          f"emulation, seeds {seeds} ({_load()})")
    results: dict[str, list[float]] = {"c": [], "emulated": [], "lockstep": []}
    for seed in seeds:
        for name, kw in (("c", dict(firmware="c")), ("emulated", {}), ("lockstep", dict(lockstep=True))):
            base = free_port_base(8) + 1  # base .. base + 7 free: the C firmware's physics port is the base itself
            t0 = time.monotonic()
            report = run_sil(SilConfig(task="dispersion", n_robots=7, steps=300, seed=seed, port_base=base, **kw))
            s = report.summary
            results[name].append(s["final_discrepancy_per_robot"])
            print(f"  seed {seed} {name:9s}: D_T/n {s['initial_discrepancy_per_robot']:7.3f} -> "
                  f"{s['final_discrepancy_per_robot']:6.3f} ({s['end_reason']} after {s['steps']} ticks, "
                  f"answered min {min(s['answered']) if s['answered'] else 0}/7, ok {report.ok}, "
                  f"{time.monotonic() - t0:.0f} s)")
    means = {name: statistics.mean(values) for name, values in results.items()}
    c = means["c"]
    print("  mean final D_T/n: " + ", ".join(f"{name} {value:.3f}" for name, value in means.items()))
    print(f"  C firmware vs emulated: {100 * (c - means['emulated']) / means['emulated']:+.1f} % (goal: within 10 %); "
          f"runs that ended at the same tick with the same D_T/n (to 1e-9): "
          f"{sum(abs(a - b) < 1e-9 for a, b in zip(results['c'], results['emulated']))} of {len(seeds)}")


SECTIONS = {"size": bench_size, "watchdog": bench_watchdog, "fuzz": bench_fuzz, "sil": bench_sil}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", action="append", choices=sorted(SECTIONS), help="run only this section (repeatable)")
    p.add_argument("--runs", type=int, default=10, help="watchdog runs (default 10)")
    p.add_argument("--fuzz", type=int, default=1_000_000, help="fuzz inputs in all (default 1,000,000)")
    p.add_argument("--seeds", default="0,1,2", help="sil: run seeds (default 0,1,2)")
    args = p.parse_args(argv)
    for name in args.only or list(SECTIONS):
        SECTIONS[name](args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
