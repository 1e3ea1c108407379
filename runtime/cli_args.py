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
* integer lists look like ``3-9``, ``4,6,8`` or ``1-5,20,50`` (:func:`parse_int_list`), at most
  :data:`MAX_LIST_VALUES` values; a count or a size is an argparse ``type`` of
  :func:`positive_int` / :func:`non_negative_int` / :func:`positive_float` /
  :func:`non_negative_float` (a seed: :func:`non_negative_int`), refused in one line;
* the swarm key file is ``--signing-key FILE`` in every command (:func:`add_signing_key_option`);
* SIGTERM (what SLURM, systemd and ``docker stop`` send) ends a long run as Ctrl-C does, exit 143
  (``@command(prog, sigterm=True)``, :class:`Terminated`);
* a feature whose optional dependency is missing says which extra brings it, exit 2
  (:func:`missing_extra_message`).

Lives in ``runtime`` (the package every other one depends on) and imports nothing heavy.
"""

from __future__ import annotations

import argparse
import functools
import importlib.metadata
import logging
import math
import re
import signal
import sys
import threading
import tomllib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NoReturn

from runtime.errors import ConfigError, SwarmError

__all__ = [
    "EXIT_OK",
    "EXIT_REFUSED",
    "EXIT_INTERNAL",
    "EXIT_INTERRUPTED",
    "EXIT_DUPLICATE_ID",
    "EXIT_TERMINATED",
    "MAX_LIST_VALUES",
    "SIGNING_KEY_OPTION",
    "Terminated",
    "add_signing_key_option",
    "missing_extra_message",
    "non_negative_float",
    "non_negative_int",
    "positive_float",
    "positive_int",
    "sigterm_as_interrupt",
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
#: 128 + SIGTERM: the shell's code for a process ended by SIGTERM, kept for a run that stopped cleanly on it
EXIT_TERMINATED = 143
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
    """The swarm-deploy version: pyproject.toml's, its one source (the firmware's too).

    From a checkout (an editable install, or a tree never installed) pyproject.toml itself is
    read, so a bumped version shows without reinstalling; an installed wheel has no
    pyproject.toml beside its packages and answers from its metadata.
    """
    source = Path(__file__).resolve().parents[1] / "pyproject.toml"
    try:
        with open(source, "rb") as f:
            project = tomllib.load(f).get("project", {})
        if project.get("name") == "swarm-deploy":
            return str(project["version"])
    except (OSError, tomllib.TOMLDecodeError, KeyError):
        pass
    try:
        return importlib.metadata.version("swarm-deploy")
    except importlib.metadata.PackageNotFoundError:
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


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived: the run stops exactly as on Ctrl-C (a KeyboardInterrupt), but exits 143."""


def _raise_terminated(signum: int, frame: Any) -> None:
    raise Terminated()


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """While inside, SIGTERM raises :class:`Terminated` (a KeyboardInterrupt) in the main thread.

    Why: SLURM, systemd and ``docker stop`` send SIGTERM, whose default kills the process where it
    stands -- no checkpoint, no partial report.  Every handler a command has for Ctrl-C then
    serves SIGTERM too.  Outside the main thread (a command called from a worker) it does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def interrupt_exit_code(exc: BaseException) -> int:
    """130 after Ctrl-C, 143 after SIGTERM (:class:`Terminated`)."""
    return EXIT_TERMINATED if isinstance(exc, Terminated) else EXIT_INTERRUPTED


def _distribution_extras() -> dict[str, str]:
    """Top-level module -> the extra that installs it, read from the installed package's metadata.

    pyproject.toml's ``[project.optional-dependencies]`` stays the one home of which extra holds
    what (every optional distribution of this project imports under its own name).
    """
    try:
        requirements = importlib.metadata.requires("swarm-deploy") or []
    except importlib.metadata.PackageNotFoundError:
        return {}
    extras: dict[str, str] = {}
    for requirement in requirements:
        found = re.match(r"\s*([A-Za-z0-9_.-]+).*extra\s*==\s*[\"']([^\"']+)[\"']", requirement)
        if found and not found.group(1).startswith("swarm-deploy"):
            extras.setdefault(found.group(1).lower().replace("-", "_"), found.group(2))
    return extras


def missing_extra_message(exc: ModuleNotFoundError) -> str | None:
    """The one line for a missing optional dependency (which extra to install), or None if it is none of ours."""
    module = (exc.name or "").partition(".")[0]
    extra = _distribution_extras().get(module.lower())
    if extra is None:
        return None
    return f"this needs the '{extra}' extra ({module} is not installed): pip install '.[{extra}]' in the checkout " \
           f"(or 'swarm-deploy[{extra}]')"


def command(prog: str, *, sigterm: bool = False) -> Callable[[Callable[[list[str] | None], int]], Callable[[list[str] | None], int]]:
    """Wrap a command's ``main(argv) -> exit code`` with the shared exit-code rules.

    What the body does not handle itself: a :class:`UsageError` or a
    :class:`~runtime.errors.SwarmError` is a refusal (2); a missing optional dependency is a
    refusal naming its extra (2); Ctrl-C is 130 (SIGTERM 143); anything else is a
    defect: one line naming the exception, exit 1, the traceback at debug level (``-v``).
    ``sigterm=True`` (the long runs: swarm-train, swarm-eval, swarm-sweep) turns SIGTERM into
    Ctrl-C while the body runs (:func:`sigterm_as_interrupt`).
    """

    def wrap(body: Callable[[list[str] | None], int]) -> Callable[[list[str] | None], int]:
        @functools.wraps(body)
        def main(argv: list[str] | None = None) -> int:
            try:
                if sigterm:
                    with sigterm_as_interrupt():
                        return body(argv)
                return body(argv)
            except (UsageError, SwarmError) as exc:
                return fail(prog, str(exc))
            except KeyboardInterrupt as exc:
                print(f"{prog}: {'terminated' if isinstance(exc, Terminated) else 'interrupted'}", file=sys.stderr)
                return interrupt_exit_code(exc)
            except ModuleNotFoundError as exc:
                if (message := missing_extra_message(exc)) is None:
                    log.debug("%s failed", prog, exc_info=True)
                    return fail(prog, f"internal error: {type(exc).__name__}: {exc} (run with -v for the traceback)",
                                EXIT_INTERNAL)
                log.debug("%s: missing optional dependency", prog, exc_info=True)
                return fail(prog, message)
            except Exception as exc:  # a defect: say so in one line, keep the traceback for -v
                log.debug("%s failed", prog, exc_info=True)
                return fail(prog, f"internal error: {type(exc).__name__}: {exc} (run with -v for the traceback)",
                            EXIT_INTERNAL)

        return main

    return wrap


#: the most values an integer list may name: far beyond any grid a run can finish, far below memory trouble
MAX_LIST_VALUES = 10_000


def parse_int_list(text: str, flag: str, *, minimum: int = 0,
                   max_values: int = MAX_LIST_VALUES) -> tuple[int, ...]:
    """``'3-9'`` -> 3..9, ``'4,6,8'``, ``'1-5,20,50'``; sorted, duplicates removed.

    A malformed list, or one of more than ``max_values`` values (``1-1000000000`` would allocate
    gigabytes before anything ran), is a :class:`ConfigError` naming ``flag`` and the valid shapes.
    """
    spans: list[tuple[int, int]] = []
    try:
        for part in str(text).split(","):
            part = part.strip()
            lo_text, dash, hi_text = part.partition("-")
            lo = int(lo_text)
            hi = int(hi_text) if dash else lo
            if lo > hi or lo < minimum:
                raise ValueError
            spans.append((lo, hi))
    except ValueError:
        raise ConfigError(
            f"{flag} must be integers >= {minimum} like '3-9', '4,6,8' or '1-5,20,50'; got {text!r}"
        ) from None
    if sum(hi - lo + 1 for lo, hi in spans) > max_values:  # counted before anything is allocated
        raise ConfigError(f"{flag} names more than {max_values} values ({text!r}); give a smaller range")
    values = {value for lo, hi in spans for value in range(lo, hi + 1)}
    return tuple(sorted(values))


def _bounded_int(minimum: int, text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}; got {text!r}") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}; got {value}")
    return value


def positive_int(text: str) -> int:
    """argparse ``type`` of a count or a size: an integer >= 1 (``--max-episodes``, ``--windows``, ``--robots``)."""
    return _bounded_int(1, text)


def non_negative_int(text: str) -> int:
    """argparse ``type`` of a count that may be zero (``--workers``)."""
    return _bounded_int(0, text)


def _finite_float(text: str, *, zero_ok: bool) -> float:
    valid = "a finite number >= 0" if zero_ok else "a finite number > 0"
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {valid}; got {text!r}") from None
    if not math.isfinite(value) or value < 0 or (value == 0 and not zero_ok):
        raise argparse.ArgumentTypeError(f"must be {valid}; got {text!r}")
    return value


def positive_float(text: str) -> float:
    """argparse ``type`` of a duration or a size: a finite number > 0 (``--timeout-s``)."""
    return _finite_float(text, zero_ok=False)


def non_negative_float(text: str) -> float:
    """argparse ``type`` of a wait that may be zero (``--join-timeout-s 0``: do not wait)."""
    return _finite_float(text, zero_ok=True)


#: the swarm key's option, one spelling in every command (``swarm-runtime``, ``swarm-sim``,
#: ``swarm-sil``, ``swarm-export``, the firmware stand-ins, ``hil_tests``)
SIGNING_KEY_OPTION = "--signing-key"
#: the spellings before 0.2.0, still accepted (hidden from --help) for one release
SIGNING_KEY_ALIASES = ("--signing-key-file", "--key-file")


def add_signing_key_option(parser: argparse.ArgumentParser, help: str, *, dest: str = "signing_key") -> None:
    """``--signing-key FILE`` (32 raw bytes or 64 hex digits; ``swarm-keygen`` makes one), and its hidden aliases."""
    parser.add_argument(SIGNING_KEY_OPTION, type=Path, metavar="FILE", dest=dest, default=None, help=help)
    parser.add_argument(*SIGNING_KEY_ALIASES, type=Path, dest=dest, default=None, help=argparse.SUPPRESS)
