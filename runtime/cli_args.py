"""The command-line conventions every ``swarm-*`` command shares, in one place.

* a refused argument is ONE line on stderr, ``<prog>: error: <what was wrong and what is
  valid>``, and exit code 2 (:class:`OneLineParser`, :func:`fail`);
* integer lists look like ``3-9``, ``4,6,8`` or ``1-5,20,50`` (:func:`parse_int_list`).

Lives in ``runtime`` (the package every other one depends on) and imports nothing heavy.
"""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn

from runtime.errors import ConfigError

__all__ = ["UsageError", "OneLineParser", "fail", "parse_int_list"]


class UsageError(Exception):
    """argparse refused the command line (the message is one line)."""


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors raise :class:`UsageError` instead of printing usage."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(message)


def fail(prog: str, message: str, code: int = 2) -> int:
    """Print the one-line refusal and return the exit code."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    return code


def parse_int_list(text: str, flag: str, *, minimum: int = 0) -> tuple[int, ...]:
    """``'3-9'`` -> 3..9, ``'4,6,8'``, ``'1-5,20,50'``; sorted, duplicates removed.

    A malformed list is a :class:`ConfigError` naming ``flag`` and the valid shapes.
    """
    values: set[int] = set()
    try:
        for part in str(text).split(","):
            part = part.strip()
            lo_text, dash, hi_text = part.partition("-")
            lo = int(lo_text)
            hi = int(hi_text) if dash else lo
            if lo > hi or lo < minimum:
                raise ValueError
            values.update(range(lo, hi + 1))
    except ValueError:
        raise ConfigError(
            f"{flag} must be integers >= {minimum} like '3-9', '4,6,8' or '1-5,20,50'; got {text!r}"
        ) from None
    return tuple(sorted(values))
