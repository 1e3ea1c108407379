"""``swarm-replay FILE --model M``: a recorded run fed into a fresh runtime, its commands compared.

A regression check of a policy against a recorded run: every robot of the recording whose
WheelCommands it holds (or ``--robot-id N``) is replayed (:mod:`runtime.replay`) and the
policy commands are compared frame by frame.  Prints, per robot, how many commands were
compared and how many are identical, and the first differences (frame seq, recorded and
replayed action and speeds).

Exit codes, like ``diff``: 0 every compared command is identical, 1 some differ, 2 refused
input (one line: an unknown suffix, a file that is no recording, a robot it does not hold,
a model that does not load); an internal error is 1 as well, with its one line naming it.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
from pathlib import Path
from typing import TextIO

from runtime.cli_args import command, command_parser, fail, non_negative_int, setup_logging
from runtime.errors import ConfigError
from runtime.guard import parse_guard
from runtime.messages import MAX_ROBOT_ID, WheelCommand
from runtime.recording import RECORDING_FORMATS
from runtime.rules import rule_names

__all__ = ["main"]

PROG = "swarm-replay"
#: exit code when some compared command differs
EXIT_DIFFERENT = 1

EPILOG = f"""\
recordings: {', '.join(RECORDING_FORMATS)} (what --record writes on swarm-runtime, swarm-sim and
  swarm-sil; also a mavutil telemetry log or a python-can / candump log of the same traffic)

examples:
  swarm-sil --lockstep --robots 3 --record runs/sil.tlog        # writes runs/sil.robot1.tlog ...
  {PROG} runs/sil.robot1.tlog --model runtime/models/dispersion.onnx   # exit 0: identical
  {PROG} runs/sil.robot1.tlog --model new.onnx --show 10               # exit 1: lists differences

exact: lockstep recordings replay bit for bit; real-time ones follow the recorded times
(see docs/record_replay.md).  Give --guard and --lockstep-timeout as the recorded run had them.

exit codes: 0 identical, 1 commands differ (or an internal error), 2 refused input.
"""


def _parser() -> argparse.ArgumentParser:
    p = command_parser(PROG, "Replay a recorded run into a fresh runtime with a policy; compare the commands it "
                             "sends with the recorded ones.", epilog=EPILOG,
                       quiet_help="print only the verdict line")
    p.add_argument("recording", type=Path, metavar="FILE", help="the recording (" + ", ".join(RECORDING_FORMATS) + ")")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--model", metavar="FILE.onnx|DIR|rule:TASK",
                       help="the policy to replay: an ONNX file written by swarm-export, a folder written by "
                            "swarm-export --target c99 (runs its compiled C), or " + ", ".join(rule_names()))
    which.add_argument("--task", help="replay the policy shipped for this task")
    p.add_argument("--robot-id", type=int, metavar="N", help="replay only this robot (default: every robot recorded)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", action="store_true", default=None, help="replay in lockstep (default: as recorded)")
    mode.add_argument("--realtime", action="store_false", dest="lockstep", help="replay on the real-time timer")
    p.add_argument("--lockstep-timeout", type=float, default=1.0, metavar="S",
                   help="the recorded runtime's --lockstep-timeout (default 1.0; swarm-sil uses 5.0)")
    p.add_argument("--guard", default="on", metavar="on|off", help="the recorded runtime's safety guard (default on)")
    p.add_argument("--show", type=non_negative_int, default=5, metavar="K", help="differences to print per robot (default 5)")
    p.add_argument("--log", type=Path, metavar="FILE", help="the replayed runtime's tick log (JSON lines, as --log)")
    return p


def _command_text(cmd: WheelCommand | None) -> str:
    if cmd is None:
        return "none"
    return f"action {cmd.action} ({cmd.linear_mps:g} m/s, {cmd.angular_radps:g} rad/s)"


@command(PROG)
def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    setup_logging(args, default=logging.WARNING)
    from runtime.files import check_output_path
    from runtime.policies import open_policy
    from runtime.recording_reader import read_recording
    from runtime.replay import ReplaySettings, recorded_robots, replay_robot

    if args.robot_id is not None and not 1 <= args.robot_id <= MAX_ROBOT_ID:
        raise ConfigError(f"--robot-id must be in 1..{MAX_ROBOT_ID}; got {args.robot_id}")
    if args.show < 0:
        raise ConfigError(f"--show must be >= 0; got {args.show}")
    if not args.lockstep_timeout > 0:
        raise ConfigError(f"--lockstep-timeout must be > 0 seconds; got {args.lockstep_timeout}")
    settings = ReplaySettings(lockstep=args.lockstep, lockstep_timeout_s=args.lockstep_timeout,
                              guard=parse_guard(args.guard))
    recording = read_recording(args.recording)
    robots = recorded_robots(recording.entries)
    if not robots:
        raise ConfigError(f"{args.recording}: no WheelCommands in it: nothing to compare (record a runtime's or "
                          "the bridge's link, not a firmware-only capture)")
    if args.robot_id is not None:
        if args.robot_id not in robots:
            raise ConfigError(f"{args.recording}: no WheelCommands of robot {args.robot_id}; robots recorded: "
                              + ", ".join(map(str, robots)))
        robots = [args.robot_id]
    policy = open_policy(args.model, task=args.task)
    log_file: TextIO | None = None
    if args.log is not None:
        try:
            log_file = open(check_output_path(args.log), "w", buffering=1, encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot write --log {args.log}: {exc.strerror or exc}") from None
    # the replayed runtime's own warnings repeat what the recorded run already did; the levels
    # are put back afterwards (loggers are process-wide: a caller in the same process keeps its own)
    quietened = {} if args.verbose else {
        robot_id: logging.getLogger(f"runtime.robot{robot_id}") for robot_id in robots}
    previous_levels = {robot_id: logger.level for robot_id, logger in quietened.items()}
    for logger in quietened.values():
        logger.setLevel(logging.ERROR)
    try:
        results = [replay_robot(recording, robot_id, policy, settings, tick_log=log_file) for robot_id in robots]
    finally:
        for robot_id, logger in quietened.items():
            logger.setLevel(previous_levels[robot_id])
        if log_file is not None:
            with contextlib.suppress(OSError):
                log_file.close()
    compared = sum(r.compared for r in results)
    differing = sum(r.differing for r in results)
    if not args.quiet:
        print(f"{PROG}: {args.recording} ({recording.description}, {len(recording.entries)} records), "
              f"policy {getattr(policy, 'path', None) or args.model or args.task}")
        for r in results:
            extra = f", {r.unmatched} replayed without a recorded command" if r.unmatched else ""
            print(f"  robot {r.robot_id} ({'lockstep' if r.lockstep else 'real time'}, {r.inputs} inputs): "
                  f"{r.compared} commands compared, {r.identical} identical, {r.differing} differ{extra}")
            for d in r.differences[:args.show]:
                print(f"    seq {d.seq}: recorded {_command_text(d.recorded)}, replayed {_command_text(d.replayed)}")
    if compared == 0:
        return fail(PROG, f"{args.recording}: no policy commands recorded (only stops): nothing to compare")
    if differing:
        print(f"{PROG}: {differing} of {compared} commands differ")
        return EXIT_DIFFERENT
    print(f"{PROG}: identical: {compared} of {compared} commands")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
