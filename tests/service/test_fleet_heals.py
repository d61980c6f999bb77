"""The fleet heals what it started: a real fleet (redis-server, two replicas, nginx) under failure.

* the store SIGKILLed: the fleet goes on, the replicas answer in degraded mode, the
  store comes back on its port after its backoff and is written again;
* a replica SIGKILLed: dropped from the ring, restarted on its port, back in the ring;
* a replica SIGSTOPped (hung): its liveness probes fail, it is killed and replaced,
  and a request sent to it meanwhile is answered by the ring;
* the router's proxy timeouts follow the replicas' request deadline, and a stop
  drains nginx (SIGQUIT) instead of cutting the requests in progress.

Time inside the fleet (probe intervals, restart backoff) runs on a clock the tests
advance; nginx and redis-server are Debian packages: these tests fail, not skip, without them.
"""

from __future__ import annotations

import os
import signal
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest

from resworld_fleet.process import free_port
from resworld_fleet.router import MissingProgram, Nginx, RouterConfig, deadline_timeouts, find_program, nginx_conf, worker_user
from resworld_fleet.supervisor import Fleet, FleetConfig
from tests.service.conftest import SERVER_SETTINGS, drive, frame_json

REPLICA = {**SERVER_SETTINGS, "RESWORLD_INTRA_OP_THREADS": "1", "RESWORLD_MAX_BATCH_SIZE": "2", "RESWORLD_SWEEP_INTERVAL_S": "0.2"}
BACKOFF_S = 5.0


class Clock:
    """The fleet's clock: moves only when a test says so."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture(scope="module")
def healing(export_tiny):
    clock, lines = Clock(), []
    config = FleetConfig(
        model_dir=export_tiny("warp").model_dir,
        replicas=2,
        port=free_port(),
        replica_settings=REPLICA,
        request_timeout_s=3.0,
        router_margin_s=1.0,
        liveness_interval_s=1.0,
        liveness_timeout_s=0.5,
        liveness_misses=2,
        restart_backoff_s=BACKOFF_S,
        restart_backoff_max_s=4 * BACKOFF_S,
    )
    try:
        fleet = Fleet(config, log=lines.append, clock=clock).__enter__()
    except MissingProgram as exc:
        pytest.fail(str(exc))
    yield fleet, clock, lines
    fleet.__exit__(None, None, None)


def heal(fleet: Fleet, clock: Clock, done, what: str, step_s: float = 1.0, tries: int = 600) -> None:
    """Advance the fleet's clock and check it until ``done()``."""
    for _ in range(tries):
        clock.now += step_s
        fleet.check()
        if done():
            return
        time.sleep(0.05)
    pytest.fail(f"the fleet did not heal: {what}")


def replica_by_id(fleet: Fleet, replica_id: str):
    (replica,) = [r for r in fleet.replicas if r.id == replica_id]
    return replica


def post(client: httpx.Client, model, sid: str, t: float) -> httpx.Response:
    """Frame ``t`` of one drive (the same seed: one car, no pose jump between the frames of a session)."""
    frame = drive(model.cfg, [0.0, 0.5, 1.0, 1.5], seed=7)[int(t / 0.5)]
    return client.post("/v1/plan", json={"frames": [frame_json(frame, model.cameras, session_id=sid)]}, headers={"X-Session-Id": sid})


def test_a_killed_store_degrades_the_replicas_then_comes_back(healing, export_tiny):
    fleet, clock, lines = healing
    model = export_tiny("warp")
    store, url, pid = fleet.store, fleet.store.url, fleet.store.pid
    with httpx.Client(base_url=fleet.router.url, timeout=60) as client:
        r = post(client, model, "heal-store", 0.0)
        assert r.status_code == 200 and r.json()["results"][0]["history"]["store"] == "written", r.text
        os.kill(pid, signal.SIGKILL)
        store.process.wait(10)
        fleet.check()  # the fleet notices, goes on, and waits its backoff
        assert fleet.router.alive() and all(r.server.process.poll() is None for r in fleet.replicas)
        assert len(fleet.replicas) == 2 and not store.alive()
        assert any("store (redis-server pid" in line and "degraded" in line for line in lines), lines
        statuses = []
        for t in (0.5, 1.0):
            r = post(client, model, "heal-store", t)
            assert r.status_code == 200, r.text
            statuses.append(r.json()["results"][0]["history"]["store"])
        assert statuses == ["degraded", "degraded"]
        clock.now += BACKOFF_S / 2
        fleet.check()
        assert not store.alive(), "restarted before its backoff"
        heal(fleet, clock, store.alive, "store restart")
        assert fleet.store.url == url and fleet.store.pid != pid  # the same port: the replicas' URL is valid
        for _ in range(600):  # the replicas' sweepers find the store back
            if all(httpx.get(r.server.url + "/readyz", timeout=5).json()["detail"] is None for r in fleet.replicas):
                break
            time.sleep(0.05)
        else:
            pytest.fail("a replica never noticed the store was back")
        r = post(client, model, "heal-store", 1.5)
        assert r.status_code == 200 and r.json()["results"][0]["history"]["store"] == "written", r.text


def test_a_killed_replica_is_restarted_on_its_port(healing):
    fleet, clock, lines = healing
    victim = replica_by_id(fleet, "replica-0")
    port, pid = victim.server.port, victim.server.pid
    os.kill(pid, signal.SIGKILL)
    victim.server.process.wait(10)
    fleet.check()
    assert [r.id for r in fleet.replicas] == ["replica-1"]
    assert fleet.router.config.replicas == (f"127.0.0.1:{replica_by_id(fleet, 'replica-1').server.port}",)
    heal(fleet, clock, lambda: len(fleet.replicas) == 2, "replica-0 restart")
    back = replica_by_id(fleet, "replica-0")
    assert back.server.port == port and back.server.pid != pid
    assert fleet.router.config.replicas == tuple(f"127.0.0.1:{r.server.port}" for r in fleet.replicas)
    assert httpx.get(back.server.url + "/readyz", timeout=5).status_code == 200
    assert fleet.state()["replicas"][0] == {"id": "replica-0", "url": back.server.url, "pid": back.server.pid}


def test_a_hung_replica_is_replaced_and_its_requests_answered(healing, export_tiny):
    fleet, clock, lines = healing
    model = export_tiny("warp")
    with httpx.Client(base_url=fleet.router.url, timeout=60) as client:
        r = post(client, model, "heal-hung", 0.0)
        assert r.status_code == 200, r.text
        victim = replica_by_id(fleet, r.headers["x-replica-id"])
        pid = victim.server.pid
        os.kill(pid, signal.SIGSTOP)
        try:
            replies = []
            sender = threading.Thread(target=lambda: replies.append(post(client, model, "heal-hung", 0.5)))
            sender.start()  # lands on the stopped replica
            heal(fleet, clock, lambda: victim.id in {r.id for r in fleet.replicas} and replica_by_id(fleet, victim.id).server.pid != pid, "hung replica replaced")
            sender.join(60)
        finally:
            if victim.server.process.poll() is None:
                os.kill(pid, signal.SIGKILL)
        assert victim.server.process.poll() == -signal.SIGKILL
        assert any(f"{victim.id} (pid {pid}) missed 2 liveness probes in a row" in line for line in lines), lines
        assert len(replies) == 1 and replies[0].status_code == 200, replies and replies[0].text
        assert replies[0].json()["results"][0]["history"]["reset"] is False  # the session went on elsewhere
        r = post(client, model, "heal-hung", 1.0)
        assert r.status_code == 200 and r.json()["results"][0]["history"]["reset"] is False, r.text


def test_router_timeouts_follow_the_request_deadline(healing, tmp_path):
    fleet, _, _ = healing
    config = fleet.router.config
    assert (config.connect_timeout_s, config.read_timeout_s) == (2.0, 4.0)  # deadline 3 s + margin 1 s
    assert config.retry_timeout_s > config.connect_timeout_s + config.read_timeout_s
    text = nginx_conf(config)
    assert "proxy_read_timeout 4000ms;" in text and "proxy_connect_timeout 2000ms;" in text
    assert "proxy_next_upstream error timeout http_502 http_503 non_idempotent;" in text
    assert "proxy_next_upstream_timeout 12000ms;" in text and "worker_shutdown_timeout 10000ms;" in text
    assert deadline_timeouts(30.0)["read_timeout_s"] == 35.0
    with pytest.raises(ValueError, match="retry_timeout_s"):
        RouterConfig(replicas=("127.0.0.1:9000",), port=8080, prefix=tmp_path, read_timeout_s=40.0, retry_timeout_s=30.0)


def _accepts(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=2).close()
    except OSError:
        return False
    return True


def test_stopping_the_router_drains_requests_in_progress(tmp_path):
    try:
        binary = find_program("nginx", "nginx")
    except MissingProgram as exc:
        pytest.fail(str(exc))
    arrived, release = threading.Event(), threading.Event()

    class Slow(BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            arrived.set()
            release.wait(30)  # still answering when the router is told to stop
            self.send_response(200)
            self.send_header("Content-Length", "4")
            self.end_headers()
            self.wfile.write(b"done")

        def log_message(self, *args) -> None:
            pass

    upstream = ThreadingHTTPServer(("127.0.0.1", 0), Slow)
    threading.Thread(target=upstream.serve_forever, daemon=True).start()
    config = RouterConfig(replicas=(f"127.0.0.1:{upstream.server_address[1]}",), port=free_port(), prefix=tmp_path / "router", user=worker_user())
    router = Nginx(config, binary).__enter__()
    replies = []
    try:
        client = threading.Thread(target=lambda: replies.append(httpx.get(router.url + "/slow", timeout=30)))
        client.start()
        assert arrived.wait(20), "the request never reached the upstream"
        stopping = threading.Thread(target=router.__exit__, args=(None, None, None))
        stopping.start()
        # nginx closes its listener on QUIT and keeps the request it holds: only then may the upstream answer
        deadline = time.monotonic() + 20
        while _accepts(config.port) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _accepts(config.port), "the router never began its graceful stop"
        release.set()
        stopping.join(30)
        client.join(30)
    finally:
        release.set()
        router.__exit__(None, None, None)
        upstream.shutdown()
    assert router.process.returncode == 0  # exited by itself after the drain, not killed
    assert len(replies) == 1 and replies[0].status_code == 200 and replies[0].text == "done"
