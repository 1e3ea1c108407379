"""swarm-runtime's MAVLink interop options: --mavlink-frame (docs/protocol_mavlink.md section 5.3)."""

from __future__ import annotations

import pytest

from runtime.cli import main


@pytest.mark.parametrize("argv, needle", [
    (["--mavlink-frame", "ned"], "argument --mavlink-frame: invalid choice: 'ned' (choose from 'body_ned', 'body_frd', "
                                 "'local_ned')"),
    (["--link", "can", "--mavlink-frame", "body_frd"], "--mavlink-frame applies to a MAVLink firmware link"),
])
def test_a_bad_velocity_frame_is_one_line_and_exit_2(argv, needle, capsys):
    assert main(["--robot-id", "3", *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("swarm-runtime: error: ") and needle in err, err


def test_the_frame_reaches_the_firmware_link(monkeypatch):
    """--mavlink-frame becomes the firmware link's velocity_frame (and nothing is passed without it)."""
    import runtime.links as links

    opened = []

    def fake_open(address, **options):
        opened.append((address, options))
        raise links.LinkError("stop here")  # refused: one line, exit 2, before anything runs

    monkeypatch.setattr(links, "open_link", fake_open)
    assert main(["--robot-id", "3", "--model", "rule:dispersion", "--mavlink-frame", "local_ned"]) == 2
    assert main(["--robot-id", "3", "--model", "rule:dispersion"]) == 2
    assert opened[0][1]["velocity_frame"] == "local_ned" and "velocity_frame" not in opened[1][1]
