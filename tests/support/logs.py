"""Reading what runtimes and bridges write: JSON-lines tick logs."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

__all__ = ["read_jsonl", "parse_jsonl"]


def parse_jsonl(text: str) -> list[dict]:
    """The JSON objects of ``text``, one a line; a line that does not parse (one being written) is skipped."""
    out = []
    for line in text.splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            out.append(json.loads(line))
    return out


def read_jsonl(path: Path) -> list[dict]:
    """The JSON objects of the file at ``path`` (``[]`` while it does not exist yet)."""
    if not path.exists():
        return []
    return parse_jsonl(path.read_text())
