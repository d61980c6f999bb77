"""Session state outside the process: a real fleet (redis-server, two replicas, nginx) under failure.

* a replica SIGKILLed mid-stream (HTTP and websocket): every later reply is 200, the
  first one loads the session from the store, and every plan equals the offline model;
* the store killed and restarted mid-stream: no 5xx, replies say ``degraded`` while it
  is away, and the session is written back once it returns;
* the store emptied (FLUSHALL) and restored from an older RDB snapshot under an idle
  session: no reset, no rollback, the replica writes its newer copy back;
* the same frame sent to both replicas at once: exactly one commits;
* sessions spread over the replicas and stay put.

nginx and redis-server are Debian packages; these tests fail, not skip, without them.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from resworld_fleet.supervisor import Fleet, FleetConfig, RedisProcess
from resworld_fleet.process import free_port
from resworld_fleet.router import MissingProgram
from tests.service.conftest import SERVER_SETTINGS, assert_matches_offline, frame_json

REPLICA = {**SERVER_SETTINGS, "RESWORLD_INTRA_OP_THREADS": "1", "RESWORLD_MAX_BATCH_SIZE": "2", "RESWORLD_SWEEP_INTERVAL_S": "0.2"}


def start_fleet(model_dir, store_url: str | None = None) -> Fleet:
    config = FleetConfig(model_dir=model_dir, replicas=2, port=free_port(), store_url=store_url, replica_settings=REPLICA)
    try:
        return Fleet(config, log=lambda line: None).__enter__()
    except MissingProgram as exc:
        pytest.fail(str(exc))


@pytest.fixture
def fleet(warp_model):
    f = start_fleet(warp_model.model_dir)
    yield f
    f.__exit__(None, None, None)


def replica_by_id(fleet: Fleet, replica_id: str):
    (replica,) = [r for r in fleet.replicas if r.id == replica_id]
    return replica


def post(client: httpx.Client, body: dict, session_id: str, retries: int = 1) -> httpx.Response:
    """One POST through the router; a client retries once on a connection error or a 502/503."""
    for attempt in range(retries + 1):
        try:
            r = client.post("/v1/plan", json=body, headers={"X-Session-Id": session_id})
        except httpx.TransportError:
            if attempt == retries:
                raise
            continue
        if r.status_code not in (502, 503) or attempt == retries:
            return r
    raise AssertionError("unreachable")


def test_http_stream_survives_the_death_of_its_replica(fleet, warp_model, warp_references):
    ref = warp_references["12hz"]
    cams = warp_model.cameras
    served_by, sources = [], []
    with httpx.Client(base_url=fleet.router.url, timeout=120) as client:
        for i, f in enumerate(ref.frames):
            if i == 6:  # mid-stream: the replica that holds the session dies without a word
                os.kill(replica_by_id(fleet, served_by[-1]).server.pid, signal.SIGKILL)
            r = post(client, {"frames": [frame_json(f, cams, session_id="chaos-http")], "all_modes": True}, "chaos-http")
            assert r.status_code == 200, r.text
            result = r.json()["results"][0]
            served_by.append(r.headers["x-replica-id"])
            sources.append(result["history"]["source"])
            assert result["history"]["store"] == "written"
            if i in ref.compare:
                assert_matches_offline(result, ref, i)
    assert len(set(served_by[:6])) == 1 and len(set(served_by[6:])) == 1 and served_by[6] != served_by[0]
    assert sources[0] == "none" and set(sources[1:6]) == {"memory"}
    assert sources[6] == "store" and set(sources[7:]) == {"memory"}


def test_websocket_stream_reconnects_to_a_live_replica(fleet, warp_model, warp_references):
    ref = warp_references["12hz"]
    cams = warp_model.cameras
    url = f"ws://{fleet.router.url.split('://', 1)[1]}/v1/sessions/chaos-ws/stream"
    results, owners, i = [], [], 0
    while i < len(ref.frames) and len(owners) < 3:
        with connect(url, max_size=2**26) as ws:
            owners.append(ws.response.headers["x-replica-id"])
            while i < len(ref.frames):
                if i == 5 and len(owners) == 1:  # the replica holding the stream and the session dies
                    os.kill(replica_by_id(fleet, owners[0]).server.pid, signal.SIGKILL)
                try:
                    ws.send(json.dumps(frame_json(ref.frames[i], cams, all_modes=True)))
                    reply = json.loads(ws.recv(timeout=120))
                except (ConnectionClosed, OSError):
                    break  # reconnect (through the router, to a live replica) and re-send frame i
                assert "error" not in reply, reply
                results.append(reply)
                if i in ref.compare:
                    assert_matches_offline(reply, ref, i)
                i += 1
    assert len(results) == len(ref.frames) and len(owners) == 2 and owners[1] != owners[0]
    assert results[5]["history"]["source"] == "store"
    assert all(r["history"]["source"] == "memory" for r in results[6:])


def test_the_same_frame_on_both_replicas_commits_once(fleet, warp_model, warp_references):
    import concurrent.futures

    ref = warp_references["2hz"]
    cams = warp_model.cameras
    a, b = (r.server.url for r in fleet.replicas)
    with httpx.Client(timeout=120) as client:
        for f in ref.frames[:2]:
            assert client.post(a + "/v1/plan", json={"frames": [frame_json(f, cams, session_id="race")]}).status_code == 200
        # b has no hot copy, but answers for the session from the store
        assert client.get(b + "/v1/sessions/race").json()["frames_seen"] == 2
        body = {"frames": [frame_json(ref.frames[2], cams, session_id="race")]}
        with concurrent.futures.ThreadPoolExecutor(2) as pool:
            replies = list(pool.map(lambda url: client.post(url + "/v1/plan", json=body), (a, b)))
        committed = [r for r in replies if r.status_code == 200 and not r.json()["results"][0]["replay"]]
        assert len(committed) == 1, [r.text[:300] for r in replies]
        (other,) = [r for r in replies if r is not committed[0]]
        if other.status_code == 409:  # lost the race: told so, nothing of it committed
            assert other.json()["error"]["code"] == "session_conflict"
            other = client.post(other.request.url, json=body)  # the documented answer: re-send
        assert other.status_code == 200 and other.json()["results"][0]["replay"] is True
        assert other.json()["results"][0]["final_waypoints"] == committed[0].json()["results"][0]["final_waypoints"]
        infos = [client.get(url + "/v1/sessions/race", params={"digest": "true"}).json() for url in (a, b)]
    assert infos[0]["version"] == infos[1]["version"] == 3 and infos[0]["frames_seen"] == 3
    assert infos[0]["digest"] == infos[1]["digest"]


def test_sessions_spread_over_replicas_and_stay_put(fleet, warp_model, warp_references):
    f0, f1 = warp_references["2hz"].frames[:2]
    cams = warp_model.cameras
    replica_ids = {r.id for r in fleet.replicas}
    owners = {}
    with httpx.Client(base_url=fleet.router.url, timeout=120) as client:
        # The ring is built from the replicas' addresses (free ports: a new ring each run), so
        # its shares vary and 8 sessions now and then all land on one of 2 replicas. Sessions
        # go on until both replicas hold one (at least 8, at most 64): with a share p a
        # working router fails with p**64 (below 1e-6 up to p = 0.8); one that pins every
        # session to one replica still fails.
        for k in range(64):
            if k >= 8 and set(owners.values()) == replica_ids:
                break
            sid = f"spread-{k}"
            first = post(client, {"frames": [frame_json(f0, cams, session_id=sid)]}, sid, retries=0)
            second = post(client, {"frames": [frame_json(f1, cams, session_id=sid)]}, sid, retries=0)
            assert first.headers["x-replica-id"] == second.headers["x-replica-id"]
            assert second.json()["results"][0]["history"]["source"] == "memory"  # stayed on its replica
            owners[sid] = first.headers["x-replica-id"]
        info = client.get("/v1/sessions/spread-0")  # routed by the path segment to the same replica
        assert info.headers["x-replica-id"] == owners["spread-0"]
    assert set(owners.values()) == replica_ids, f"{len(owners)} sessions, all on {set(owners.values())}"


def test_store_restart_mid_stream_degrades_then_writes_back(warp_model, warp_references, tmp_path):
    ref = warp_references["12hz"]
    cams = warp_model.cameras
    store = RedisProcess(tmp_path / "store").__enter__()
    f = start_fleet(warp_model.model_dir, store_url=store.url)
    try:
        with httpx.Client(base_url=f.router.url, timeout=120) as client:
            statuses = []
            for i, frame in enumerate(ref.frames):
                if i == 4:
                    store.process.kill()
                    store.process.wait(10)
                if i == 9:
                    store.__enter__()  # the same port, an empty store (nothing was persisted)
                    # every replica's sweeper finds it back (the owner writes the session; the other,
                    # asked below, must be reading the store again too, past its backoff)
                    deadline = time.monotonic() + 60
                    while any(httpx.get(rep.server.url + "/readyz", timeout=5).json()["detail"] for rep in f.replicas):
                        assert time.monotonic() < deadline, "a replica never noticed the store was back"
                        time.sleep(0.05)
                r = post(client, {"frames": [frame_json(frame, cams, session_id="s-restart")], "all_modes": True}, "s-restart", retries=0)
                assert r.status_code == 200, r.text
                result = r.json()["results"][0]
                statuses.append(result["history"]["store"])
                if i in ref.compare:
                    assert_matches_offline(result, ref, i)
                if i == 6:
                    ready = client.get("/readyz", headers={"X-Session-Id": "s-restart"}).json()
                    assert ready["ready"] is True and "degraded" in ready["detail"]
                    metrics = client.get("/metrics", headers={"X-Session-Id": "s-restart"}).text
                    assert "resworld_store_up 0.0" in metrics
            assert statuses[:4] == ["written"] * 4 and set(statuses[4:9]) == {"degraded"}
            assert statuses[-1] == "written"
            # the whole session is in the store again: another replica can take it over exactly
            owner = r.headers["x-replica-id"]
            other = [rep for rep in f.replicas if rep.id != owner][0]
            info = httpx.get(other.server.url + "/v1/sessions/s-restart", params={"digest": "true"}, timeout=30).json()
            mine = client.get("/v1/sessions/s-restart", params={"digest": "true"}, headers={"X-Session-Id": "s-restart"}).json()
            assert info["source"] == "store" and info["digest"] == mine["digest"]
    finally:
        f.__exit__(None, None, None)
        store.__exit__(None, None, None)


def test_a_store_emptied_or_restored_older_loses_nothing(warp_model, warp_references, tmp_path):
    ref = warp_references["12hz"]
    cams = warp_model.cameras
    store = RedisProcess(tmp_path / "store").__enter__()
    cli = lambda *args: subprocess.run(["redis-cli", "-p", str(store.port), *args], capture_output=True, text=True, check=True)  # noqa: E731
    f = start_fleet(warp_model.model_dir, store_url=store.url)
    sid, headers = "s-lossy", {"X-Session-Id": "s-lossy"}
    try:
        with httpx.Client(base_url=f.router.url, timeout=120) as client:
            results = []
            for i, frame in enumerate(ref.frames):
                if i == 5:  # idle while the store restarts empty
                    cli("FLUSHALL")
                if i == 8:  # a snapshot on disk: frames 0..7, version 8
                    cli("SAVE")
                if i == 11:  # the store dies and comes back from that snapshot, three commits behind
                    store.process.kill()
                    store.process.wait(10)
                    store.__enter__()  # the same port and directory: redis-server loads dump.rdb
                    assert cli("HGET", f"resworld:{warp_model.manifest.model_hash}:{{{sid}}}:meta", "version").stdout.strip() == "8"
                    # a sweep that fell into the restart backs its replica off: wait until both use the store again
                    deadline = time.monotonic() + 60
                    while any(httpx.get(rep.server.url + "/readyz", timeout=5).json()["detail"] for rep in f.replicas):
                        assert time.monotonic() < deadline, "a replica never noticed the store was back"
                        time.sleep(0.05)
                    assert client.get(f"/v1/sessions/{sid}", headers=headers).json()["version"] == 11  # the owner's copy
                r = post(client, {"frames": [frame_json(frame, cams, session_id=sid)], "all_modes": True}, sid, retries=0)
                assert r.status_code == 200, r.text
                result = r.json()["results"][0]
                results.append(result)
                if i in ref.compare:
                    assert_matches_offline(result, ref, i)
            assert [res["history"]["reset"] for res in results] == [True] + [False] * (len(ref.frames) - 1)
            assert [res["history"]["source"] for res in results] == ["none"] + ["memory"] * (len(ref.frames) - 1)
            # "degraded" only where a replica's first command after the restart met a connection the kill broke
            assert {res["history"]["store"] for res in results[:11]} == {"written"} and results[-1]["history"]["store"] == "written"
            # the store holds the whole session again, at the owner's version: another replica takes it over exactly
            owner = r.headers["x-replica-id"]
            other = [rep for rep in f.replicas if rep.id != owner][0]
            theirs = httpx.get(other.server.url + f"/v1/sessions/{sid}", params={"digest": "true"}, timeout=30).json()
            mine = client.get(f"/v1/sessions/{sid}", params={"digest": "true"}, headers=headers).json()
            assert theirs["source"] == "store" and theirs["digest"] == mine["digest"]
            assert theirs["version"] == mine["version"] == theirs["frames_seen"] == len(ref.frames)
    finally:
        f.__exit__(None, None, None)
        store.__exit__(None, None, None)
