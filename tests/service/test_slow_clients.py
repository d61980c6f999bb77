"""Slow and hostile connections against a real ``resworld serve`` (service/connections.py, body rate).

Each case is a bounded hostile client on raw sockets, followed by a well-behaved
request that must get 200, while the attack is still open where that is the point.
The attackers and the well-behaved client use different loopback source addresses
(127.0.0.2, 127.0.0.3, ...: all of 127/8 is loopback on Linux), so the per-address
cap tells them apart exactly as it would tell two hosts apart. Every socket is closed.
"""

from __future__ import annotations

import contextlib
import json
import select
import socket
import time
from typing import Iterator

import httpx
import pytest

from resworld_fleet.process import ServerProcess
from tests.service.conftest import SERVER_SETTINGS, drive, frame_json

HEADER_TIMEOUT_S = 3.0
MAX_HEADER_BYTES = 4096
MAX_CONNECTIONS = 24
PER_CLIENT = 6
INFLIGHT = 4
SHARE = 2
SLOW = {
    **SERVER_SETTINGS,
    "RESWORLD_MAX_BATCH_SIZE": "2",
    "RESWORLD_HEADER_TIMEOUT_S": str(HEADER_TIMEOUT_S),
    "RESWORLD_MAX_HEADER_BYTES": str(MAX_HEADER_BYTES),
    "RESWORLD_MAX_CONNECTIONS": str(MAX_CONNECTIONS),
    "RESWORLD_MAX_CONNECTIONS_PER_CLIENT": str(PER_CLIENT),
    "RESWORLD_MAX_INFLIGHT_REQUESTS": str(INFLIGHT),
    "RESWORLD_MAX_RECEIVING_PER_CLIENT": str(SHARE),
    "RESWORLD_MAX_BODY_BYTES": "2000000",
    "RESWORLD_BODY_TIMEOUT_S": "60",  # far beyond the test: only the body rate can cut a trickle in time
    "RESWORLD_MIN_BODY_RATE_BYTES_S": "2000",
    "RESWORLD_BODY_RATE_GRACE_S": "0.5",
}
GOOD = "127.0.0.2"  # the well-behaved client's address


@pytest.fixture(scope="module", params=["httptools", "h11"])
def server(request, warp_model):
    """A server on each HTTP parser: both must keep every bound (service/connections.py)."""
    with ServerProcess(warp_model.model_dir, {**SLOW, "RESWORLD_HTTP_PARSER": request.param}) as srv:
        yield srv


@contextlib.contextmanager
def sockets() -> Iterator[list[socket.socket]]:
    """A list to put attack sockets in; all of them are closed when the block ends."""
    opened: list[socket.socket] = []
    try:
        yield opened
    finally:
        for sock in opened:
            sock.close()


def connect(server: ServerProcess, source: str, opened: list[socket.socket]) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", server.port), timeout=20, source_address=(source, 0))
    opened.append(sock)
    return sock


def read_all(sock: socket.socket) -> bytes:
    """Everything until the server closes the connection (a reset after its reply ends it too)."""
    chunks = []
    with contextlib.suppress(ConnectionResetError):
        while chunk := sock.recv(65536):
            chunks.append(chunk)
    return b"".join(chunks)


def envelope(reply: bytes) -> dict:
    return json.loads(reply.partition(b"\r\n\r\n")[2])["error"]


def healthy(server: ServerProcess) -> int:
    with httpx.Client(transport=httpx.HTTPTransport(local_address=GOOD), timeout=30) as client:
        return client.get(server.url + "/healthz").status_code


def plan_status(server: ServerProcess, frame_body: dict) -> int:
    with httpx.Client(transport=httpx.HTTPTransport(local_address=GOOD), timeout=60) as client:
        return client.post(server.url + "/v1/plan", json=frame_body).status_code


def test_connections_beyond_the_per_client_cap_are_refused(server):
    with sockets() as opened:
        held = [connect(server, "127.0.0.3", opened) for _ in range(PER_CLIENT)]
        extra = connect(server, "127.0.0.3", opened)
        reply = read_all(extra)
        assert reply.startswith(b"HTTP/1.1 503"), reply[:200]
        assert envelope(reply)["code"] == "too_many_connections" and b"retry-after: 1" in reply.lower()
        # the held ones are open (nothing to read yet), and another address still gets in
        assert select.select(held, [], [], 0)[0] == []
        assert healthy(server) == 200


def test_connections_beyond_the_total_cap_are_refused(server):
    with sockets() as opened:
        sources = [f"127.0.0.{10 + i}" for i in range(MAX_CONNECTIONS // PER_CLIENT)]
        held = [connect(server, source, opened) for source in sources for _ in range(PER_CLIENT)]
        reply = read_all(connect(server, "127.0.0.20", opened))
        assert reply.startswith(b"HTTP/1.1 503"), reply[:200]
        assert envelope(reply)["code"] == "too_many_connections"
        assert select.select(held, [], [], 0)[0] == []
    # the cap frees as the attack closes (the server sees each close on its own schedule)
    for _ in range(100):
        with contextlib.suppress(httpx.TransportError):
            if healthy(server) == 200:
                break
        time.sleep(0.05)
    else:
        pytest.fail("the total cap did not free after the attack closed")


def test_a_silent_connection_is_closed_after_the_header_timeout(server):
    with sockets() as opened:
        silent = connect(server, "127.0.0.4", opened)
        reply = read_all(silent)  # returns only because the server closes it
        assert reply.startswith(b"HTTP/1.1 408"), reply[:200]
        assert envelope(reply)["code"] == "header_timeout" and b"connection: close" in reply.lower()


def test_a_trickled_head_is_closed_after_the_header_timeout(server):
    with sockets() as opened:
        slow = connect(server, "127.0.0.5", opened)
        head = b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: " + b"a" * 1000
        answered = False
        for byte in head:  # one byte every 20 ms: 20 s for the whole head, far past the timeout
            try:
                slow.sendall(bytes([byte]))
            except (BrokenPipeError, ConnectionResetError):
                break
            if select.select([slow], [], [], 0.02)[0]:
                answered = True
                break
            if byte == ord("X"):  # while the trickle is held, another client is served
                assert healthy(server) == 200
        assert answered, "the server never answered the trickled head"
        reply = read_all(slow)
        assert reply.startswith(b"HTTP/1.1 408") and envelope(reply)["code"] == "header_timeout", reply[:200]
    assert healthy(server) == 200


@pytest.mark.parametrize("writes", [1, 50], ids=["one_write", "many_writes"])
def test_a_head_over_the_limit_is_refused_however_it_arrives(server, writes):
    head = b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * (5 * MAX_HEADER_BYTES) + b"\r\n\r\n"
    step = -(-len(head) // writes)
    with sockets() as opened:
        sock = connect(server, "127.0.0.6", opened)
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):  # the server may close before the rest is sent
            for i in range(0, len(head), step):
                sock.sendall(head[i:i + step])
        reply = read_all(sock)
        assert reply.startswith(b"HTTP/1.1 431"), reply[:200]
        assert envelope(reply)["code"] == "header_too_large" and b"connection: close" in reply.lower()
    assert healthy(server) == 200


def test_a_head_under_the_limit_in_one_write_is_served(server):
    head = b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\nX-Fill: " + b"a" * (MAX_HEADER_BYTES - 200) + b"\r\n\r\n"
    with sockets() as opened:
        sock = connect(server, GOOD, opened)
        sock.sendall(head)
        assert read_all(sock).startswith(b"HTTP/1.1 200")


def test_content_length_with_transfer_encoding_is_refused(server, warp_model):
    smuggled = b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n"
    chunked = b"%x\r\n%s\r\n0\r\n\r\n" % (len(smuggled), smuggled)
    request = (
        b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        b"Content-Length: 4\r\nTransfer-Encoding: chunked\r\n\r\n" + chunked
    )
    with sockets() as opened:
        sock = connect(server, "127.0.0.7", opened)
        sock.sendall(request)
        reply = read_all(sock)
    assert reply.startswith(b"HTTP/1.1 400"), reply[:200]
    assert envelope(reply)["code"] == "ambiguous_framing"
    assert reply.count(b"HTTP/1.1") == 1  # nothing of the body was taken for a second request
    f = drive(warp_model.cfg, [0.0], seed=41)[0]
    assert plan_status(server, {"frames": [frame_json(f, warp_model.cameras, session_id="framing")]}) == 200


def test_trickling_bodies_cannot_hold_the_inflight_slots(server, warp_model):
    head = b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 100000\r\n\r\n{"
    f = drive(warp_model.cfg, [0.0], seed=42)[0]
    good = {"frames": [frame_json(f, warp_model.cameras, session_id="trickle")]}
    with sockets() as opened:
        tricklers = [connect(server, f"127.0.0.{30 + i}", opened) for i in range(INFLIGHT)]  # every slot, no one address over its share
        for sock in tricklers:
            sock.sendall(head)
        replies: dict[socket.socket, bytes] = {}
        status = None
        for _ in range(200):  # each round: one more byte per trickler (10 bytes/s, under the 2000 the server asks)
            for sock in tricklers:
                if sock not in replies:
                    with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                        sock.sendall(b" ")
            for sock in select.select([s for s in tricklers if s not in replies], [], [], 0.1)[0]:
                replies[sock] = read_all(sock)
            if status != 200:
                status = plan_status(server, good)  # 503 while the slots are held, then 200
            if status == 200 and len(replies) == INFLIGHT:
                break
        assert status == 200, "the well-behaved request was never admitted"
        assert len(replies) == INFLIGHT, "a trickling body kept its slot"
        for reply in replies.values():
            assert reply.startswith(b"HTTP/1.1 408"), reply[:200]
            error = envelope(reply)
            assert error["code"] == "body_timeout" and "slower than" in error["message"]


def test_one_address_holds_at_most_its_share_of_the_slots(server, warp_model):
    # bodies that keep pace (20 KB up front covers the rate for 10 s) but are never finished: slow uploads
    head = b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 1000000\r\n\r\n"
    f = drive(warp_model.cfg, [0.0], seed=43)[0]
    with sockets() as opened:
        held = [connect(server, "127.0.0.9", opened) for _ in range(SHARE)]
        for sock in held:
            sock.sendall(head + b"[" + b" " * 20_000)
        for _ in range(100):  # until the server has admitted both (its own schedule), bounded
            over = connect(server, "127.0.0.9", opened)
            over.sendall(head)
            reply = read_all(over)
            if b"this client" in reply:
                break
            time.sleep(0.05)
        assert reply.startswith(b"HTTP/1.1 503"), reply[:200]
        assert envelope(reply)["code"] == "overloaded" and b"retry-after: 1" in reply.lower()
        # another address is admitted at once while the share is held
        assert plan_status(server, {"frames": [frame_json(f, warp_model.cameras, session_id="share")]}) == 200
        assert select.select(held, [], [], 0)[0] == [], "the held uploads were answered before the check"
