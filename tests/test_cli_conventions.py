"""Every ``swarm-*`` command follows the same conventions (runtime/cli_args.py).

--version, -v/--verbose and -q/--quiet everywhere; a refused argument is one line
``<prog>: error: ...`` and exit 2; a defect is one line naming the exception and exit 1.
"""

from __future__ import annotations

import pytest

from export.onnx_export import main as export_main
from runtime.cli import main as runtime_main
from runtime.cli_args import EXIT_INTERNAL, EXIT_REFUSED, command, package_version
from runtime.keygen import main as keygen_main
from runtime.replay_cli import main as replay_main
from sim_bridge.sil.cli import sil_main, sim_main
from training.cli import eval_main, train_main

COMMANDS = {
    "swarm-train": train_main,
    "swarm-eval": eval_main,
    "swarm-export": export_main,
    "swarm-runtime": runtime_main,
    "swarm-sim": sim_main,
    "swarm-sil": sil_main,
    "swarm-replay": replay_main,
    "swarm-keygen": keygen_main,
}


@pytest.mark.parametrize("prog", sorted(COMMANDS))
def test_every_command_prints_its_version(prog, capsys):
    with pytest.raises(SystemExit) as stop:
        COMMANDS[prog](["--version"])
    assert stop.value.code == 0
    out = capsys.readouterr().out.strip()
    assert out == f"{prog} (swarm-deploy {package_version()})"
    assert package_version()[0].isdigit()  # the installed package's version, from pyproject.toml


@pytest.mark.parametrize("prog", sorted(COMMANDS))
def test_every_command_has_quiet_and_verbose(prog, capsys):
    with pytest.raises(SystemExit):
        COMMANDS[prog](["--help"])
    text = capsys.readouterr().out
    assert "-q, --quiet" in text and "-v, --verbose" in text and "--version" in text


@pytest.mark.parametrize("prog", sorted(COMMANDS))
def test_every_command_refuses_an_unknown_option_in_one_line(prog, capsys):
    assert COMMANDS[prog](["--no-such-option"]) == EXIT_REFUSED
    err = capsys.readouterr().err
    # argparse names the first problem it meets: the unknown option, or a required one missing
    assert err.count("\n") == 1 and err.startswith(f"{prog}: error: ")
    assert "--no-such-option" in err or "required" in err


@pytest.mark.parametrize("prog", sorted(COMMANDS))
def test_quiet_and_verbose_exclude_each_other(prog, capsys):
    assert COMMANDS[prog](["-q", "-v"]) == EXIT_REFUSED
    assert capsys.readouterr().err.startswith(f"{prog}: error: ")


def test_a_defect_is_one_line_and_exit_1_with_the_traceback_under_verbose(monkeypatch, capsys, caplog):
    import runtime.policies

    def broken(*args, **kwargs):
        raise ZeroDivisionError("a defect")

    monkeypatch.setattr(runtime.policies, "open_policy", broken)
    assert runtime_main(["--robot-id", "3"]) == EXIT_INTERNAL
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == ("swarm-runtime: error: internal error: ZeroDivisionError: a defect "
                       "(run with -v for the traceback)")


def test_the_wrapper_maps_refusals_interrupts_and_defects():
    from runtime.errors import ConfigError

    def body_raising(exc):
        @command("swarm-x")
        def main(argv):
            raise exc
        return main

    assert body_raising(ConfigError("bad\nvalue"))([]) == 2
    assert body_raising(KeyboardInterrupt())([]) == 130
    assert body_raising(RuntimeError("x"))([]) == 1


def _parsed(parser, argv):
    return parser.parse_args(argv)


def test_the_key_option_has_one_spelling_and_its_old_ones_hide():
    import argparse

    from runtime.cli_args import SIGNING_KEY_ALIASES, SIGNING_KEY_OPTION, add_signing_key_option

    parser = argparse.ArgumentParser()
    add_signing_key_option(parser, "the swarm key")
    for option in (SIGNING_KEY_OPTION, *SIGNING_KEY_ALIASES):
        assert str(parser.parse_args([option, "k.key"]).signing_key) == "k.key"
    text = parser.format_help()
    assert SIGNING_KEY_OPTION in text and not any(alias in text for alias in SIGNING_KEY_ALIASES)


@pytest.mark.parametrize("prog", ["swarm-runtime", "swarm-sim", "swarm-sil", "swarm-export"])
def test_every_command_that_signs_says_signing_key(prog, capsys):
    with pytest.raises(SystemExit):
        COMMANDS[prog](["--help"])
    text = capsys.readouterr().out
    assert "--signing-key FILE" in text and "--signing-key-file" not in text and "--key-file" not in text


def test_an_old_spelling_still_reaches_the_key_check(tmp_path, capsys):
    # swarm-runtime given the old swarm-sim spelling: the key file is checked as --signing-key's
    assert runtime_main(["--robot-id", "3", "--signing-key-file", str(tmp_path / "none.key")]) == EXIT_REFUSED
    assert "--signing-key " in capsys.readouterr().err


@pytest.mark.parametrize("argv, flag", [
    (["swarm-train", "--task", "chain", "--out", "OUT", "--max-episodes", "-3"], "--max-episodes"),
    (["swarm-export", "model.pt", "--windows", "-5"], "--windows"),
    (["swarm-export", "model.pt", "--windows", "0"], "--windows"),
    (["swarm-sil", "--robots", "0"], "--robots"),
    (["swarm-sim", "--task", "chain", "--robots", "-1"], "--robots"),
    (["swarm-eval", "--model", "rule:chain", "--tests", "0"], "--tests"),
    (["swarm-eval", "--model", "rule:chain", "--jobs", "0"], "--jobs"),
    (["swarm-runtime", "--robot-id", "3", "--max-ticks", "0"], "--max-ticks"),
    (["swarm-train", "--task", "chain", "--out", "OUT", "--workers", "-1"], "--workers"),
    (["swarm-train", "--task", "chain", "--out", "OUT", "--seed", "-1"], "--seed"),
    (["swarm-eval", "--model", "rule:chain", "--seed", "-1"], "--seed"),
    (["swarm-sil", "--seed", "-1"], "--seed"),
    (["swarm-sil", "--timeout-s", "0"], "--timeout-s"),
    (["swarm-sim", "--task", "chain", "--robots", "3", "--join-timeout-s", "-1"], "--join-timeout-s"),
    (["swarm-sim", "--task", "chain", "--robots", "3", "--answer-timeout-s", "nan"], "--answer-timeout-s"),
    (["swarm-replay", "run.tlog", "--task", "chain", "--show", "-1"], "--show"),
])
def test_a_count_that_makes_no_sense_is_refused_in_one_line(argv, flag, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    prog, *args = argv
    assert COMMANDS[prog](args) == EXIT_REFUSED
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"{prog}: error: ") and flag in err, err
    assert not (tmp_path / "OUT").exists()  # refused before anything was written


def test_a_seed_range_that_would_fill_memory_is_refused_before_it_is_built(capsys):
    assert eval_main(["--model", "rule:chain", "--seeds", "0-1000000000"]) == EXIT_REFUSED
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--seeds" in err and "more than" in err


def test_the_count_types_name_what_is_valid():
    import argparse

    from runtime.cli_args import non_negative_float, non_negative_int, positive_float, positive_int

    assert positive_int("7") == 7 and non_negative_int("0") == 0 and positive_float("0.5") == 0.5
    assert non_negative_float("0") == 0.0
    for kind, bad in ((positive_int, "0"), (positive_int, "x"), (non_negative_int, "-1"),
                      (positive_float, "nan"), (positive_float, "-2"), (positive_float, "inf"),
                      (positive_float, "0"), (non_negative_float, "-0.1")):
        with pytest.raises(argparse.ArgumentTypeError):
            kind(bad)
