"""A signing key others can read is refused by both ends, with the fix in the message."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from mavkit.signing import SigningKeyError, read_key_file, write_key_file

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def open_key(tmp_path: Path) -> Path:
    path = write_key_file(tmp_path / "link.key")
    os.chmod(path, 0o644)
    return path


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o620])
def test_a_key_file_its_group_or_others_can_access_is_refused(tmp_path, mode):
    # GIVEN a valid key file WHEN its group or others may read or write it
    path = write_key_file(tmp_path / "k.key")
    os.chmod(path, mode)
    # THEN reading it is refused, naming the mode and the fix, never the key
    with pytest.raises(SigningKeyError, match=rf"mode {mode:04o}.*chmod 600") as err:
        read_key_file(path)
    assert path.read_text().strip() not in str(err.value)
    # AND after the fix it is read
    os.chmod(path, 0o600)
    assert len(read_key_file(path)) == 32


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True, timeout=60)


def test_the_stub_refuses_a_0644_key_in_one_line(open_key):
    # GIVEN a 0644 key WHEN the stub is started with it THEN it exits 2 with one line naming chmod 600
    proc = _run("-m", "sitl_stub", "--bind", "127.0.0.1:14999", "--signing-key", str(open_key), "--duration-s", "1")
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "chmod 600" in lines[0] and "Traceback" not in proc.stderr


def test_the_companion_refuses_a_0644_key_before_any_flight(open_key, tmp_path):
    # GIVEN a 0644 key WHEN `companion fly` is started with it THEN it exits 2 at once, one line, no output folder
    out = tmp_path / "run"
    proc = _run("-m", "companion.cli", "fly", "--connect", "udpin://127.0.0.1:9", "--signing-key", str(open_key),
                "--out", str(out), "--timeout-s", "5")
    assert proc.returncode == 2, proc.stderr
    assert "chmod 600" in proc.stderr and "Traceback" not in proc.stderr
    assert not out.exists()
