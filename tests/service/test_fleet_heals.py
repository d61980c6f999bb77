"""The fleet heals what it started: a real fleet (redis-server, two replicas, nginx) under failure.

* the store SIGKILLed: the fleet goes on, the replicas answer in degraded mode, the
  store comes back on its port after its backoff and is written again;
* a replica SIGKILLed: dropped from the ring, restarted on its port, back in the ring;
* a replica SIGSTOPped (hung): its liveness probes fail, it is killed and replaced,
  and a request sent to it meanwhile is answered by the ring;
* the router (nginx master) SIGKILLed: its orphaned workers drain, it is restarted on
  its port with the current ring, and the fleet goes on;
* the router's proxy timeouts follow the replicas' request deadline, its limits the
  replicas' own ``RESWORLD_*`` limits, and a stop drains nginx (SIGQUIT) instead of
  cutting the requests in progress;
* a store the fleet did not start (``store_url``) is never restarted by it.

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
from resworld_fleet.supervisor import Fleet, FleetConfig, RedisProcess, ReplicaLimits
from tests.service.conftest import SERVER_SETTINGS, drive, frame_json

# the head and body timeouts differ from the service's defaults: the router must take the replicas' values
REPLICA = {**SERVER_SETTINGS, "RESWORLD_INTRA_OP_THREADS": "1", "RESWORLD_MAX_BATCH_SIZE": "2", "RESWORLD_SWEEP_INTERVAL_S": "0.2",
           "RESWORLD_HEADER_TIMEOUT_S": "4", "RESWORLD_BODY_TIMEOUT_S": "8"}  # fmt: skip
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


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs; an orphan's zombie (nobody may reap it here) counts as gone."""
    try:
        stat = open(f"/proc/{pid}/stat").read()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def test_a_killed_router_is_restarted_on_its_port(healing, export_tiny):
    fleet, clock, lines = healing
    model = export_tiny("warp")
    old, url = fleet.router, fleet.router.url
    workers = old.workers()
    assert workers, "nginx runs its workers"
    os.kill(old.pid, signal.SIGKILL)
    old.process.wait(10)
    fleet.check()  # no longer the end of the fleet: a restart after the backoff
    assert fleet.router is old and not old.alive()
    assert any(f"router (nginx pid {old.pid}) exited" in line for line in lines), lines
    # the orphaned workers got QUIT: they finish what they hold (worker_shutdown_timeout at most) and exit
    deadline = time.monotonic() + old.config.drain_timeout_s + 10
    while any(_alive(p) for p in workers):
        assert time.monotonic() < deadline, f"the old router's workers {workers} still run"
        time.sleep(0.05)
    clock.now += BACKOFF_S / 2
    fleet.check()
    assert fleet.router is old, "restarted before its backoff"
    heal(fleet, clock, lambda: fleet.router.alive(), "router restart")
    assert fleet.router.url == url and fleet.router.pid != old.pid
    assert fleet.router.config.replicas == tuple(f"127.0.0.1:{r.server.port}" for r in fleet.replicas)
    assert fleet.state()["router"] == {"url": url, "pid": fleet.router.pid}
    assert any("router: nginx" in line and "restarted" in line for line in lines), lines
    with httpx.Client(base_url=url, timeout=60) as client:
        r = post(client, model, "heal-router", 0.0)
        assert r.status_code == 200, r.text


def test_router_limits_are_the_replicas(healing, tmp_path, export_tiny, monkeypatch):
    fleet, _, _ = healing
    config = fleet.router.config
    assert (config.header_timeout_s, config.body_timeout_s) == (4.0, 8.0)  # the fixture's RESWORLD_* values, not nginx's defaults
    text = nginx_conf(config)
    assert "client_header_timeout 4000ms;" in text and "client_body_timeout 8000ms;" in text

    # the replicas' environment is this process's, overlaid by replica_settings: both reach the router
    monkeypatch.setenv("RESWORLD_KEEP_ALIVE_TIMEOUT_S", "3")
    monkeypatch.setenv("RESWORLD_HEADER_TIMEOUT_S", "99")  # replica_settings wins, as in the replicas' environment
    settings = {"RESWORLD_HEADER_TIMEOUT_S": "7.5", "RESWORLD_BODY_TIMEOUT_S": "12", "RESWORLD_MAX_HEADER_BYTES": "32768",
                "RESWORLD_MAX_CONNECTIONS": "500", "RESWORLD_MAX_CONNECTIONS_PER_CLIENT": "20", "RESWORLD_RETRY_AFTER_S": "3"}  # fmt: skip
    model_dir = export_tiny("warp").model_dir
    other = Fleet(FleetConfig(model_dir=model_dir, port=free_port(), replica_settings=settings, max_body_bytes=1 << 20, request_timeout_s=7.0))
    c = other.router_config(("127.0.0.1:9000",))
    assert (c.header_timeout_s, c.body_timeout_s, c.keepalive_timeout_s) == (7.5, 12.0, 3.0)
    assert (c.max_header_bytes, c.max_connections, c.max_connections_per_client, c.retry_after_s) == (32768, 500, 20, 3)
    assert c.replica_max_connections == 20 and c.keepalive == 19  # the idle pool stays under the replica's per-address cap
    assert (c.max_body_bytes, c.read_timeout_s) == (1 << 20, 12.0)  # deadline 7 s + margin 5 s
    assert c.upstream_keepalive_timeout_s < 3.0  # nginx drops a pooled connection before the replica closes it
    text = nginx_conf(c)
    assert "large_client_header_buffers 2 16384;" in text and "max_conns=20" in text and "Retry-After 3" in text
    assert f"keepalive_timeout {round(c.upstream_keepalive_timeout_s * 1000)}ms;" in text and "keepalive_timeout 3000ms;" in text
    no_cap = Fleet(FleetConfig(model_dir=model_dir, port=free_port(), replica_settings={"RESWORLD_MAX_CONNECTIONS_PER_CLIENT": "0"}))
    assert no_cap.router_config(("127.0.0.1:9000",)).replica_max_connections is None

    with pytest.raises(ValueError, match="RESWORLD_BODY_TIMEOUT_S must be a number, got 'soon'"):
        ReplicaLimits.from_environment({"RESWORLD_BODY_TIMEOUT_S": "soon"})
    with pytest.raises(ValueError, match="RESWORLD_MAX_HEADER_BYTES must be >= 1024"):
        ReplicaLimits.from_environment({"resworld_max_header_bytes": "100"})
    with pytest.raises(ValueError, match="RESWORLD_MAX_CONNECTIONS_PER_CLIENT=1"):
        Fleet(FleetConfig(model_dir=model_dir, replica_settings={"RESWORLD_MAX_CONNECTIONS_PER_CLIENT": "1"}))


def test_a_store_given_by_url_is_not_restarted(tmp_path, export_tiny):
    """``store_url``: the fleet starts no store, so it restarts none; the replica goes on degraded."""
    clock, lines = Clock(), []
    with RedisProcess(tmp_path / "external") as store:
        config = FleetConfig(model_dir=export_tiny("warp").model_dir, replicas=1, port=free_port(), store_url=store.url,
                             replica_settings=REPLICA, restart_backoff_s=1.0, restart_backoff_max_s=2.0)  # fmt: skip
        with Fleet(config, log=lines.append, clock=clock) as fleet:
            assert fleet.store is None and fleet.state()["store"] == {"url": store.url, "pid": None}
            os.kill(store.pid, signal.SIGKILL)
            store.process.wait(10)
            for _ in range(10):
                clock.now += 1.0
                fleet.check()
            assert not store.ping(), "something answers on the external store's port"
            assert len(fleet.replicas) == 1 and fleet.router.alive()
            assert not any("store" in line and "restart" in line for line in lines), lines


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


def test_the_fleet_takes_every_store_url_the_replicas_open():
    from resworld_fleet.supervisor import STORE_SCHEMES
    from service.store import CLUSTER_SCHEMES, NODE_SCHEMES

    assert sorted(STORE_SCHEMES) == sorted(f"{s}://" for s in NODE_SCHEMES + CLUSTER_SCHEMES)
