"""The session router (resworld_fleet/router.py): a real nginx in front of stand-in replicas.

The stand-ins are tiny HTTP servers that answer every request with their own name,
so a test can see which replica nginx chose; the fleet test (test_fleet.py) puts the
same router in front of real ``resworld serve`` replicas.
"""

from __future__ import annotations

import contextlib
import json
import re
import socket
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import httpx
import pytest

from resworld_fleet.router import MissingProgram, Nginx, RouterConfig, find_program, nginx_conf, worker_user
from resworld_fleet.process import free_port

SESSIONS = [f"drive-{i:03d}" for i in range(48)]


@pytest.fixture(scope="module")
def nginx_binary() -> str:
    try:
        return find_program("nginx", "nginx")
    except MissingProgram as exc:
        pytest.fail(str(exc))


class StandIn:
    """An upstream that answers ``{"replica": name, "method", "path", "body_bytes", "session_header"}``.

    HTTP/1.0 replies (connection closed after each), so a stopped stand-in leaves no
    kept-alive connection behind that nginx could still reach it through.
    """

    def __init__(self, name: str):
        self.name = name
        self.stopped = False
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def _answer(self) -> None:
                length = int(self.headers.get("content-length") or 0)
                body = self.rfile.read(length) if length else b""
                reply = json.dumps(
                    {
                        "replica": outer.name,
                        "method": self.command,
                        "path": self.path,
                        "body_bytes": len(body),
                        "session_header": self.headers.get("x-session-id"),
                        "request_id": self.headers.get("x-request-id"),
                    }
                ).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(reply)))
                self.end_headers()
                self.wfile.write(reply)

            do_GET = do_POST = do_DELETE = _answer

            def log_message(self, *args) -> None:  # quiet
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.address = f"127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def stop(self) -> None:
        self.stopped = True
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def stand_ins() -> Iterator[list[StandIn]]:
    servers = [StandIn(f"r{i}") for i in range(3)]
    yield servers
    for s in servers:
        if not s.stopped:
            s.stop()


def _router(tmp_path: Path, name: str, replicas: list[StandIn], binary: str, **kw) -> Nginx:
    config = RouterConfig(
        replicas=tuple(s.address for s in replicas), port=free_port(), prefix=tmp_path / name, user=worker_user(), **kw
    )
    return Nginx(config, binary)


def _who(client: httpx.Client, session: str, how: str) -> str:
    if how == "header":
        reply = client.post("/v1/plan", headers={"X-Session-Id": session}, content=b"{}")
    elif how == "path":
        reply = client.get(f"/v1/sessions/{session}")
    elif how == "stream-path":
        reply = client.get(f"/v1/sessions/{session}/stream")
    else:
        reply = client.get("/viewer", params={"session_id": session})
    assert reply.status_code == 200, reply.text
    return reply.json()["replica"]


# --------------------------------------------------------------------------- the config


@pytest.mark.parametrize("replicas", [1, 3])
def test_generated_config_passes_nginx_t_and_keeps_every_path_in_the_prefix(tmp_path, nginx_binary, replicas):
    config = RouterConfig(replicas=tuple(f"127.0.0.1:{9000 + i}" for i in range(replicas)), port=8080, prefix=tmp_path, user=worker_user())
    Nginx(config, nginx_binary).write()  # raises RouterError with nginx's message when `nginx -t` fails
    text = config.conf_path.read_text()
    assert "daemon off;" in text and "hash $resworld_session_key consistent;" in text
    assert f"client_max_body_size {64 * 1024 * 1024};" in text
    assert f"proxy_next_upstream_tries {replicas};" in text
    assert "proxy_next_upstream error timeout http_502 http_503 non_idempotent;" in text
    assert "client_header_timeout 5000ms;" in text and "client_body_timeout 10000ms;" in text
    assert "large_client_header_buffers 2 8192;" in text and "limit_conn resworld_per_client 128;" in text
    assert text.count("max_conns=128;") == replicas
    paths = re.findall(r"(?<![\w.$:/])(/[\w./-]+)", "\n".join(line.split("#")[0] for line in text.splitlines()))
    files = [p for p in paths if not p.startswith("/v1/") and p != "/"]
    assert files and all(p.startswith(str(tmp_path)) for p in files), files
    if worker_user() is not None:
        assert re.search(r"^user nobody \w+;$", text, re.M)


@pytest.mark.parametrize(
    "field, kw",
    [
        ("replicas", {"replicas": ()}),
        ("replicas", {"replicas": ("localhost",)}),
        ("replicas", {"replicas": ("127.0.0.1:1", "127.0.0.1:1")}),
        ("port", {"port": 0}),
        ("max_body_bytes", {"max_body_bytes": 0}),
        ("read_timeout_s", {"read_timeout_s": 0.0}),
        ("prefix", {"prefix": Path("relative")}),
        ("header_timeout_s", {"header_timeout_s": 0.0}),
        ("max_connections_per_client", {"max_connections_per_client": 0}),
        ("max_header_bytes", {"max_header_bytes": 100}),
        ("replica_max_connections", {"replica_max_connections": 8, "keepalive": 32}),
    ],
)
def test_bad_router_config_names_the_field(tmp_path, field, kw):
    base = {"replicas": ("127.0.0.1:9000",), "port": 8080, "prefix": tmp_path}
    with pytest.raises(ValueError, match=field):
        RouterConfig(**{**base, **kw})


def test_missing_program_says_how_to_install_it():
    with pytest.raises(MissingProgram, match=r"apt-get update && apt-get install -y some-package"):
        find_program("resworld-no-such-program", "some-package")


def test_config_text_is_a_function_of_its_inputs(tmp_path):
    a = RouterConfig(replicas=("127.0.0.1:9000", "127.0.0.1:9001"), port=8080, prefix=tmp_path)
    b = RouterConfig(replicas=("127.0.0.1:9000",), port=8080, prefix=tmp_path)
    assert nginx_conf(a) == nginx_conf(a) and nginx_conf(a) != nginx_conf(b)
    assert "server 127.0.0.1:9001 " in nginx_conf(a) and "server 127.0.0.1:9001 " not in nginx_conf(b)


# --------------------------------------------------------------------------- routing


def test_sessions_spread_and_stay_by_header_path_and_query(tmp_path, nginx_binary, stand_ins):
    with _router(tmp_path, "router", stand_ins, nginx_binary) as router, httpx.Client(base_url=router.url) as client:
        owner = {s: _who(client, s, "header") for s in SESSIONS}
        assert set(owner.values()) == {s.name for s in stand_ins}, "every replica gets sessions"
        for how in ("header", "path", "stream-path", "query"):
            assert {s: _who(client, s, how) for s in SESSIONS} == owner, how
        # the path segment is what the service acts on: it wins over a header naming another session
        other = next(s for s in SESSIONS if owner[s] != owner[SESSIONS[0]])
        assert client.get(f"/v1/sessions/{SESSIONS[0]}", headers={"X-Session-Id": other}).json()["replica"] == owner[SESSIONS[0]]
        # requests of no one session go anywhere, not all to one replica
        assert len({client.get("/v1/model").json()["replica"] for _ in range(30)}) > 1
        # the router hands one request id on (its own when the client sent none)
        assert client.get("/healthz", headers={"X-Request-ID": "abc-1"}).json()["request_id"] == "abc-1"
        assert re.fullmatch(r"[0-9a-f]{32}", client.get("/healthz").json()["request_id"])


def test_a_dead_replica_moves_only_its_sessions_and_posts_are_retried(tmp_path, nginx_binary, stand_ins):
    with _router(tmp_path, "router", stand_ins, nginx_binary) as router, httpx.Client(base_url=router.url) as client:
        owner = {s: _who(client, s, "header") for s in SESSIONS}
        dead = stand_ins[0]
        dead.stop()
        for s in SESSIONS:
            reply = client.post("/v1/plan", headers={"X-Session-Id": s}, content=b"x" * 5000)
            assert reply.status_code == 200, reply.text
            body = reply.json()
            assert body["body_bytes"] == 5000, "the retried POST carries its body"
            if owner[s] == dead.name:
                assert body["replica"] != dead.name
            else:
                assert body["replica"] == owner[s], "a live replica keeps its sessions"
        moved = {_who(client, s, "path") for s in SESSIONS if owner[s] == dead.name}
        assert moved and moved <= {s.name for s in stand_ins[1:]}


def test_removing_a_replica_from_the_ring_moves_only_its_sessions(tmp_path, nginx_binary, stand_ins):
    with (
        _router(tmp_path, "full", stand_ins, nginx_binary) as full,
        _router(tmp_path, "less", stand_ins[1:], nginx_binary) as less,
        httpx.Client(base_url=full.url) as a,
        httpx.Client(base_url=less.url) as b,
    ):
        before = {s: _who(a, s, "path") for s in SESSIONS}
        after = {s: _who(b, s, "path") for s in SESSIONS}
    removed = stand_ins[0].name
    assert any(v == removed for v in before.values())
    assert {s: v for s, v in before.items() if v != removed} == {s: v for s, v in after.items() if before[s] != removed}
    assert removed not in after.values()


def test_reload_swaps_the_ring_of_a_running_router(tmp_path, nginx_binary, stand_ins):
    with _router(tmp_path, "router", stand_ins, nginx_binary) as router:
        with httpx.Client(base_url=router.url) as client:
            before = {s: _who(client, s, "path") for s in SESSIONS}
        router.reload(tuple(s.address for s in stand_ins[1:]))
        assert stand_ins[0].address not in router.config.conf_path.read_text()
        # old workers finish their connections; fresh connections reach the new ones
        victims = [s for s in SESSIONS if before[s] == stand_ins[0].name]
        deadline_requests = 2000
        while deadline_requests and any(httpx.get(f"{router.url}/v1/sessions/{s}").json()["replica"] == stand_ins[0].name for s in victims):
            deadline_requests -= 1
        assert deadline_requests, "the reloaded router still routes to the removed replica"
        after = {s: httpx.get(f"{router.url}/v1/sessions/{s}").json()["replica"] for s in SESSIONS}
        assert all(after[s] == before[s] for s in SESSIONS if s not in victims)


def test_router_answers_with_the_service_error_envelope(tmp_path, nginx_binary, stand_ins):
    with _router(tmp_path, "router", stand_ins, nginx_binary, max_body_bytes=1024) as router, httpx.Client(base_url=router.url) as client:
        too_big = client.post("/v1/plan", content=b"x" * 2048)
        assert too_big.status_code == 413 and too_big.json()["error"]["code"] == "payload_too_large"
        for s in stand_ins:
            s.stop()
        down = client.get("/v1/sessions/a")
        assert down.status_code == 503 and down.headers["retry-after"] == "1"
        assert down.json()["error"]["code"] == "no_replica"


# --------------------------------------------------------------------------- slow and hostile clients


def _raw(router: Nginx, data: bytes, source: str = "127.0.0.1") -> bytes:
    """Send ``data`` from ``source`` and read until nginx closes the connection."""
    with socket.create_connection(("127.0.0.1", router.config.port), timeout=20, source_address=(source, 0)) as sock:
        sock.sendall(data)
        chunks = []
        with contextlib.suppress(ConnectionResetError):
            while chunk := sock.recv(65536):
                chunks.append(chunk)
        return b"".join(chunks)


def _code(reply: bytes) -> str:
    return json.loads(reply.partition(b"\r\n\r\n")[2])["error"]["code"]


def test_router_bounds_slow_and_hostile_clients(tmp_path, nginx_binary, stand_ins):
    bounds = {"header_timeout_s": 1.0, "body_timeout_s": 3.0, "max_header_bytes": 4096, "max_connections_per_client": 2, "max_connections": 3}
    get = b"GET /v1/model HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
    pending = b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Length: 100\r\n\r\n{"  # a body that never completes
    with _router(tmp_path, "router", stand_ins[:1], nginx_binary, **bounds) as router:
        big = _raw(router, b"GET /v1/model HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * 20_000 + b"\r\n\r\n")
        assert big.startswith(b"HTTP/1.1 431") and _code(big) == "header_too_large", big[:200]
        # an unfinished head and a stalled body are closed (nginx sends nothing back for either)
        assert _raw(router, b"GET /v1/model HTTP/1.1\r\nHost: x\r\n") == b""
        assert _raw(router, pending) == b""
        smuggle = b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Length: 4\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\n"
        framing = _raw(router, smuggle)
        assert framing.startswith(b"HTTP/1.1 400") and _code(framing) == "bad_request", framing[:200]

        held: list[socket.socket] = []
        try:
            for source in ("127.0.0.3", "127.0.0.3"):
                held.append(socket.create_connection(("127.0.0.1", router.config.port), timeout=20, source_address=(source, 0)))
                held[-1].sendall(pending)
            refused = _raw(router, get, "127.0.0.3")  # a third request from the same address
            assert refused.startswith(b"HTTP/1.1 503") and _code(refused) == "too_many_connections", refused[:200]
            assert b"Retry-After: 1" in refused
            assert _raw(router, get, "127.0.0.4").startswith(b"HTTP/1.1 200")  # another address is served meanwhile
            held.append(socket.create_connection(("127.0.0.1", router.config.port), timeout=20, source_address=("127.0.0.5", 0)))
            held[-1].sendall(pending)
            full = _raw(router, get, "127.0.0.6")  # three requests in progress: the total cap
            assert full.startswith(b"HTTP/1.1 503") and _code(full) == "too_many_connections", full[:200]
        finally:
            for sock in held:
                sock.close()
        for _ in range(100):  # nginx frees the slots as it sees the closes
            if _raw(router, get, "127.0.0.6").startswith(b"HTTP/1.1 200"):
                break
        else:
            pytest.fail("the router's connection caps did not free after the clients closed")
