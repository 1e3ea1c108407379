"""The command-line conventions every ``swarm-*`` command shares, in one place.

* exit codes: 0 done, 2 refused input (bad argument, unreadable file, a link that cannot be
  opened, a model built for another contract), 1 internal error (a defect or a failed run);
  130 interrupted; ``swarm-runtime`` alone: 3 its robot id is used by another runtime
  (:data:`EXIT_DUPLICATE_ID`);
* a refusal or an error is ONE line on stderr, ``<prog>: error: <what was wrong and what is
  valid>`` (:class:`OneLineParser`, :func:`fail`, :func:`command`);
* every command takes ``--version``, ``-v/--verbose`` (debug logging, tracebacks) and
  ``-q/--quiet`` (warnings and errors only, no progress output) (:func:`command_parser`), and
  logs to stderr in one format (:func:`setup_logging`);
* integer lists look like ``3-9``, ``4,6,8`` or ``1-5,20,50`` (:func:`parse_int_list`).

Lives in ``runtime`` (the package every other one depends on) and imports nothing heavy.
"""

from __future__ import annotations

import argparse
import functools
import importlib.metadata
import logging
import sys
from collections.abc import Callable
from typing import NoReturn

from runtime.errors import ConfigError, SwarmError

__all__ = [
    "EXIT_OK",
    "EXIT_REFUSED",
    "EXIT_INTERNAL",
    "EXIT_INTERRUPTED",
    "EXIT_DUPLICATE_ID",
    "UsageError",
    "OneLineParser",
    "command",
    "command_parser",
    "fail",
    "package_version",
    "parse_int_list",
    "setup_logging",
]

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_REFUSED = 2
EXIT_INTERRUPTED = 130
#: swarm-runtime heard another runtime process speaking for its robot id: it stopped its robot and exited
EXIT_DUPLICATE_ID = 3

#: the one log format of every command (stderr)
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"

log = logging.getLogger("runtime.cli_args")


class UsageError(Exception):
    """argparse refused the command line (the message is one line)."""


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors raise :class:`UsageError` instead of printing usage."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(message)


def fail(prog: str, message: str, code: int = EXIT_REFUSED) -> int:
    """Print the one-line refusal (or error) and return the exit code."""
    text = " ".join(str(message).split())  # one line, whatever the exception text held
    print(f"{prog}: error: {text}", file=sys.stderr)
    return code


def package_version() -> str:
    """The installed swarm-deploy version (pyproject.toml is its one source)."""
    try:
        return importlib.metadata.version("swarm-deploy")
    except importlib.metadata.PackageNotFoundError:  # running from a source tree that was never installed
        return "unknown (not installed)"


def command_parser(prog: str, description: str, *, epilog: str | None = None,
                   quiet_help: str = "warnings and errors only") -> OneLineParser:
    """A parser with the shared options: ``--version``, ``-v/--verbose``, ``-q/--quiet``."""
    parser = OneLineParser(prog=prog, description=description, epilog=epilog,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"{prog} (swarm-deploy {package_version()})")
    noise = parser.add_mutually_exclusive_group()
    noise.add_argument("-v", "--verbose", action="store_true", help="debug logging and tracebacks")
    noise.add_argument("-q", "--quiet", action="store_true", help=quiet_help)
    return parser


def setup_logging(args: argparse.Namespace, default: int = logging.INFO) -> None:
    """Log to stderr in the one format; level from ``-v`` (debug) / ``-q`` (warning) / ``default``.

    A command whose output is a report (``swarm-sil``, ``swarm-eval``) passes ``default=WARNING``
    so progress chatter does not bury it; ``-v`` shows it.
    """
    level = logging.DEBUG if getattr(args, "verbose", False) else (
        logging.WARNING if getattr(args, "quiet", False) else default
    )
    logging.basicConfig(level=level, format=LOG_FORMAT, stream=sys.stderr, force=True)


def command(prog: str) -> Callable[[Callable[[list[str] | None], int]], Callable[[list[str] | None], int]]:
    """Wrap a command's ``main(argv) -> exit code`` with the shared exit-code rules.

    What the body does not handle itself: a :class:`UsageError` or a
    :class:`~runtime.errors.SwarmError` is a refusal (2); Ctrl-C is 130; anything else is a
    defect: one line naming the exception, exit 1, the traceback at debug level (``-v``).
    """

    def wrap(body: Callable[[list[str] | None], int]) -> Callable[[list[str] | None], int]:
        @functools.wraps(body)
        def main(argv: list[str] | None = None) -> int:
            try:
                return body(argv)
            except (UsageError, SwarmError) as exc:
                return fail(prog, str(exc))
            except KeyboardInterrupt:
                print(f"{prog}: interrupted", file=sys.stderr)
                return EXIT_INTERRUPTED
            except Exception as exc:  # a defect: say so in one line, keep the traceback for -v
                log.debug("%s failed", prog, exc_info=True)
                return fail(prog, f"internal error: {type(exc).__name__}: {exc} (run with -v for the traceback)",
                            EXIT_INTERNAL)

        return main

    return wrap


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
