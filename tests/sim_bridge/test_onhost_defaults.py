"""Every default address of a SIL run, swarm-sim, swarm-runtime, the tests and the benchmarks stays on this machine.

A default that resolves to a LAN address or an IPv4 multicast group (which reaches the subnet)
fails here; such addresses are used only when a user names them (issue 20).  Locality is
:func:`runtime.links.locality.is_local_address` for link addresses, loopback for bare hosts.
"""

from __future__ import annotations

import dataclasses
import inspect
import ipaddress
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from runtime.links.locality import is_local_address
from runtime.protocol import CAN_UDP_GROUP, LINK_KINDS, SIL_HOST, SIL_RADIO_GROUP, sil_firmware_address
from sim_bridge.sil.config import BridgeConfig, LinkPlan, link_plan
from sim_bridge.world.twin import MAX_ROBOTS

REPO = Path(__file__).resolve().parents[2]


def _loopback(host: str) -> bool:
    return host == "localhost" or ipaddress.ip_address(host.strip("[]")).is_loopback


def _default_link_addresses() -> dict[str, str]:
    """(where it is used) -> address, for every default link address this repository chooses."""
    from runtime.cli import _parser, _resolve_links
    from sim_bridge.sil.fitl.c_firmware import CFirmware
    from sim_bridge.sil.launcher import SilConfig
    from tests.support.network import radio_address

    found: dict[str, str] = {}
    for kind in LINK_KINDS:
        plan = link_plan(kind, n_robots=MAX_ROBOTS)
        for robot in (1, MAX_ROBOTS):
            found[f"swarm-sim --link {kind}, robot {robot}, bridge"] = plan.bridge_address(robot)
            found[f"swarm-sim --link {kind}, robot {robot}, runtime"] = plan.runtime_address(robot)
        for option in ([], ["--link", kind]):
            args = _parser().parse_args(["--robot-id", "3", *option])
            found[f"swarm-runtime {' '.join(option) or '(no --firmware-link)'}"] = _resolve_links(args)[0]
    c_run = CFirmware().prepare(SilConfig(link="can", firmware="c"))
    assert c_run.neighbour_link is not None
    found["swarm-sil --link can --firmware c, neighbour radio"] = c_run.neighbour_link
    found["tests: radio_address()"] = radio_address()
    sys.path.insert(0, str(REPO / "benchmarks"))
    try:
        import bench_sil  # noqa: PLC0415 - a script beside the tests, not a package
    finally:
        sys.path.remove(str(REPO / "benchmarks"))
    for link in LINK_KINDS:
        found[f"benchmarks/bench_sil.py --link {link}, runtimes' radio"] = bench_sil._neighbour_link("runtimes", link)
    return found


_DEFAULTS = sorted(_default_link_addresses().items())


# ids name the default, not the address: some defaults are random (a radio of a run's own)
@pytest.mark.parametrize("where, address", _DEFAULTS, ids=[where for where, _ in _DEFAULTS])
def test_every_default_link_address_is_local(where: str, address: str) -> None:
    assert is_local_address(address), f"{where}: the default {address} reaches other machines"


def test_every_default_host_is_loopback() -> None:
    from sim_bridge.sil.views.live_view import parse_live_view_address
    from sim_bridge.sil.fitl.physics_port import PhysicsPort

    hosts = {
        "SIL_HOST (bridge --listen, runtime udpout)": SIL_HOST,
        "LinkPlan.listen_host": LinkPlan("mavlink", 14600).listen_host,
        "BridgeConfig.listen_host": BridgeConfig(task="dispersion", n_robots=3).listen_host,
        "--live-view PORT": parse_live_view_address("8765")[0],
        "physics port (--firmware external)": inspect.signature(PhysicsPort).parameters["host"].default,
    }
    exposed = {where: host for where, host in hosts.items() if not _loopback(host)}
    assert not exposed, f"defaults that listen beyond this machine: {exposed}"


def test_the_default_groups_are_interface_local_and_a_named_lan_group_is_not() -> None:
    for group in (CAN_UDP_GROUP, SIL_RADIO_GROUP):
        ip = ipaddress.ip_address(group)
        assert ip.version == 6 and ip.is_multicast and ip.packed[1] & 0x0F == 1, group  # ff?1::/16
    assert not is_local_address("can:udp_multicast:239.74.163.2:43201")  # python-can's IPv4 group: the subnet
    assert not is_local_address(sil_firmware_address("can", 1, "runtime", group="239.74.163.2"))


def test_swarm_sil_with_every_default_sends_nothing_it_would_warn_about() -> None:
    """The launcher's own check (``swarm-sil`` warns INSECURE for these): empty for the defaults."""
    from runtime.links.locality import non_local_addresses
    from sim_bridge.sil.launcher import SilConfig

    for link in LINK_KINDS:
        config = SilConfig(link=link)
        plan = config.plan
        addresses = [*(plan.runtime_address(k) for k in range(1, config.n_robots + 1)),
                     *(plan.bridge_address(k) for k in range(1, config.n_robots + 1)), config.neighbour_link]
        assert non_local_addresses(addresses) == [], link


def test_a_user_named_lan_group_or_address_is_still_warned_about() -> None:
    """Moving the defaults changed no rule: what the user names off-host still needs a key or --insecure."""
    from runtime.errors import ConfigError
    from runtime.links.locality import require_signing

    plan = link_plan("can:udp_multicast:239.74.163.2:432{id:02d}", n_robots=2)
    assert plan.bridge_address(2) == "can:udp_multicast:239.74.163.2:43202"
    with pytest.raises(ConfigError, match="239.74.163.2:43201 .*reachable from other machines"):
        require_signing([plan.bridge_address(1)], signed=False, insecure=False, key_option="--signing-key")
    everywhere = dataclasses.replace(LinkPlan("mavlink", 14600), listen_host="0.0.0.0")  # swarm-sim --listen 0.0.0.0
    assert not is_local_address(everywhere.bridge_address(1)) and is_local_address(everywhere.runtime_address(1))


_OPEN_DEFAULTS = """
from runtime.links import LinkError, open_link
from runtime.protocol import sil_firmware_address, sil_radio_address
for address, role in ((sil_firmware_address("can", 1, "runtime"), "runtime"), (sil_radio_address(45123), "neighbour")):
    try:
        open_link(address, robot_id=1, role=role).close()
        print("OPENED", address)
    except LinkError as exc:
        print(exc)
"""


@pytest.mark.slow  # a fresh interpreter in a fresh namespace: ~5 s
@pytest.mark.skipif(shutil.which("unshare") is None or os.geteuid() != 0,
                    reason="a network namespace of its own needs unshare(1) and root")
def test_without_ipv6_multicast_the_defaults_fail_in_one_line_naming_the_way_out() -> None:
    """A namespace holding only ``lo`` (a container with no network) cannot join the interface-local groups."""
    proc = subprocess.run(["unshare", "--net", sys.executable, "-c", _OPEN_DEFAULTS], capture_output=True, text=True,
                          timeout=60, env={**os.environ, "PYTHONPATH": str(REPO)})
    lines = [line for line in proc.stdout.splitlines() if line.strip()]
    assert len(lines) == 2, proc.stdout + proc.stderr
    for line in lines:
        assert "cannot join multicast group ff11::" in line and "no interface for IPv6 multicast" in line, line
        assert "--link 'can:socketcan:vcan{id}'" in line


def _ethernet(ethertype: int, payload: bytes, vlan: bool = False) -> bytes:
    tag = struct.pack("!HH", 0x8100, 7) if vlan else b""
    return bytes(12) + tag + struct.pack("!H", ethertype) + payload


def test_the_off_host_capture_attributes_a_frame_to_the_run_by_its_port_or_group() -> None:
    """The filter of hil_tests/test_onhost.py's count: what it would call the run's (and what not)."""
    from tests.support.capture import frame_of_run

    def ipv4_udp(dst: str, sport: int, dport: int) -> bytes:
        header = bytes([0x45, 0, 0, 28, 0, 0, 0, 0, 1, 17, 0, 0]) + bytes(4) + ipaddress.IPv4Address(dst).packed
        return _ethernet(0x0800, header + struct.pack("!HHHH", sport, dport, 8, 0))

    def ipv6_udp(dst: str, dport: int) -> bytes:
        header = bytes(4) + struct.pack("!HBB", 8, 17, 1) + bytes(16) + ipaddress.IPv6Address(dst).packed
        return _ethernet(0x86DD, header + struct.pack("!HHHH", 40000, dport, 8, 0))

    ports, groups = {43201, 43202}, {str(ipaddress.ip_address(CAN_UDP_GROUP))}
    assert frame_of_run(ipv4_udp("239.74.163.2", 50000, 43201), ports, groups)  # the old default group, our port
    assert frame_of_run(ipv4_udp("192.0.2.7", 43202, 9), ports, groups)  # from one of our ports to the LAN
    assert frame_of_run(ipv6_udp(CAN_UDP_GROUP, 1), ports, groups)  # to our group, whatever the port
    vlan = _ethernet(0x0800, ipv4_udp("10.0.0.1", 1, 43201)[14:], vlan=True)
    assert frame_of_run(vlan, ports, groups)
    assert not frame_of_run(ipv4_udp("239.74.163.2", 50000, 21705), ports, groups)  # another process's run
    assert not frame_of_run(ipv6_udp("ff02::16", 0), ports, groups)  # MLD and the like
    assert not frame_of_run(_ethernet(0x0806, bytes(28)), ports, groups)  # ARP
