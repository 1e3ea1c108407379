"""The live top view: a real bridge (scripted runtimes, real sockets), real HTTP, a real headless Chromium.

The browser tests need Chromium (Debian's ``chromium`` package); where it is missing they
are skipped with that reason.  The screenshot each run takes is kept in pytest's temporary
folder and its path is printed.
"""

from __future__ import annotations

import json
import re
import shutil
import socket
import subprocess
import threading
import time
import urllib.request

import numpy as np
import pytest

from runtime.errors import ConfigError
from sim_bridge.sil.bridge import Bridge, BridgeConfig
from sim_bridge.sil.launcher import free_port_base
from sim_bridge.sil.views.live_view import LiveView, parse_live_view_address
from tests.sim_bridge.scripted_runtime import LinearPolicy, ScriptedRuntime

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="no chromium on this machine (apt-get install chromium)")


def _config(n: int, **kw) -> BridgeConfig:
    defaults = dict(task="dispersion", n_robots=n, link="mavlink", port_base=free_port_base(n), lockstep=True, seed=5,
                    max_steps=25, join_timeout_s=10.0, stop_when_settled=False)
    defaults.update(kw)
    return BridgeConfig(**defaults)


def _view(config: BridgeConfig) -> LiveView:
    return LiveView("127.0.0.1", 0, run={"task": config.task, "n_robots": config.n_robots,
                                         "mode": "lockstep" if config.lockstep else "realtime", "faults": "none"})


def _runtimes(config: BridgeConfig, **options) -> list[ScriptedRuntime]:
    rts = [ScriptedRuntime(config.plan.runtime_address(k), k, LinearPolicy(1), lockstep=config.lockstep, **options)
           for k in range(1, config.n_robots + 1)]
    for rt in rts:
        rt.start()
    for rt in rts:
        assert rt.ready.wait(5.0)
    return rts


def _get(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=5.0) as answer:
        return json.load(answer)


def _chromium(url: str, *args: str) -> subprocess.CompletedProcess:
    """Headless Chromium on ``url``; virtual time lets the page poll and draw before it is read."""
    return subprocess.run(
        [CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run", "--virtual-time-budget=4000",
         *args, url],
        capture_output=True, text=True, timeout=90,
    )


def test_the_live_view_address_is_port_or_host_and_port():
    assert parse_live_view_address("8765") == ("127.0.0.1", 8765)
    assert parse_live_view_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_live_view_address("[::1]:0") == ("::1", 0)
    for bad in ("", "http", "1.2.3.4:", ":80", "70000", "host:-1"):
        with pytest.raises(ConfigError, match=r"--live-view takes \[HOST:\]PORT"):
            parse_live_view_address(bad)


def test_state_json_follows_a_real_time_run_while_a_stalled_browser_waits():
    """Real time, 15 ticks: the page's JSON shows every robot as the run goes; a client that connects and
    never sends its request, and one that polls ten times faster than the page does, do not make the bridge
    overrun a tick.  (The polling client runs in this process, so its own loop competes with the bridge for
    the interpreter; a browser is another process.)"""
    config = _config(4, lockstep=False, max_steps=15)
    seen: list[dict] = []
    with Bridge(config) as bridge:
        view = bridge.observers.add(_view(config).start())
        rts = _runtimes(config)
        stalled = socket.create_connection(("127.0.0.1", view.port))  # says nothing: its request thread waits
        stop = threading.Event()

        def poll() -> None:
            since = 0
            while not stop.is_set():
                state = _get(f"{view.url}state.json?since={since}")
                since += len(state["history"]["values"])
                seen.append(state)
                stop.wait(0.02)  # the page polls every 200 ms

        poller = threading.Thread(target=poll, daemon=True)
        poller.start()
        try:
            summary = bridge.run()
        finally:
            stop.set()
            poller.join(5.0)
            stalled.close()
            for rt in rts:
                rt.stop()
        final = _get(view.url + "state.json")
        bridge.observers.close()
    assert summary["steps"] == 15 and summary["overruns"] == 0
    ticks = sorted({s["tick"] for s in seen if s["tick"] is not None})
    assert len(ticks) >= 5, f"the view should show the run as it goes; saw ticks {ticks}"
    assert all(len(s["robots"]) == 4 for s in seen if s["tick"] is not None)
    # the history arrives once, in order: what the polls collected is every tick's D_T/n
    history = [v for s in seen for v in s["history"]["values"]]
    expected = [summary["initial_discrepancy_per_robot"]] + [d / 4 for d in summary["total_discrepancy"]]
    assert history == pytest.approx(expected[: len(history)])
    assert final["tick"] == 15 and len(final["history"]["values"]) == 16
    np.testing.assert_allclose([[r["x"], r["y"], r["yaw"]] for r in final["robots"]], summary["trajectory"][-1])
    assert {e["kind"] for e in final["events"]} >= {"joined"}


@needs_chromium
def test_headless_chromium_draws_every_robot_of_a_lockstep_run(tmp_path, capsys):
    """The page a user opens: the status line says how many robots it drew, the screenshot shows them."""
    from PIL import Image

    n = 5
    config = _config(n)
    with Bridge(config) as bridge:
        view = bridge.observers.add(_view(config).start())
        rts = _runtimes(config)
        try:
            summary = bridge.run()
            bridge.observers.finish(summary)
        finally:
            for rt in rts:
                rt.stop()
        state = _get(view.url + "state.json")
        dom = _chromium(view.url, "--dump-dom")
        shot = tmp_path / "live_view.png"
        picture = _chromium(view.url, "--window-size=1040,760", f"--screenshot={shot}")
        bridge.observers.close()
    with capsys.disabled():
        print(f"\nlive view screenshot: {shot}")
    assert dom.returncode == 0, dom.stderr[-2000:]
    status = re.search(r'<p id="status"([^>]*)>([^<]*)</p>', dom.stdout)
    assert status is not None, dom.stdout[-2000:]
    attributes, text = status.groups()
    assert f'data-robots="{n}"' in attributes, text
    assert f'data-links="{len(state["links"])}"' in attributes and len(state["links"]) >= n - 1, text
    assert f"tick {summary['steps']} " in text and "run ended: step_limit" in text
    assert f"<title>swarm live: dispersion tick {summary['steps']}, {n} robots</title>" in dom.stdout
    assert picture.returncode == 0 and shot.stat().st_size > 5000, picture.stderr[-2000:]
    # robots are drawn as near-black discs: a page that drew none has (almost) no such pixels
    pixels = np.asarray(Image.open(shot).convert("L"))
    top_view = pixels[40:560, 10:535]  # the top-view canvas (520 x 520 below the heading)
    assert (top_view < 40).sum() > n * 200, "the screenshot's top view shows no robots"


@needs_chromium
def test_the_page_waits_for_the_first_tick_and_draws_nothing_before(tmp_path):
    config = _config(3)
    with _view(config) as view:  # no bridge tick yet
        state = _get(view.url + "state.json")
        dom = _chromium(view.url, "--dump-dom")
    assert state["tick"] is None and state["robots"] == []
    assert 'data-robots="0"' in dom.stdout and "waiting for the bridge's first tick" in dom.stdout


def test_swarm_sim_refuses_a_busy_live_view_port_in_one_line(tmp_path, capsys):
    from sim_bridge.sil.cli import sim_main

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        code = sim_main(["--task", "dispersion", "--robots", "3", "--port-base", str(free_port_base(3)),
                         "--live-view", str(port), "--json", str(tmp_path / "summary.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith(f"swarm-sim: error: --live-view 127.0.0.1:{port}: "), err
    assert not (tmp_path / "summary.json").exists()


def test_an_observer_that_fails_is_dropped_and_the_run_goes_on(caplog):
    class Broken:
        calls = 0

        def observe(self, snapshot) -> None:
            Broken.calls += 1
            raise RuntimeError("boom")

        def finish(self, summary) -> None:
            pass

        def close(self) -> None:
            pass

    config = _config(3, max_steps=6)
    with Bridge(config) as bridge:
        bridge.observers.add(Broken())
        rts = _runtimes(config)
        try:
            started = time.monotonic()
            summary = bridge.run()
        finally:
            for rt in rts:
                rt.stop()
    assert summary["steps"] == 6 and Broken.calls == 1 and time.monotonic() - started < 30
    assert "gets no more ticks" in caplog.text
