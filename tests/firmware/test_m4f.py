"""The firmware library builds for a Cortex-M4F (an e-puck2's STM32F407) and fits its flash with room to spare.

Needs ``arm-none-eabi-gcc`` (Debian: gcc-arm-none-eabi) and ``make``; skipped without them.
Strict C99 warnings are errors there too; MAVLink-only, CAN-only and both transports link with
HAL stubs, newlib-nano and --gc-sections.
"""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from sim_bridge.sil.fitl.firmware_build import FIRMWARE_DIR

#: flash the library may take, with everything it links: a tenth of an STM32F407's 1 MB
FLASH_BUDGET_BYTES = 100_000
#: RAM: the state (swarm_fw_t) and the stubs' receive buffer, a fraction of its 192 KB
RAM_BUDGET_BYTES = 16_000


def test_the_library_builds_for_a_cortex_m4f_within_its_budget(tmp_path):
    if shutil.which("arm-none-eabi-gcc") is None or shutil.which("make") is None:
        pytest.skip("arm-none-eabi-gcc or make is not installed (apt install gcc-arm-none-eabi make)")
    done = subprocess.run(["make", "-s", "-C", str(FIRMWARE_DIR), "m4f-size", f"BUILD={tmp_path}",
                           f"PYTHON={sys.executable}"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    rows = [line.split() for line in done.stdout.splitlines() if line.strip().endswith(".elf")]
    sizes = {row[-1].rsplit("/", 1)[-1]: (int(row[0]), int(row[1]), int(row[2])) for row in rows}
    assert set(sizes) == {"m4f-mavlink.elf", "m4f-can.elf", "m4f-both.elf"}
    for name, (text, data, bss) in sizes.items():
        assert text + data <= FLASH_BUDGET_BYTES, f"{name}: {text + data} B of flash"
        assert data + bss <= RAM_BUDGET_BYTES, f"{name}: {data + bss} B of RAM"
    assert sizes["m4f-can.elf"][0] < sizes["m4f-mavlink.elf"][0] < sizes["m4f-both.elf"][0]
