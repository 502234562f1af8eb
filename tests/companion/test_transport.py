"""MavlinkTransport against real peer processes: UDP both ways, a pty as a serial port, tlog read back."""

from __future__ import annotations

import asyncio
import json
import os
import random
import socket
import sys
import textwrap
import time

import pytest
from pymavlink import mavutil

from companion.mavlink.transport import TransportError, open_transport, set_realtime_priority
from mavkit.url import UrlError

# A peer that talks plain pymavlink (mavutil): it sends N heartbeats from (1, 1) interleaved
# with garbage datagrams, then counts the HEARTBEATs it receives from (1, 191) for a while.
_UDP_PEER = textwrap.dedent("""
    import json, sys, time, socket
    from pymavlink import mavutil
    url, n, garbage = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    conn = mavutil.mavlink_connection(url, source_system=1, source_component=1)
    got = 0
    if url.startswith("udpin"):
        conn.recv_match(type="HEARTBEAT", blocking=True, timeout=10)   # learn the peer first
        got += 1
    for i in range(n):
        conn.mav.heartbeat_send(2, 12, 1, 3 << 16, 3)
        if garbage:
            conn.write(b"\\xfd\\x20" + bytes(range(40)))     # bad frame
            conn.write(b"hello, not mavlink")              # bad prefix
        time.sleep(0.01)
    deadline = time.time() + 3.0
    while time.time() < deadline and got < n:
        m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if m is not None and m.get_srcComponent() == 191:
            got += 1
    print(json.dumps({"got": got}))
""")


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _run_peer(*args: str) -> asyncio.subprocess.Process:
    return await asyncio.create_subprocess_exec(sys.executable, "-c", _UDP_PEER, *args,
                                                stdout=asyncio.subprocess.PIPE)


async def _answer_heartbeats(transport, received, n: int, timeout_s: float = 10.0) -> None:
    """Reply with one heartbeat per heartbeat received until n were answered."""
    answered = 0
    deadline = time.monotonic() + timeout_s
    while answered < n and time.monotonic() < deadline:
        if len(received) > answered:
            transport.send(transport.mav.heartbeat_encode(18, 8, 0, 0, 4))
            answered += 1
        else:
            await asyncio.sleep(0.005)


@pytest.mark.parametrize("garbage", [False, True])
async def test_udpin_against_a_pymavlink_process(garbage):
    # GIVEN our udpin transport and a separate pymavlink process sending first (with or without garbage)
    port = _free_udp_port()
    received = []
    transport = await open_transport(f"udpin:127.0.0.1:{port}", received.append, source_component=191)
    try:
        peer = await _run_peer(f"udpout:127.0.0.1:{port}", "20", str(int(garbage)))
        # WHEN we answer every heartbeat to whoever spoke last
        await _answer_heartbeats(transport, received, 20)
        out, _ = await asyncio.wait_for(peer.communicate(), 20)
    finally:
        await transport.close()
    # THEN every good packet arrived, the garbage was counted and dropped, and the peer heard us
    assert [m.get_type() for m in received] == ["HEARTBEAT"] * 20
    assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 1 and m.autopilot == 12 for m in received)
    assert transport.stats.rx_packets == 20
    assert transport.stats.rx_bad_packets == (40 if garbage else 0)
    assert (transport.stats.rx_bad_bytes > 0) == garbage
    assert json.loads(out)["got"] == 20


async def test_udpout_sends_first_to_a_listening_process():
    # GIVEN a pymavlink process listening (udpin), who cannot speak until we do
    port = _free_udp_port()
    received = []
    peer = await _run_peer(f"udpin:127.0.0.1:{port}", "10", "0")
    transport = await open_transport(f"udpout:127.0.0.1:{port}", received.append)
    try:
        # WHEN we send heartbeats first, then answer what comes back
        deadline = time.monotonic() + 10
        while not received and time.monotonic() < deadline:
            transport.send(transport.mav.heartbeat_encode(18, 8, 0, 0, 4))
            await asyncio.sleep(0.05)
        await _answer_heartbeats(transport, received, 10)
        out, _ = await asyncio.wait_for(peer.communicate(), 20)
    finally:
        await transport.close()
    # THEN the peer heard us and we heard its ten heartbeats
    assert len(received) == 10
    assert json.loads(out)["got"] >= 10


async def test_tlog_is_read_back_by_mavutil(tmp_path):
    # GIVEN two transports talking over UDP, the first one recording a tlog
    port = _free_udp_port()
    tlog = tmp_path / "logs" / "link.tlog"
    got_a, got_b = [], []
    t_start = time.time()
    a = await open_transport(f"udpin:127.0.0.1:{port}", got_a.append, source_component=191, tlog_path=tlog)
    b = await open_transport(f"udpout:127.0.0.1:{port}", got_b.append, source_component=1)
    try:
        # WHEN b sends 5 positions, a answers with 3 heartbeats, and garbage flies in between
        for i in range(5):
            b.send(b.mav.local_position_ned_encode(100 + i, 1.0 * i, 0.0, -1.0, 0.0, 0.0, 0.0))
            b.send_bytes(b"\xfe\x05junk")
        while len(got_a) < 5:
            await asyncio.sleep(0.005)
        for _ in range(3):
            a.send(a.mav.heartbeat_encode(18, 8, 0, 0, 4))
        while len(got_b) < 3:
            await asyncio.sleep(0.005)
    finally:
        await a.close()
        await b.close()
    t_end = time.time()
    # THEN mavutil reads back exactly the 8 good packets, in order, wall-clock stamped
    log = mavutil.mavlink_connection(str(tlog))
    msgs = []
    while (m := log.recv_match()) is not None:
        msgs.append(m)
    assert [m.get_type() for m in msgs] == ["LOCAL_POSITION_NED"] * 5 + ["HEARTBEAT"] * 3
    assert [m.time_boot_ms for m in msgs[:5]] == [100, 101, 102, 103, 104]
    assert all(m.get_srcComponent() == 191 for m in msgs[5:])
    stamps = [m._timestamp for m in msgs]
    assert stamps == sorted(stamps) and t_start - 1 <= stamps[0] and stamps[-1] <= t_end + 1


async def test_serial_over_a_pty_with_a_peer_process():
    # GIVEN a pseudo-terminal: we open its slave as a serial port, a separate process holds the master
    master, slave = os.openpty()
    slave_path = os.ttyname(slave)
    peer_code = textwrap.dedent("""
        import os, sys, time
        from pymavlink.dialects.v20 import common as ml
        fd = int(sys.argv[1])
        mav = ml.MAVLink(None, srcSystem=1, srcComponent=1)
        out = b""
        for i in range(10):
            out += b"\\x00\\x55garbage" + mav.attitude_encode(i, 0.1, 0.2, 0.3, 0, 0, 0).pack(mav)
            mav.seq += 1
        os.write(fd, out)
        got = b""
        deadline = time.time() + 5
        while time.time() < deadline and len(got) < 21 * 3:
            got += os.read(fd, 1024)
        msgs = ml.MAVLink(None).parse_buffer(got) or []
        print(sum(1 for m in msgs if m.get_type() == "HEARTBEAT"))
    """)
    received = []
    transport = await open_transport(f"serial:{slave_path}:115200", received.append)
    try:
        for _ in range(3):
            transport.send(transport.mav.heartbeat_encode(18, 8, 0, 0, 4))
        # WHEN the peer writes 10 ATTITUDE packets, each after garbage, and reads our heartbeats
        peer = await asyncio.create_subprocess_exec(sys.executable, "-c", peer_code, str(master),
                                                    pass_fds=(master,), stdout=asyncio.subprocess.PIPE)
        out, _ = await asyncio.wait_for(peer.communicate(), 20)
        deadline = time.monotonic() + 5
        while len(received) < 10 and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
    finally:
        await transport.close()
        os.close(master)
        os.close(slave)
    # THEN all 10 arrive despite the garbage, which is counted, and the peer decoded our 3 heartbeats
    assert [m.time_boot_ms for m in received] == list(range(10))
    assert transport.stats.rx_bad_packets >= 10
    assert int(out) == 3


@pytest.mark.parametrize("url,error,match", [
    ("serial:/dev/does-not-exist:921600", TransportError, "cannot open serial port"),
    ("tcp:127.0.0.1:5760", UrlError, "unknown scheme"),
    ("udpin:127.0.0.1:99999", UrlError, "out of range"),
])
async def test_bad_links_give_clear_errors(url, error, match):
    # GIVEN a link that cannot be opened WHEN opening it THEN a clear error, no traceback from the loop
    with pytest.raises(error, match=match):
        await open_transport(url, lambda m: None)


async def test_port_in_use_is_a_transport_error():
    # GIVEN a UDP port already bound by someone else WHEN binding it THEN TransportError names the link
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        with pytest.raises(TransportError, match=f"udpin:127.0.0.1:{port}: cannot open UDP socket"):
            await open_transport(f"udpin:127.0.0.1:{port}", lambda m: None)


async def test_send_after_close_and_before_peer_is_counted_not_raised(tmp_path):
    # GIVEN a udpin link nobody has spoken to
    transport = await open_transport(f"udpin:127.0.0.1:{_free_udp_port()}", lambda m: None,
                                     tlog_path=tmp_path / "x.tlog")
    hb = transport.mav.heartbeat_encode(18, 8, 0, 0, 4)
    # WHEN sending before a peer, then after close (twice)
    assert transport.send(hb) is False
    await transport.close()
    await transport.close()
    assert transport.send(hb) is False
    # THEN both drops are counted, nothing raised, and the tlog is closed empty
    assert transport.stats.tx_no_peer == 1 and transport.stats.tx_errors == 1
    assert transport.closed and (tmp_path / "x.tlog").stat().st_size == 0


async def test_a_failing_handler_does_not_stop_the_link():
    # GIVEN a consumer that raises on every second message
    port = _free_udp_port()
    seen = []

    def handler(m):
        seen.append(m)
        if len(seen) % 2:
            raise RuntimeError("consumer bug")

    a = await open_transport(f"udpin:127.0.0.1:{port}", handler)
    b = await open_transport(f"udpout:127.0.0.1:{port}", lambda m: None)
    try:
        # WHEN 6 packets arrive THEN all 6 reach the handler
        for i in range(6):
            b.send(b.mav.system_time_encode(i, i))
        deadline = time.monotonic() + 5
        while len(seen) < 6 and time.monotonic() < deadline:
            await asyncio.sleep(0.005)
    finally:
        await a.close()
        await b.close()
    assert [m.time_boot_ms for m in seen] == list(range(6))


@pytest.mark.parametrize("sysid,compid", [(0, 191), (1, 256), (1.5, 1)])
async def test_bad_source_ids_are_refused(sysid, compid):
    # GIVEN an impossible MAVLink id WHEN opening THEN ValueError names it
    with pytest.raises(ValueError, match="must be an integer in 1..255"):
        await open_transport("udpin:127.0.0.1:1", lambda m: None, source_system=sysid, source_component=compid)



def _count_system_time(messages):
    return sum(1 for m in messages if m.get_type() == "SYSTEM_TIME")


async def _until(predicate, timeout_s):
    deadline = time.monotonic() + timeout_s
    while not predicate() and time.monotonic() < deadline:
        await asyncio.sleep(0.005)


@pytest.mark.parametrize("seed", [1, 2, 3])
async def test_random_datagrams_never_break_decoding(seed):
    # GIVEN 300 random datagrams (some starting with a MAVLink magic byte), each followed by a valid packet
    rng = random.Random(seed)
    port = _free_udp_port()
    got = []
    a = await open_transport(f"udpin:127.0.0.1:{port}", got.append)
    b = await open_transport(f"udpout:127.0.0.1:{port}", lambda m: None)
    try:
        for i in range(300):
            junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
            if rng.random() < 0.5:
                junk = bytes([rng.choice((0xFD, 0xFE))]) + junk
            b.send_bytes(junk)
            b.send(b.mav.system_time_encode(i, i))
            if i % 10 == 9:
                # flow control: a loaded machine can overflow the socket buffer, which is UDP's
                # loss, not the decoder's; wait until the receiver has taken this batch
                await _until(lambda: _count_system_time(got) > i, timeout_s=5.0)
        await _until(lambda: _count_system_time(got) >= 300, timeout_s=5.0)
    finally:
        await a.close()
        await b.close()
    # THEN every valid packet is delivered in order, and the junk is counted, not raised
    good = [m.time_boot_ms for m in got if m.get_type() == "SYSTEM_TIME"]
    assert good == list(range(300))
    assert a.stats.rx_bad_packets + a.stats.rx_unknown >= 250


def test_realtime_priority_round_trip_or_clear_refusal():
    # GIVEN this process WHEN asking for SCHED_FIFO THEN it is granted and undone, or refused with False
    granted = set_realtime_priority(True, 5)
    try:
        assert os.sched_getscheduler(0) == (os.SCHED_FIFO if granted else os.SCHED_OTHER)
    finally:
        set_realtime_priority(False)
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
    with pytest.raises(ValueError, match="1..99"):
        set_realtime_priority(True, 0)
