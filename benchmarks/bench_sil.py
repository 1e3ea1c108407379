"""SIL scale: the largest swarm that runs in real time with no deadline miss, and lockstep speed.

Real time: for each swarm size (default 10, 25, 50, 100) one ``swarm-sil`` episode of
``--duration`` seconds (default 60; faults none, dispersion, no settle stop): the bridge
process and one ``swarm-runtime`` process per robot on this machine.  A size *passes*
when no runtime missed a deadline and the bridge never overran a tick.  Printed per size:
runtime deadline misses, bridge overruns, ticks where some robot's wheels got no command,
the runtimes' control-step and response p99, the radio relay volume, the start-up time.

Lockstep: ticks per second at 7, 50 and 100 robots (the bridge's rate after every robot
joined), with the CPU time the bridge and all the runtimes spent per tick.

Every row prints the load average when it started: the figures are only comparable between
runs on an otherwise quiet machine (``--quick`` is for checking a change, not for the record).

The policy is the shipped dispersion model when there is one, else a seeded test model
(exported with torch, so that needs the ``train`` extra).

Usage::

    python benchmarks/bench_sil.py                       # the full run (about 15 minutes)
    python benchmarks/bench_sil.py --quick               # a few minutes: 10 s at 25 and 50, lockstep 7 and 50
    python benchmarks/bench_sil.py --duration 20 --sizes 10,25,50 --lockstep-sizes 7,50
"""

from __future__ import annotations

import argparse
import os
import platform
import random
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from runtime.contract import CONTRACT_V1  # noqa: E402
from runtime.errors import SwarmError  # noqa: E402
from runtime.protocol import CAN_UDP_GROUP, bracket_host, interface_local_group, sil_radio_address  # noqa: E402
from sim_bridge.sil.launcher import SilConfig, free_port_base, run_sil  # noqa: E402


def _model(folder: Path) -> Path:
    from runtime.policy import shipped_model_path, shipped_tasks

    if "dispersion" in shipped_tasks():
        return shipped_model_path("dispersion")
    from tests.support.policies import make_test_model

    return make_test_model(folder / "bench.onnx", "dispersion", seed=4)


#: --quick: the options it sets (each still overridable by giving it explicitly)
QUICK = {"duration": 10.0, "sizes": "25,50", "lockstep_sizes": "7,50", "lockstep_steps": 50, "radio": "bridge"}


def _load() -> str:
    """The 1-minute load average and the CPU count, for the record."""
    return f"{os.getloadavg()[0]:.1f}/{os.cpu_count()}"


def _cpu_s_of_children() -> float:
    """CPU seconds (user + system) of every finished child of this process and theirs (the SIL processes)."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _neighbour_link(radio: str, link: str) -> str | None:
    if radio == "bridge":
        return None
    port = free_port_base(1) + 1
    channel = random.getrandbits(32)  # a radio of its own, on this machine only (interface-local)
    if link == "mavlink":
        return sil_radio_address(port, interface_local_group(channel))
    return f"can:udp_multicast:{bracket_host(interface_local_group(channel, CAN_UDP_GROUP))}:{port}"


def _realtime(n: int, seconds: float, model: Path, link: str, radio: str) -> dict:
    steps = max(1, int(round(seconds / CONTRACT_V1.tau_s)))
    config = SilConfig(task="dispersion", n_robots=n, link=link, steps=steps, seed=0, lockstep=False, model=model,
                       port_base=free_port_base(n) if link == "mavlink" else None, stop_when_settled=False,
                       join_timeout_s=600.0, timeout_s=900.0 + seconds, neighbour_link=_neighbour_link(radio, link))
    t0 = time.monotonic()
    load = _load()
    report = run_sil(config)
    s = report.summary
    misses = sum(r.deadline_misses for r in report.robots)
    starved = sum(1 for a in s["answered"] if a < n)
    p99 = max((r.latency_ms_p99 for r in report.robots), default=float("nan"))
    resp99 = max((r.response_ms_p99 for r in report.robots), default=float("nan"))
    return {
        "n": n, "ticks": s["steps"], "misses": misses, "overruns": s["overruns"], "starved": starved,
        "step_p99": p99, "resp_p99": resp99, "relayed_per_tick": s["radio"]["relayed"] / max(1, s["steps"]),
        "join_s": s["join_s"], "wall_s": time.monotonic() - t0, "crashed": len(report.crashed), "load": load,
        "ok": misses == 0 and s["overruns"] == 0 and not report.crashed and s["steps"] == steps,
    }


def _lockstep(n: int, steps: int, model: Path, link: str) -> dict[str, Any]:
    config = SilConfig(task="dispersion", n_robots=n, link=link, steps=steps, seed=0, lockstep=True, model=model,
                       port_base=free_port_base(n) if link == "mavlink" else None, stop_when_settled=False,
                       join_timeout_s=600.0, timeout_s=1800.0)
    load = _load()
    cpu_before = _cpu_s_of_children()
    report = run_sil(config)
    cpu_s = _cpu_s_of_children() - cpu_before  # start-up included: an upper bound on the per-tick cost
    s = report.summary
    return {"n": n, "ticks": s["steps"], "ticks_per_s": s["ticks_per_s"], "join_s": s["join_s"],
            "timeouts": sum(r.lockstep_timeouts for r in report.robots), "load": load,
            "relayed_per_tick": s["radio"]["relayed"] / max(1, s["steps"]), "cpu_s": cpu_s}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true",
                   help="a few minutes: --duration 10 --sizes 25,50 --lockstep-sizes 7,50 --lockstep-steps 50 "
                        "--radio bridge (options given explicitly still win)")
    p.add_argument("--duration", type=float, default=None, help="seconds of real time per swarm size (default 60)")
    p.add_argument("--sizes", default=None, help="real-time swarm sizes to try (default 10,25,50,100)")
    p.add_argument("--lockstep-sizes", default=None, help="lockstep swarm sizes (default 7,50,100)")
    p.add_argument("--lockstep-steps", type=int, default=None, help="lockstep ticks per size (default 100)")
    p.add_argument("--link", default="mavlink", help="mavlink (default) or can")
    p.add_argument("--radio", default=None,
                   help="neighbour radio(s) to try in real time: bridge (the bridge relays, fault model applies) "
                        "and/or direct (runtimes share a multicast neighbour link)")
    p.add_argument("--keep-going", action="store_true", help="try larger sizes after one fails")
    args = p.parse_args(argv)
    defaults = {"duration": 60.0, "sizes": "10,25,50,100", "lockstep_sizes": "7,50,100", "lockstep_steps": 100,
                "radio": "bridge,direct"}
    for name, value in (QUICK if args.quick else defaults).items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    print(f"bench_sil: {platform.platform()}, {os.cpu_count()} CPUs, python {platform.python_version()}, link {args.link}")
    with tempfile.TemporaryDirectory() as tmp:
        model = _model(Path(tmp))
        print(f"policy: {model}")
        for radio in args.radio.split(","):
            print(f"\nreal time, {args.duration:.0f} s per size, radio: {radio} "
                  "(pass = 0 runtime deadline misses and 0 bridge overruns)")
            print(f"{'n':>4} {'ticks':>5} {'misses':>6} {'overruns':>8} {'starved':>7} {'step p99 ms':>11} "
                  f"{'resp p99 ms':>11} {'relays/tick':>11} {'start s':>7} {'wall s':>6} {'load':>7}  result")
            largest = None
            for n in (int(x) for x in args.sizes.split(",") if x):
                try:
                    r = _realtime(n, args.duration, model, args.link, radio)
                except SwarmError as exc:
                    print(f"{n:>4}  failed to run: {exc}")
                    if not args.keep_going:
                        break
                    continue
                verdict = "PASS" if r["ok"] else "fail"
                print(f"{r['n']:>4} {r['ticks']:>5} {r['misses']:>6} {r['overruns']:>8} {r['starved']:>7} "
                      f"{r['step_p99']:>11.2f} {r['resp_p99']:>11.1f} {r['relayed_per_tick']:>11.0f} "
                      f"{r['join_s']:>7.1f} {r['wall_s']:>6.0f} {r['load']:>7}  {verdict}", flush=True)
                if r["ok"]:
                    largest = n
                elif not args.keep_going:
                    break
            print(f"largest swarm in real time with 0 deadline misses ({radio} radio): "
                  f"{largest if largest is not None else 'none'}")
        print(f"\nlockstep, {args.lockstep_steps} ticks per size")
        print(f"{'n':>4} {'ticks':>5} {'ticks/s':>8} {'relays/tick':>11} {'start s':>7} {'timeouts':>8} "
              f"{'CPU s':>6} {'load':>7}")
        for n in (int(x) for x in args.lockstep_sizes.split(",") if x):
            r = _lockstep(n, args.lockstep_steps, model, args.link)
            print(f"{r['n']:>4} {r['ticks']:>5} {r['ticks_per_s']:>8.1f} {r['relayed_per_tick']:>11.0f} "
                  f"{r['join_s']:>7.1f} {r['timeouts']:>8} {r['cpu_s']:>6.1f} {r['load']:>7}", flush=True)
        print("CPU s: every SIL process of the run, start-up included (an upper bound on the cost of the ticks)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
