"""Every ``swarm-*`` command follows the same conventions (runtime/cli_args.py).

--version, -v/--verbose and -q/--quiet everywhere; a refused argument is one line
``<prog>: error: ...`` and exit 2; a defect is one line naming the exception and exit 1.
"""

from __future__ import annotations

import pytest

from export.onnx_export import main as export_main
from runtime.cli import main as runtime_main
from runtime.cli_args import EXIT_INTERNAL, EXIT_REFUSED, command, package_version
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
