"""One SIL layout, one run: the claim a bridge holds on its ports (sim_bridge.sil.layout_claim)."""

from __future__ import annotations

import pytest

from sim_bridge.sil.config import SilConfig, free_port_base, link_plan
from sim_bridge.sil.layout_claim import LayoutClaim, LayoutInUse


@pytest.mark.parametrize("link", ["can", "mavlink"])
def test_a_held_layout_is_refused_in_one_line_naming_port_base_and_free_again_once_released(link) -> None:
    base = free_port_base(3)
    plan = link_plan(link, base, 3)
    with LayoutClaim(plan, 3):
        with pytest.raises(LayoutInUse) as refused:
            LayoutClaim(plan, 3)
        message = str(refused.value)
        assert "\n" not in message and "--port-base" in message and f"port {base + 1}" in message
        with pytest.raises(LayoutInUse):  # overlapping ports are the same buses: refused too
            LayoutClaim(link_plan(link, base + 2, 3), 3)
        LayoutClaim(link_plan(link, base + 3, 3), 3).close()  # the next block is another layout
    LayoutClaim(plan, 3).close()  # released: a later run takes it


def test_the_claim_is_tcp_so_the_robots_own_udp_sockets_still_open_beside_it() -> None:
    from runtime.links import open_link

    base = free_port_base(2)
    plan = link_plan("can", base, 2)
    with LayoutClaim(plan, 2):
        for robot in (1, 2):
            open_link(plan.runtime_address(robot), robot_id=robot, role="runtime").close()
        open_link(link_plan("mavlink", base, 2).bridge_address(1), role="bridge").close()


def test_a_user_named_bus_template_has_no_ports_to_claim() -> None:
    plan = link_plan("can:socketcan:vcan{id}", None, 3)
    claim = LayoutClaim(plan, 3)
    claim.close()
    assert plan.ports(3) == []


def test_swarm_sil_refuses_a_held_layout_before_any_process_starts() -> None:
    from sim_bridge.sil.launcher import preflight

    base = free_port_base(2)
    config = SilConfig(n_robots=2, link="can", port_base=base, model="rule:dispersion")
    with LayoutClaim(config.plan, 2), pytest.raises(LayoutInUse, match="in use by another run.*--port-base"):
        preflight(config)
