"""Atomic output files get the mode a plain open would give them: 0666 less the umask, or the replaced file's."""

from __future__ import annotations

import os
import stat

import pytest

from runtime.files import atomic_output, atomic_write_text, process_umask


@pytest.fixture
def umask():
    previous = os.umask(0o022)
    os.umask(previous)

    def set_mask(mask: int) -> None:
        os.umask(mask)

    yield set_mask
    os.umask(previous)


def mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.mark.parametrize("mask, expected", [(0o022, 0o644), (0o027, 0o640), (0o002, 0o664), (0o077, 0o600)])
def test_a_new_file_honours_the_umask_like_open_does(tmp_path, umask, mask, expected):
    umask(mask)
    assert process_umask() == mask
    atomic_write_text(tmp_path / "report.json", "{}")
    with open(tmp_path / "plain.json", "w") as fh:
        fh.write("{}")
    assert mode(tmp_path / "report.json") == mode(tmp_path / "plain.json") == expected


def test_a_replaced_file_keeps_its_mode(tmp_path, umask):
    umask(0o022)
    target = tmp_path / "model.onnx"
    target.write_text("old")
    os.chmod(target, 0o640)
    with atomic_output(target) as tmp:
        tmp.write_text("new")
    assert target.read_text() == "new" and mode(target) == 0o640
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
