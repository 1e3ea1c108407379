"""What the C firmware is generated from: the Python reference, never numbers written twice.

* ``firmware/include/swarm_generated.h`` is what ``scripts/gen_firmware_header.py`` writes from
  runtime/protocol.py, the contract, the messages and can_codec's struct tables;
* the MAVLink C headers are mavgen's, from the same dialect the Python module is generated
  from: every message id and CRC_EXTRA of the C table equals the Python dialect's;
* ``firmware/Makefile`` builds the same sources as the Python build helper.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from runtime.links.dialect import swarm as dialect
from sim_bridge.sil.fitl import firmware_build

ROOT = Path(__file__).resolve().parents[2]


def test_the_committed_header_is_what_the_generator_writes_from_the_python_tables():
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / "gen_firmware_header.py"), "--check"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr


def test_the_generated_header_names_the_python_values():
    text = (ROOT / "firmware" / "include" / "swarm_generated.h").read_text()
    from runtime import protocol
    from runtime.links import can_codec

    assert f"#define SWARM_FIRMWARE_TIMEOUT_MS {round(protocol.FIRMWARE_TIMEOUT_S * 1000)}\n" in text
    assert f"#define SWARM_MAVLINK_MAX_DATAGRAM_BYTES {protocol.MAVLINK_MAX_DATAGRAM_BYTES}\n" in text
    assert f"#define SWARM_CAN_SENSOR_PAYLOAD_BYTES {can_codec._SENSOR.size} " in text


def test_the_mavlink_c_headers_are_mavgens_from_the_dialect_the_python_uses(tmp_path):
    headers = firmware_build.generate_mavlink_headers(tmp_path / "mavlink")
    table = (headers / "swarm" / "swarm.h").read_text()
    crcs = re.search(r"#define MAVLINK_MESSAGE_CRCS \{(.*)\}\n", table).group(1)
    entries = {int(m.group(1)): int(m.group(2)) for m in re.finditer(r"\{(\d+), (\d+),", crcs)}
    python = {msgid: cls.crc_extra for msgid, cls in dialect.mavlink_map.items()}
    assert entries == python
    assert (headers / "swarm" / "mavlink_msg_swarm_sensor_frame.h").exists()


def test_the_makefile_builds_the_sources_the_build_helper_builds():
    makefile = (ROOT / "firmware" / "Makefile").read_text()

    def listed(name: str) -> tuple[str, ...]:
        match = re.search(rf"^{name}\s*:?=\s*((?:[^\n]*\\\n)*[^\n]*)", makefile, re.M)
        assert match, f"{name} is not set in firmware/Makefile"
        return tuple(match.group(1).replace("\\\n", " ").split())

    assert listed("LIB_SRCS") == firmware_build.LIBRARY_SOURCES
    assert listed("STANDIN_SRCS") == firmware_build.STANDIN_SOURCES
    assert listed("FUZZ_SRCS") == firmware_build.FUZZ_SOURCES


def test_the_firmware_and_the_package_carry_one_version(standin_program):
    import tomllib

    with open(ROOT / "pyproject.toml", "rb") as f:
        version = tomllib.load(f)["project"]["version"]
    done = subprocess.run([str(standin_program), "--version"], capture_output=True, text=True, timeout=30)
    assert done.returncode == 0 and done.stdout.strip() == f"swarm-fw-standin {version}"


def test_the_stand_in_takes_the_key_as_every_command_does(standin_program, tmp_path):
    done = subprocess.run([str(standin_program), "--help"], capture_output=True, text=True, timeout=30)
    assert "--signing-key FILE" in done.stdout and "--key-file" not in done.stdout
    for option in ("--signing-key", "--key-file"):  # the old spelling still reads the key (one more release)
        refused = subprocess.run([str(standin_program), "--robot-id", "1", "--link", "mavlink:udpin:127.0.0.1:9",
                                  option, str(tmp_path / "none.key")], capture_output=True, text=True, timeout=30)
        assert refused.returncode == 2 and refused.stderr.startswith("swarm-fw-standin: error: --signing-key ")
