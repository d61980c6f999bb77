"""What a hostile or broken client can do to a real ``resworld serve``, and what it gets.

Raw sockets where a well-behaved HTTP client cannot misbehave enough: a body that
stalls, a client that leaves mid-body, a request over the in-flight bound, a
websocket message over the size limit, headers over the head limit; and one
session that sends 1500 frames 0.5 ms apart, which must not grow memory past the
settings.
"""

from __future__ import annotations

import json
import socket
import time
from typing import Callable

import httpx
import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from resworld_fleet.process import ServerProcess
from tests.service.conftest import SERVER_SETTINGS, drive, frame_json, frame_msgpack

HARDENING = {
    **SERVER_SETTINGS,
    "RESWORLD_MAX_BATCH_SIZE": "2",
    "RESWORLD_BODY_TIMEOUT_S": "1",
    "RESWORLD_MAX_INFLIGHT_REQUESTS": "2",
    "RESWORLD_MAX_BODY_BYTES": "2000000",
}


@pytest.fixture(scope="module")
def server(warp_model):
    with ServerProcess(warp_model.model_dir, HARDENING) as srv:
        yield srv


def metric(server: ServerProcess, name: str, **labels: str) -> float:
    from prometheus_client.parser import text_string_to_metric_families

    text = httpx.get(server.url + "/metrics", timeout=10).text
    total = 0.0
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name == name and all(sample.labels.get(k) == v for k, v in labels.items()):
                total += sample.value
    return total


def eventually(condition: Callable[[], bool], timeout_s: float = 20.0) -> bool:
    """Poll ``condition`` until it holds (the server acts on its own schedule); False at the timeout."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def open_request(server: ServerProcess, length: int, body: bytes = b"", path: str = "/v1/plan") -> socket.socket:
    """A POST whose headers promise ``length`` bytes, of which only ``body`` is sent."""
    sock = socket.create_connection(("127.0.0.1", server.port), timeout=30)
    head = f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {length}\r\n\r\n"
    sock.sendall(head.encode() + body)
    return sock


def read_response(sock: socket.socket) -> bytes:
    """One HTTP response: its head, then as many body bytes as its Content-Length says."""
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(65536)
        if not chunk:
            return data
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    length = next((int(line.split(b":", 1)[1]) for line in head.split(b"\r\n") if line.lower().startswith(b"content-length:")), 0)
    while len(body) < length:
        chunk = sock.recv(65536)
        if not chunk:
            break
        body += chunk
    return head + b"\r\n\r\n" + body


def read_all(sock: socket.socket) -> bytes:
    """Everything until the server closes the connection."""
    chunks = []
    while True:
        chunk = sock.recv(65536)
        if not chunk:
            return b"".join(chunks)
        chunks.append(chunk)


def test_a_stalled_body_is_cut_closed_and_counted(server):
    sock = open_request(server, 100_000, b'{"frames": [')
    reply = read_all(sock)  # returns only because the server closes the connection
    sock.close()
    assert reply.startswith(b"HTTP/1.1 408"), reply[:200]
    assert b'"code":"body_timeout"' in reply and b"connection: close" in reply.lower()
    assert metric(server, "resworld_failures_total", reason="body_timeout") >= 1
    assert metric(server, "resworld_failures_total", reason="internal") == 0


def test_a_client_gone_mid_body_is_not_an_internal_failure(server):
    before = metric(server, "resworld_failures_total", reason="client_disconnected")
    sock = open_request(server, 100_000, b'{"frames": [')
    sock.close()
    assert eventually(lambda: metric(server, "resworld_failures_total", reason="client_disconnected") == before + 1)
    assert metric(server, "resworld_failures_total", reason="internal") == 0
    assert metric(server, "resworld_requests_total", status="500") == 0
    assert "Traceback" not in server.log_tail(20000) and "ERROR" not in server.log_tail(20000)


def test_admission_is_decided_before_the_body_is_read(server, warp_model):
    stalled = [open_request(server, 100_000, b"{") for _ in range(2)]  # hold both in-flight slots
    try:
        assert eventually(lambda: metric(server, "resworld_inflight_requests") == 2)  # both admitted
        # headers only: the reply comes although no byte of the body was sent
        sock = open_request(server, 1_000_000)
        reply = read_response(sock)
        sock.close()
        assert reply.startswith(b"HTTP/1.1 503"), reply[:200]
        assert b'"code":"overloaded"' in reply and b"retry-after: 1" in reply.lower()
    finally:
        for s in stalled:
            s.close()
    f = drive(warp_model.cfg, [0.0], seed=30)[0]
    assert eventually(lambda: metric(server, "resworld_inflight_requests") == 0)  # released as their sockets close
    r = httpx.post(server.url + "/v1/plan", json={"frames": [frame_json(f, warp_model.cameras, session_id="after")]}, timeout=60)
    assert r.status_code == 200, r.text


def test_an_oversized_websocket_message_closes_the_stream_not_the_session(server, warp_model):
    """uvicorn refuses a message over max_body_bytes with close code 1009 without reading it
    into the app; the session is untouched and a new stream goes on from it."""
    frames = drive(warp_model.cfg, [0.0, 0.5], seed=31)
    url = f"{server.ws_url}/v1/sessions/ws-big/stream"
    with connect(url, max_size=2**26) as ws:
        ws.send(json.dumps(frame_json(frames[0], warp_model.cameras)))
        assert "error" not in json.loads(ws.recv(timeout=60))
        with pytest.raises(ConnectionClosed) as info:
            # the service may close while the message is still going out (the send raises), or once it is out
            ws.send("x" * 2_100_000)
            ws.recv(timeout=60)
        assert info.value.rcvd.code == 1009
    with connect(url, max_size=2**26) as ws:
        ws.send(msgpack.packb(frame_msgpack(frames[1], warp_model.cameras), use_bin_type=True))
        result = msgpack.unpackb(ws.recv(timeout=60), raw=False)
        assert result["history"]["reset"] is False and result["history"]["frames"][1]["timestamp"] == 0.0


def test_headers_over_the_limit_get_431_before_the_app(server):
    """A head over ``max_header_bytes`` is refused by the protocol (service/connections.py), not the app."""
    sock = socket.create_connection(("127.0.0.1", server.port), timeout=30)
    sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: ")
    try:
        for _ in range(256):  # 1 MiB of header, as a slow client sends it: buffering stops past max_header_bytes
            sock.sendall(b"a" * 4096)
        sock.sendall(b"\r\n\r\n")
    except (BrokenPipeError, ConnectionResetError):
        pass  # the server answered and closed before the rest was sent
    reply = sock.recv(65536)  # its answer is read before the reset that follows the unread rest
    sock.close()
    assert reply.startswith(b"HTTP/1.1 431"), reply[:200]
    assert b'"code":"header_too_large"' in reply and b"connection: close" in reply.lower()
    assert httpx.get(server.url + "/healthz", timeout=10).status_code == 200


@pytest.mark.timeout(300)
def test_memory_is_bounded_whatever_the_timestamps(warp_model):
    """One session, 1500 frames 0.5 ms apart, same pose: the time bound alone would cache all 1500."""
    budget = 64 * 1024 * 1024
    settings = {**SERVER_SETTINGS, "RESWORLD_MAX_CACHED_BYTES": str(budget), "RESWORLD_MAX_BATCH_SIZE": "1"}
    f = drive(warp_model.cfg, [0.0], seed=32)[0]
    base = frame_msgpack(f, warp_model.cameras, session_id="dense", raw=True)
    with ServerProcess(warp_model.model_dir, settings) as server, httpx.Client(base_url=server.url, timeout=120) as client:
        def send(first: int, count: int) -> list[dict]:
            frames = [{**base, "timestamp": (first + i) * 0.0005} for i in range(count)]
            r = client.post("/v1/plan", content=msgpack.packb({"frames": frames}), headers={"Content-Type": "application/msgpack"})
            assert r.status_code == 200, r.text
            return msgpack.unpackb(r.content, raw=False)["results"]

        send(0, 32)  # warm: allocator and arena at their working size
        rss_before = server.rss()["VmRSS"]
        sent = 32
        while sent < 1500:
            results = send(sent, min(32, 1500 - sent))
            sent += len(results)
        info = client.get("/v1/sessions/dense").json()
        rss_after = server.rss()["VmRSS"]
    frame_bytes = info["cached_bytes"] / info["history_length"]
    assert info["frames_seen"] == 1500 and info["history_length"] == 48  # max_frames_per_session
    assert frame_bytes * 48 == info["cached_bytes"] <= budget
    assert np.isfinite(results[-1]["final_waypoints"]).all()
    assert results[-1]["history"]["frames"][1]["thinned"] is True  # the reply says the cap changed its history
    margin = 96 * 1024 * 1024  # allocator slack and onnxruntime's arena, far below the 394 MB of 1500 frames
    assert rss_after - rss_before < budget + margin, (rss_before, rss_after)
