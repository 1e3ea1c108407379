"""swarm-keygen: a new swarm key the runtime reads, private, never over an old one."""

from __future__ import annotations

import os
import stat
import subprocess
import sys

from runtime.keygen import KEY_BYTES, main
from runtime.keys import load_signing_key


def test_keygen_writes_a_private_key_the_runtime_loads(tmp_path, capsys):
    path = tmp_path / "swarm.key"
    old_umask = os.umask(0o022)  # a permissive umask must not make the key readable by others
    try:
        assert main([str(path)]) == 0
    finally:
        os.umask(old_umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert len(path.read_bytes()) == KEY_BYTES
    assert load_signing_key(None, path) == path.read_bytes()
    assert "--signing-key" in capsys.readouterr().out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["swarm.key"]  # no temporary file left


def test_two_keys_differ(tmp_path):
    assert main([str(tmp_path / "a.key")]) == 0 and main([str(tmp_path / "b.key")]) == 0
    assert (tmp_path / "a.key").read_bytes() != (tmp_path / "b.key").read_bytes()


def test_an_existing_file_is_refused_in_one_line_and_left_alone(tmp_path, capsys):
    path = tmp_path / "swarm.key"
    path.write_bytes(b"the key in use")
    assert main([str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("swarm-keygen: error: ") and "exists" in err
    assert path.read_bytes() == b"the key in use"


def test_a_dangling_symlink_is_refused_too(tmp_path, capsys):
    link = tmp_path / "swarm.key"
    link.symlink_to(tmp_path / "elsewhere")
    assert main([str(link)]) == 2
    assert not (tmp_path / "elsewhere").exists()


def test_a_missing_folder_is_one_line(tmp_path, capsys):
    assert main([str(tmp_path / "no" / "swarm.key")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "does not exist" in err


def test_python_m_runs_it(tmp_path):
    done = subprocess.run([sys.executable, "-m", "runtime.keygen", str(tmp_path / "k.key")],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    again = subprocess.run([sys.executable, "-m", "runtime.keygen", str(tmp_path / "k.key")],
                           capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and again.stderr.count("\n") == 1
