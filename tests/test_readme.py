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


def _section(title: str) -> str:
    text = (ROOT / "README.md").read_text()
    return text.split(f"\n## {title}\n", 1)[1].split("\n## ", 1)[0]


def test_the_environment_snippets_run_as_written(capsys):
    blocks = re.findall(r"```python\n(.*?)```", _section("The environment"), re.S)
    assert len(blocks) == 2  # SwarmEnv, then the PettingZoo loop with rewards
    for block in blocks:
        namespace: dict = {}
        exec(compile(block, "README.md", "exec"), namespace)
    assert re.fullmatch(r"D_T/n \d+\.\d\d after \d+ ticks\n", capsys.readouterr().out)
    assert namespace["rewards"] and all(isinstance(r, float) for r in namespace["rewards"].values())
    assert not namespace["env"].agents  # the loop ran to the end of the episode


def test_the_glossary_is_the_one_the_commands_print():
    from sim_bridge.sil.glossary import readme_glossary

    block = re.search(r"<!-- glossary:start -->\n(.*?)<!-- glossary:end -->", _section("Glossary"), re.S).group(1)
    assert block == readme_glossary(), "README glossary is stale: paste `python -m sim_bridge.sil.glossary` between its markers"
