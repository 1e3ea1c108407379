"""The README's quick start is what CI runs."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _readme_quick_start() -> list[str]:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Quick start", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    return [line.strip() for line in block.strip().splitlines()]


def test_quick_start_is_exactly_two_commands():
    assert len(_readme_quick_start()) == 2


def test_ci_runs_the_readme_install_and_test_commands():
    ci = (ROOT / ".ci" / "run").read_text()
    install, test = _readme_quick_start()
    install_step = re.search(r"pip install [^\n]*", install).group(0)
    ci_install = [l for l in ci.splitlines() if "# README: install" in l][0].split("#")[0].strip()
    ci_test = [l for l in ci.splitlines() if "# README: test" in l][0].split("#")[0].strip()
    assert install_step.startswith(ci_install)
    assert test.startswith(ci_test)
