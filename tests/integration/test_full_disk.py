"""A full disk: refused before arming; filled during the flight, the flight goes on and metrics.json
is written (where, reported). Judged from the stub's truth CSV.

Three real ways to run out of room: a small tmpfs mounted for the test (needs root; those tests
skip otherwise), ``/dev/full`` (every write fails with ENOSPC) and a file-size limit
(``RLIMIT_FSIZE``) set on the companion's own process, which fails every write past the limit with
EFBIG - the tlog stops mid-flight - and needs no privilege.
"""

from __future__ import annotations

import csv
import errno
import json
import os
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from mavkit.background_writer import BackgroundWriter
from companion.outputs import OutputError, OutputFolder
from sitl_stub.launch import StubProcess, free_udp_port

REPO = Path(__file__).resolve().parents[2]


def _mount_tmpfs(path: Path, size: str) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.strip() or proc.returncode}")
    return path


@pytest.fixture
def small_fs(tmp_path):
    """A mounter of real tmpfs file systems of a given size (unmounted after the test)."""
    mounted: list[Path] = []

    def mount(name: str, size: str) -> Path:
        mounted.append(_mount_tmpfs(tmp_path / name, size))
        return mounted[-1]

    yield mount
    for path in mounted:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def _fill(fs: Path) -> None:
    """Fill the file system to the last byte."""
    with (fs / "filler.bin").open("wb", buffering=0) as fh:
        try:
            while True:
                fh.write(b"\0" * 4096)
        except OSError:
            pass


def test_background_writer_on_a_full_disk_neither_blocks_nor_raises(small_fs):
    # GIVEN a 64 KB file system WHEN 1 MB is written through the background writer
    fs = small_fs("fs", "64k")
    w = BackgroundWriter(fs / "x.bin")
    accepted = sum(w.write(b"\1" * 1000) for _ in range(1000))
    w.close()
    # THEN every write returned (no exception), the error is kept, and what did not fit is counted
    assert accepted > 0
    assert w.error == os.strerror(28)  # ENOSPC
    assert w.dropped_bytes > 0 and (fs / "x.bin").stat().st_size <= 64 * 1024


def test_background_writer_on_dev_full_neither_blocks_nor_raises():
    # GIVEN /dev/full (every write fails with ENOSPC) WHEN 1 MB is written through the background writer
    w = BackgroundWriter("/dev/full", max_pending_bytes=64 * 1024)
    results = [w.write(b"\1" * 1000) for _ in range(1000)]
    w.flush()
    w.close()
    # THEN every write returned a verdict (none raised), the error is ENOSPC, kept once, and every
    # byte not written is counted as dropped
    assert w.error == os.strerror(errno.ENOSPC)
    assert w.written_bytes + w.dropped_bytes == 1000 * 1000 and w.dropped_bytes > 0
    assert not all(results)  # the bounded queue or the error dropped writes instead of blocking


def test_a_folder_that_cannot_be_created_is_refused_in_one_line(tmp_path):
    # GIVEN an --out below /dev/full (a device, not a folder) WHEN the folder is prepared
    folder = OutputFolder(Path("/dev/full") / "run")
    # THEN one OutputError naming the folder, nothing else
    with pytest.raises(OutputError, match=r"^cannot create the output folder /dev/full/run: "):
        folder.prepare(1000)


def test_a_folder_without_room_is_refused_in_one_line_and_not_left_behind(small_fs):
    fs = small_fs("fs", "64k")
    folder = OutputFolder(fs / "run")
    with pytest.raises(OutputError, match=r"has \d+ KB free; this flight's outputs need about .* MB.*--out"):
        folder.prepare(5_000_000)
    assert not (fs / "run").exists()


def _truth(path: Path) -> dict:
    rows = [r for r in csv.DictReader(path.open()) if None not in r.values()]
    alt = [-float(r["pos_d_m"]) for r in rows]
    return {"max_alt_m": max(alt, default=0.0), "final_alt_m": alt[-1] if alt else 0.0,
            "crashed": any(r["crashed"] == "1" for r in rows)}


def _companion(port: int, out: Path, env: dict, *, max_file_bytes: int | None = None) -> subprocess.Popen:
    def limit() -> None:  # in the child: no file it writes may grow past max_file_bytes
        resource.setrlimit(resource.RLIMIT_FSIZE, (max_file_bytes, max_file_bytes))

    return subprocess.Popen([sys.executable, "-m", "companion.cli", "fly", "--connect", f"udpin://127.0.0.1:{port}",
                             "--dob", "cdob", "--out", str(out), "--timeout-s", "120"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=limit if max_file_bytes is not None else None)


def _env(tmp_path: Path) -> dict:
    fallback = tmp_path / "tmp"
    fallback.mkdir(exist_ok=True)
    return dict(os.environ, TMPDIR=str(fallback))


def _stub(port: int, truth: Path, *extra: str) -> StubProcess:
    return StubProcess(["--seed", "2", "--bind", f"127.0.0.1:{free_udp_port()}", "--connect",
                        f"udpout:127.0.0.1:{port}", "--truth-csv", str(truth), *extra])


def test_a_full_out_folder_is_refused_before_arming(small_fs, tmp_path):
    # GIVEN a full 64 KB file system as --out, and a real-time stub
    fs = small_fs("out", "64k")
    _fill(fs)
    port = free_udp_port()
    truth = tmp_path / "truth.csv"
    with _stub(port, truth, "--duration-s", "8"):
        # WHEN `companion fly --out` is started on it
        proc = _companion(port, fs / "run", _env(tmp_path))
        _stdout, stderr = proc.communicate(timeout=60)
    # THEN it refuses with one clear line and exit 1, and the vehicle never left the ground (truth)
    assert proc.returncode == 1, stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: output folder") and "free" in lines[0], stderr
    assert "Traceback" not in stderr
    assert _truth(truth)["max_alt_m"] < 0.05


@pytest.mark.slow
def test_a_disk_filled_during_the_flight_the_flight_completes_and_metrics_are_written(small_fs, tmp_path):
    # GIVEN an 8 MB file system as --out (room for the flight's expected outputs), a real-time stub
    fs = small_fs("out", "8m")
    out = fs / "run"
    port = free_udp_port()
    truth = tmp_path / "truth.csv"
    env = _env(tmp_path)
    with _stub(port, truth):
        proc = _companion(port, out, env)
        # WHEN, 5 s into the flight (in the air), something else fills the disk to the last byte
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and _alt(truth) < 0.5:
            time.sleep(0.1)
        filler = threading.Thread(target=_fill, args=(fs,))
        filler.start()
        filler.join()
        stdout, stderr = proc.communicate(timeout=120)
    # THEN the flight went on to deliver the box and land (exit 0; truth: landed, no crash)
    assert proc.returncode == 0, stderr[-3000:]
    t = _truth(truth)
    assert not t["crashed"] and t["max_alt_m"] > 0.8 and t["final_alt_m"] < 0.05
    assert "Traceback" not in stderr
    # AND metrics.json and events.json are in --out (the reserve kept room for them), and say where
    # everything went: the tlog stopped (ENOSPC, reported once), the rest in the reported fallback
    m = json.loads((out / "metrics.json").read_text())
    assert m["delivered"] is True and m["reason"] == "delivered"
    assert m["tlog_error"] == os.strerror(28)
    assert stderr.count("flight.tlog: write failed") == 1
    fallback = m["outputs"]["fallback"]
    assert fallback and Path(fallback).is_relative_to(Path(env["TMPDIR"])), m["outputs"]
    assert (Path(fallback) / "signals.csv").stat().st_size > 0
    assert json.loads((out / "events.json").read_text())["reason"] == "delivered"
    assert f"written instead to {fallback}" in stdout


def _alt(truth: Path) -> float:
    if not truth.exists():
        return 0.0
    lines = truth.read_text().splitlines()
    for line in reversed(lines[1:]):
        parts = line.split(",")
        if len(parts) >= 12:
            return -float(parts[3])
    return 0.0


@pytest.mark.soak  # over 20 s; the disk filled mid-flight is in the default run
@pytest.mark.slow
def test_a_file_size_limit_stops_the_tlog_mid_flight_and_the_flight_completes(tmp_path):
    # GIVEN a companion process that may not grow any file past 300 KB (RLIMIT_FSIZE: the tlog, at
    # about 26 KB/s, reaches it mid-flight; signals.csv, about 0.7 MB, can be written nowhere), and
    # a real-time stub recording its truth
    limit_bytes = 300 * 1024
    out = tmp_path / "run"
    port = free_udp_port()
    truth = tmp_path / "truth.csv"
    env = _env(tmp_path)
    with _stub(port, truth):
        # WHEN the delivery is flown
        proc = _companion(port, out, env, max_file_bytes=limit_bytes)
        stdout, stderr = proc.communicate(timeout=180)
    # THEN the flight went on to deliver and land (exit 0; truth: airborne, landed, no crash)
    assert proc.returncode == 0, stderr[-3000:]
    t = _truth(truth)
    assert not t["crashed"] and t["max_alt_m"] > 0.8 and t["final_alt_m"] < 0.05, t
    assert "Traceback" not in stderr
    # AND the tlog stopped at the limit with EFBIG, reported once, while the flight went on
    m = json.loads((out / "metrics.json").read_text())
    assert m["delivered"] is True and m["reason"] == "delivered"
    assert m["tlog_error"] == os.strerror(errno.EFBIG)
    assert stderr.count("flight.tlog: write failed") == 1
    assert (out / "flight.tlog").stat().st_size <= limit_bytes
    # AND metrics.json and events.json are in --out; what could be written nowhere is named there
    events = json.loads((out / "events.json").read_text())
    assert events["reason"] == "delivered"
    assert [text for _t, text in events["events"] if text.startswith("flight.tlog stopped: File too large")]
    assert any(e.startswith("signals.csv: File too large") for e in m["outputs"]["errors"]), m["outputs"]
    assert m["outputs"]["fallback"] is None  # nothing could go there: no empty folder is left or named
    assert "flight.tlog stopped during the flight: File too large" in stdout
