"""The runtimes' own neighbour link (hardware style) instead of the bridge's radio."""

from __future__ import annotations

import pytest
from tests.support.logs import read_jsonl
from tests.support.network import radio_address

from sim_bridge.sil.launcher import SilConfig, free_port_base, run_sil

pytestmark = [pytest.mark.twin, pytest.mark.slow]


def test_runtimes_on_a_shared_multicast_neighbour_link_hear_each_other_without_the_bridge(varied_model, used,
                                                                                         tmp_path):
    n = 3
    base = free_port_base(n)
    used.ports += [base + k for k in range(1, n + 1)]
    logs = tmp_path / "logs"
    config = SilConfig(task="dispersion", n_robots=n, steps=10, model=varied_model, port_base=base,
                       stop_when_settled=False, neighbour_link=radio_address(),
                       work_dir=logs, keep_logs=True)
    report = run_sil(config)
    assert report.ok and report.summary["radio"]["relayed"] == 0
    for k in range(1, n + 1):
        ticks = [line for line in read_jsonl(logs / f"robot{k}.jsonl") if line.get("event") == "tick"]
        heard = {nb["id"] for line in ticks for nb in line["neighbours"]}
        assert heard == set(range(1, n + 1)) - {k}
        assert read_jsonl(logs / f"robot{k}.jsonl")[-1]["links"]["neighbour"]["received"] > 0
