"""Which addresses stay on this machine (runtime.links.locality), and swarm-sim's refusal of the others unsigned."""

from __future__ import annotations

import pytest

from runtime.errors import ConfigError
from runtime.links.locality import is_local_address, require_signing

LOCAL = [
    "memory:swarm",
    "can:virtual:swarm",
    "mavlink:udpout:127.0.0.1:14603",
    "mavlink:udpin:127.0.0.1:14603",
    "mavlink:udpin:127.5.6.7:14603",
    "mavlink:udpout:[::1]:14603",
    "mavlink:udpout:localhost:14603",
    "can:udp_multicast:[ff01::1]:43113",  # IPv6 interface-local scope never leaves the host
    "can:udp_multicast:ff11::7",
    "can:udp_multicast",  # the default group: interface-local (runtime.protocol.CAN_UDP_GROUP)
    "can:udp_multicast:[ff11::239:74:163:2]:43203",  # the SIL default layout, robot 3
    "mavlink:mcast:[ff11::239:0:0:0]:14550",  # the SIL neighbour radio's group
    "mavlink:mcast:[ff01::5]:14550",
]
NOT_LOCAL = [
    "mavlink:udpin:0.0.0.0:14600",  # every interface
    "mavlink:udpout:192.168.1.20:14550",
    "mavlink:udpout:robot7.lan:14550",  # a name may resolve anywhere
    "mavlink:mcast:239.0.0.1:14550",
    "mavlink:udpbcast:192.168.1.255:14550",
    "mavlink:serial:/dev/ttyAMA0:115200",  # may be a telemetry radio
    "can:udp_multicast:239.74.163.2:43203",  # IPv4 multicast, TTL 1: the local subnet hears it
    "mavlink:mcast:[ff02::1]:14550",  # link-local scope: the wire
    "mavlink:mcast:[ff15::1]:14550",  # site-local scope
    "can:udp_multicast:[ff15::1]:43113",  # site-local scope
    "can:socketcan:can0",
    "can:pcan:PCAN_USBBUS1",
]


@pytest.mark.parametrize("address", LOCAL)
def test_local_addresses(address):
    assert is_local_address(address)


@pytest.mark.parametrize("address", NOT_LOCAL)
def test_addresses_other_machines_reach(address):
    assert not is_local_address(address)


def test_unsigned_non_local_links_need_insecure_which_warns_loudly(caplog):
    require_signing(LOCAL, signed=False, insecure=False, key_option="--signing-key")  # nothing to refuse
    require_signing(NOT_LOCAL, signed=True, insecure=False, key_option="--signing-key")  # signed: fine
    with pytest.raises(ConfigError, match="mavlink:mcast:239.0.0.1:14550 is reachable.*--signing-key FILE.*--insecure"):
        require_signing(["memory:x", "mavlink:mcast:239.0.0.1:14550", None], signed=False, insecure=False,
                        key_option="--signing-key")
    require_signing(["mavlink:mcast:239.0.0.1:14550"], signed=False, insecure=True, key_option="--signing-key")
    assert [r.levelname for r in caplog.records] == ["WARNING"] and "INSECURE" in caplog.records[0].getMessage()


def test_swarm_sim_refuses_unsigned_can_buses_on_a_named_lan_group_before_it_opens_anything(tmp_path, capsys):
    from sim_bridge.sil.cli import sim_main

    lan = "can:udp_multicast:239.74.163.2:432{id:02d}"  # the user names an IPv4 group: the subnet hears it
    code = sim_main(["--task", "dispersion", "--robots", "3", "--link", lan, "--json", str(tmp_path / "s.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "can:udp_multicast:239.74.163.2:43201" in err[0] and "--insecure" in err[0]
    assert "--signing-key " in err[0]  # the one spelling of every command
