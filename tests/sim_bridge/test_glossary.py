"""Every figure the episode tables print is explained, and --help prints the explanations."""

from __future__ import annotations

import re

import pytest

from sim_bridge.sil.cli import sil_main, sim_main
from sim_bridge.sil.glossary import SIL_REPORT_TERMS, SIM_TICK_TERMS
from sim_bridge.sil.report import RobotReport, SilReport, format_report
from sim_bridge.world.episode import SETTLE_DISTANCE_M, SETTLE_TICKS
from sim_bridge.world.glossary import EPISODE_TERMS
from training.cli import eval_main


def _words(text: str) -> set[str]:
    return set(re.findall(r"[A-Za-z_][A-Za-z0-9_/]*", text))


def test_every_word_of_the_sil_report_header_is_explained():
    summary = {"task": "chain", "n_robots": 1, "link": "can", "mode": "lockstep", "faults": "none", "seed": 0,
               "initial_discrepancy_per_robot": 1.0, "final_discrepancy_per_robot": 0.5, "collisions": 0,
               "steps_to_end": 3, "steps": 13, "settled": True, "radio": {"offered": 1}}
    lines = format_report(SilReport({}, summary, [RobotReport(1)], [], wall_s=1.0)).splitlines()
    header = next(line for line in lines if "robot" in line and "|" in line)
    explained = set().union(*(_words(key) for key in SIL_REPORT_TERMS))
    assert _words(header) - explained == set()
    assert {"wall", "overruns", "collisions", "radio"} <= explained


def test_the_settled_explanation_carries_the_rule_s_own_figures():
    assert f"over {SETTLE_TICKS} ticks" in EPISODE_TERMS["settled"]
    assert f"{SETTLE_DISTANCE_M * 100:g} cm" in EPISODE_TERMS["settled"]


@pytest.mark.parametrize("main, terms", [(sil_main, SIL_REPORT_TERMS), (sim_main, SIM_TICK_TERMS), (eval_main, {})])
def test_help_explains_the_terms(main, terms, capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    for term in (*EPISODE_TERMS, *terms):
        assert f" {term} " in text, term
