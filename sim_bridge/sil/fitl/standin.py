"""C firmware robots to test against: ``swarm-fw-standin`` processes driven by a real-time twin.

:class:`StandinSwarm` is a ``swarm-sil --firmware c`` run without runtimes
(:class:`~sim_bridge.sil.launcher.SilRun` with ``runtimes=False``): the bridge keeps the
physics, each robot's C firmware waits on its link for a runtime -- the HIL suite's, or any
``swarm-runtime`` -- as a lab's robot would.  ``python -m sim_bridge.sil.fitl.standin`` starts
them by hand and prints the ``pytest hil_tests`` line that tests them.
"""

from __future__ import annotations

import time
from pathlib import Path

from runtime.errors import ConfigError
from runtime.protocol import SIL_HOST
from sim_bridge.sil.config import SilConfig, free_port_base
from sim_bridge.sil.fitl.c_firmware import CFirmware
from sim_bridge.sil.launcher import SilRun

__all__ = ["StandinSwarm"]


class StandinSwarm:
    """``n_robots`` C firmware robots driven by the twin, waiting for runtimes (or the HIL suite) to talk to them.

    The bridge (real time, the episode as long as ``steps``) keeps the physics on the port
    base; robot k's firmware listens on ``mavlink:udpin:127.0.0.1:{port_base + k}``
    (:attr:`firmware_link`, a template with ``{id}`` for ``--firmware-link``).
    ``test_commands``: the firmware obeys the bring-up test commands (pause frames, reboot).
    ``env``: the children's environment (default: this process's).  A context manager;
    :meth:`stop` ends every process.
    """

    def __init__(self, work_dir: Path, n_robots: int = 2, *, port_base: int | None = None,
                 key_file: Path | None = None, test_commands: bool = True, steps: int = 20000,
                 task: str = "dispersion", env: dict[str, str] | None = None) -> None:
        if port_base is None:
            port_base = free_port_base(n_robots, step=100, first=0)  # the physics port is the base
        if port_base % 100 or n_robots > 99:
            raise ConfigError("the port base must be a multiple of 100 (robot k listens on port base + k)")
        self.work_dir, self.n_robots, self.port_base = work_dir, n_robots, port_base
        config = SilConfig(task=task, n_robots=n_robots, port_base=port_base, steps=steps, stop_when_settled=False,
                           join_timeout_s=0.0, signing_key_file=key_file, work_dir=work_dir, keep_logs=True,
                           firmware="c")
        self._run = SilRun(config, firmware=CFirmware(test_commands), env=env)

    @property
    def firmware_link(self) -> str:
        """The runtime side of robot ``{id}``'s link (a ``--firmware-link`` template)."""
        return f"mavlink:udpout:{SIL_HOST}:{self.port_base // 100}{{id:02d}}"

    def __enter__(self) -> "StandinSwarm":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self, ready_timeout_s: float = 60.0) -> None:
        """The bridge, then every robot's firmware; returns once each firmware has started."""
        deadline = time.monotonic() + ready_timeout_s
        self._run.start(runtimes=False)
        try:
            for k in range(1, self.n_robots + 1):
                log = self.work_dir / f"firmware{k}.jsonl"
                while not (log.exists() and '"start"' in log.read_text()):
                    if time.monotonic() > deadline:
                        raise ConfigError(f"firmware {k} did not start: "
                                          f"{(self.work_dir / f'firmware{k}.out').read_text()[-500:]}")
                    time.sleep(0.05)
        except BaseException:
            self.stop()
            raise

    def stop(self) -> None:
        self._run.stop()


# ---- python -m sim_bridge.sil.fitl.standin: C firmware robots for a HIL run by hand -----------------
def main(argv: list[str] | None = None) -> int:
    """Start C firmware robots driven by the twin and wait; print the ``--firmware-link`` to test them with."""
    import signal
    import tempfile

    from runtime.cli_args import SIGNING_KEY_OPTION, add_signing_key_option, command_parser, fail, positive_int, setup_logging
    from runtime.errors import SwarmError

    prog = "python -m sim_bridge.sil.fitl.standin"
    p = command_parser(prog, "Robots running the reference C firmware, their physics the twin's, until Ctrl-C: "
                             "a stand-in for a lab's robots (pytest hil_tests --firmware-link ...).")
    p.add_argument("--robots", type=positive_int, default=2, metavar="N", help="how many (robot ids 1..N; default 2)")
    p.add_argument("--port-base", type=int, default=None, metavar="P",
                   help="a multiple of 100: robot k listens on 127.0.0.1:P+k, the physics port is P (default: free)")
    add_signing_key_option(p, "the swarm key: sign the links", dest="signing_key_file")
    p.add_argument("--no-test-commands", action="store_true", help="the firmware ignores the bring-up test commands")
    p.add_argument("--logs", type=Path, default=None, metavar="DIR", help="keep the processes' logs in DIR")
    args = p.parse_args(argv)
    setup_logging(args)
    work = args.logs if args.logs is not None else Path(tempfile.mkdtemp(prefix="swarm-c-firmware-"))
    work.mkdir(parents=True, exist_ok=True)
    stopping: list[int] = []
    signal.signal(signal.SIGTERM, lambda signum, frame: stopping.append(signum))
    try:
        swarm = StandinSwarm(work, args.robots, port_base=args.port_base, key_file=args.signing_key_file,
                             test_commands=not args.no_test_commands)
        swarm.start()
    except SwarmError as exc:
        return fail(prog, str(exc))
    ids = ",".join(str(k) for k in range(1, args.robots + 1))
    key = f" {SIGNING_KEY_OPTION} {args.signing_key_file}" if args.signing_key_file else ""
    tests = "" if args.no_test_commands else " --firmware-test-commands"
    print(f"{args.robots} C firmware robots running (logs {work}); test them with:\n"
          f"  pytest hil_tests --firmware-link '{swarm.firmware_link}' --robot-ids {ids}{key}{tests}", flush=True)
    try:
        while not stopping:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        swarm.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
