"""The largest classes of the product packages, in lines (a class past ~300 lines is usually two).

    python scripts/class_sizes.py [--top 5] [PACKAGE ...]      # default: runtime sim_bridge

Generated code is left out: ``runtime/links/dialect/`` is pymavlink's mavgen output for the
``swarm`` MAVLink dialect, regenerated from its XML, never edited by hand.
"""

from __future__ import annotations

import argparse
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
GENERATED = ("runtime/links/dialect/",)


def class_sizes(packages: list[str]) -> list[tuple[int, str]]:
    rows = []
    for package in packages:
        for path in sorted((ROOT / package).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if rel.startswith(GENERATED):
                continue
            for node in ast.walk(ast.parse(path.read_text(), rel)):
                if isinstance(node, ast.ClassDef):
                    rows.append((node.end_lineno - node.lineno + 1, f"{rel}:{node.name}"))
    return sorted(rows, reverse=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("packages", nargs="*", default=["runtime", "sim_bridge"])
    parser.add_argument("--top", type=int, default=5)
    args = parser.parse_args()
    for lines, name in class_sizes(args.packages)[: args.top]:
        print(f"{lines:5d}  {name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
