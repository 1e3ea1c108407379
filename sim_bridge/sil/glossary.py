"""What each figure of the ``swarm-sil`` report and the ``swarm-sim`` tick lines means.

The table is :func:`sim_bridge.sil.report.format_report`'s; a test keeps every word of its
header explained here.  ``swarm-sil --help`` and ``swarm-sim --help`` print these with the
episode terms of :mod:`sim_bridge.world.glossary`; the README's glossary is their Markdown.
"""

from __future__ import annotations

from sim_bridge.world.glossary import EPISODE_TERMS, help_section, markdown

__all__ = ["SIL_REPORT_TERMS", "SIM_TICK_TERMS", "sil_epilog", "sim_epilog", "readme_glossary"]

#: the report's figures: the two summary lines, then the per-robot table's columns left to right
SIL_REPORT_TERMS: dict[str, str] = {
    "D_T/n a -> b": "D_T/n at the start and at the end of the episode",
    "collisions": "collision onsets over the episode",
    "steps k (settled, m ticks run)": (
        "the tick the swarm last moved, how the episode ended (settled or the step limit) and the "
        "ticks the bridge ran"
    ),
    "wall": "wall-clock seconds of the episode",
    "bridge overruns": "real time: ticks the bridge started more than tau/2 late (the machine was too busy)",
    "robot": "robot id (1..n)",
    "ticks": "policy steps the robot's runtime took (every process of it, restarts included)",
    "step ms p50 / p99": (
        "control step inside the runtime: features -> policy -> command sent; median and 99th percentile, ms"
    ),
    "resp ms p50 / p99": (
        "response: trigger (the SensorFrame, the lockstep marker or the timer) -> command sent; "
        "median and 99th percentile, ms"
    ),
    "misses": "deadline misses: ticks the runtime's loop acted late or skipped",
    "guard": "policy actions the safety guard turned into stop (no fresh neighbour near, or an obstacle ahead)",
    "rule": "with --guard fallback: ticks the task's rule drove instead of the policy while the guard's condition held",
    "down sent / lost": (
        "records the bridge (the firmware side) sent to the runtime, and how many of them the runtime "
        "did not receive"
    ),
    "up sent / lost": (
        "records the runtime sent to the bridge (commands, heartbeats, neighbour states), and how many "
        "the bridge did not receive"
    ),
    "gaps": "records lost (missing by sequence number) or not sent (transmit buffer full), both ends of the link",
    "bad": "malformed frames (bad checksum, length or layout), both ends",
    "rej": "records refused (unsigned, forged or replayed where signing is on; another robot's), both ends",
    "events": "fault injections and process events: killed, restarted, link cut, crashed",
    "radio (bridge relay)": (
        "neighbour states offered (sender, receiver pairs among live robots), delivered, lost to the "
        "fault profile, held for latency, and records the bridge sent"
    ),
}

#: swarm-sim's line per tick
SIM_TICK_TERMS: dict[str, str] = {
    "D_T": "the task's total discrepancy (sum over robots of D_i)",
    "answered a/b": "live robots whose runtime answered this tick's frame, of the live robots",
    "collisions": "collision onsets so far",
}


def sil_epilog() -> str:
    """The glossary under ``swarm-sil --help``."""
    return help_section("terms", EPISODE_TERMS) + "\n" + help_section("report", SIL_REPORT_TERMS)


def sim_epilog() -> str:
    """The glossary under ``swarm-sim --help``."""
    return help_section("terms", EPISODE_TERMS) + "\n" + help_section("tick lines", SIM_TICK_TERMS)


def readme_glossary() -> str:
    """The README's glossary block (``python -m sim_bridge.sil.glossary`` prints it)."""
    return markdown(("Episode tables (swarm-eval, swarm-sim, swarm-sil)", EPISODE_TERMS),
                    ("The swarm-sil report", SIL_REPORT_TERMS))


if __name__ == "__main__":  # pragma: no cover
    print(readme_glossary(), end="")
