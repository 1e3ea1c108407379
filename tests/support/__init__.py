"""Test support: the one home of fakes, builders and helpers the test suites and benchmarks share.

Modules (everything is also importable from ``tests.support`` itself):

* :mod:`tests.support.fakes`      :class:`FakeClock`, a clock the test moves by hand;
* :mod:`tests.support.links`      :func:`memory_link`: a ``memory:`` link and the
  :class:`LinkRecorder` that sees what it sends;
* :mod:`tests.support.network`    :func:`free_udp_port`, :func:`udp_port_is_free`;
* :mod:`tests.support.policies`   the test policy: :func:`make_test_model` (seeded, untrained, exported
  like a shipped model), :func:`make_test_network`, :func:`export_test_network`;
* :mod:`tests.support.records`    record builders on the wire grids: :func:`random_sensor_frame`,
  :func:`neighbour_state_near`, :func:`sensor_frame`, :func:`on_reading_grid`, :func:`as_float32`;
* :mod:`tests.support.wire`       :func:`split_mavlink_frames`;
* :mod:`tests.support.keys`       :func:`write_key_file`: signing key files, private (0600) as required;
* :mod:`tests.support.logs`       :func:`read_jsonl` / :func:`parse_jsonl` for tick logs;
* :mod:`tests.support.processes`  :class:`Processes` a test starts and the leak check
  (:func:`tagged_processes`, :func:`assert_nothing_left_behind`);
* :mod:`tests.support.rig`        the SIL / HIL rig: :class:`Rig`, :func:`firmware`,
  :func:`observe_sensor_frames`;
* :mod:`tests.support.attacks`    the security suite's instruments: :class:`AttackWindow` (a rogue
  run inside a SIL episode, the runtimes' counters before and during it), :func:`run_attack`
  (one such episode), :func:`udp_ports_of`;
* :mod:`tests.support.can_rogue`  a rogue program on one robot's CAN bus (spoofed link sequence
  numbers, forged first frames, unauthenticated / forged / replayed frames); not imported here.

Conftest modules hold only fixtures and pytest hooks; they call into this package.
Nothing here imports torch, pybullet or the simulator at import time.
"""

from tests.support.attacks import AttackWindow, udp_ports_of
from tests.support.fakes import FakeClock
from tests.support.keys import PRIVATE_FILE_MODE, write_key_file
from tests.support.links import LinkRecorder, memory_link
from tests.support.logs import parse_jsonl, read_jsonl
from tests.support.network import ANY_INTERFACE, LOOPBACK, free_udp_port, udp_port_is_free
from tests.support.policies import export_test_network, make_test_model, make_test_network
from tests.support.processes import (
    LEAK_GRACE_S,
    SESSION_TAG_ENV,
    Processes,
    UsedPorts,
    assert_nothing_left_behind,
    tagged_processes,
)
from tests.support.records import (
    TEST_ROBOT,
    as_float32,
    neighbour_state_near,
    on_reading_grid,
    random_sensor_frame,
    sensor_frame,
)
from tests.support.rig import Firmware, Rig, firmware, observe_sensor_frames
from tests.support.wire import split_mavlink_frames

__all__ = [
    "AttackWindow",
    "udp_ports_of",
    "FakeClock",
    "PRIVATE_FILE_MODE",
    "write_key_file",
    "LinkRecorder",
    "memory_link",
    "parse_jsonl",
    "read_jsonl",
    "ANY_INTERFACE",
    "LOOPBACK",
    "free_udp_port",
    "udp_port_is_free",
    "export_test_network",
    "make_test_model",
    "make_test_network",
    "LEAK_GRACE_S",
    "SESSION_TAG_ENV",
    "Processes",
    "UsedPorts",
    "assert_nothing_left_behind",
    "tagged_processes",
    "TEST_ROBOT",
    "as_float32",
    "neighbour_state_near",
    "on_reading_grid",
    "random_sensor_frame",
    "sensor_frame",
    "Firmware",
    "Rig",
    "firmware",
    "observe_sensor_frames",
    "split_mavlink_frames",
]
