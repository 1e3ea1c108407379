"""The words every episode table uses (D_T/n, settled, collision onset), defined once.

``swarm-eval``, ``swarm-sim`` and ``swarm-sil`` print them under ``--help``; the README's glossary
is :func:`markdown` of these and :data:`sim_bridge.sil.glossary.SIL_REPORT_TERMS` (a test keeps
it so).  The figures come from the rules' own homes (:mod:`sim_bridge.world.episode`,
:mod:`runtime.contract`), so a changed rule changes its explanation.
"""

from __future__ import annotations

import textwrap
from collections.abc import Mapping

from runtime.contract import CONTRACT_V1
from sim_bridge.world.episode import SETTLE_DISTANCE_M, SETTLE_TICKS

__all__ = ["EPISODE_TERMS", "help_section", "markdown"]

_SETTLE_S = SETTLE_TICKS * CONTRACT_V1.tau_s

#: term -> what it means, in the order a reader meets them
EPISODE_TERMS: dict[str, str] = {
    "D_T/n": (
        "the task's discrepancy per robot: D_T = sum over robots of D_i, how far robot i is from the "
        "task's goal (dispersion: its nearest neighbour's distance from 0.35 m, squared and scaled; "
        "chain, lattice, aggregation: thesis section 5.3), divided by the swarm size n. 0 is the goal; "
        "lower is better; 'init' is at the start, 'final' when the test ended"
    ),
    "settled": (
        f"the swarm stopped moving: over {SETTLE_TICKS} ticks ({_SETTLE_S:g} s) no robot centre moved more "
        f"than {SETTLE_DISTANCE_M * 100:g} cm (turning on the spot counts as settled). A test ends when the "
        "swarm settles or at its step limit; its steps are the tick the swarm last moved"
    ),
    "collision onset": (
        f"two robots touching ({CONTRACT_V1.body_diameter_m * 100:g} cm bodies) at a tick where they did not "
        "touch at the tick before; a pair that stays in contact counts once. 'collisions' counts onsets"
    ),
}


def help_section(title: str, terms: Mapping[str, str], *, width: int = 100) -> str:
    """``title:`` and one indented, wrapped paragraph per term, for an argparse epilog."""
    key_width = max(len(k) for k in terms) + 2
    lines = [f"{title}:"]
    for key, text in terms.items():
        wrapped = textwrap.wrap(text, width=width - key_width - 2)
        lines.append(f"  {key:<{key_width}}{wrapped[0]}")
        lines.extend(" " * (key_width + 2) + line for line in wrapped[1:])
    return "\n".join(lines) + "\n"


def markdown(*sections: tuple[str, Mapping[str, str]]) -> str:
    """A Markdown table per ``(heading, terms)`` section (the README's glossary)."""
    out: list[str] = []
    for heading, terms in sections:
        out += [f"**{heading}**", "", "| term | meaning |", "|---|---|"]
        out += [f"| {key} | {text.replace('|', '/')} |" for key, text in terms.items()]
        out.append("")
    return "\n".join(out).rstrip("\n") + "\n"
