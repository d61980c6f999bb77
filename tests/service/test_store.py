"""The history store: one test suite that the in-process and the Redis implementation both pass,
then the replicas' conflict policy against a real store.

The Redis tests run a real ``redis-server`` (Debian package) on a free loopback port; they
fail, not skip, when it is missing. The policy tests run two apps (replicas A and B) on
one store and disturb it between frames: emptied, restored to an older copy, a session
deleted through the other replica, a refusal for memory.
"""

from __future__ import annotations

import asyncio
import subprocess
import time

import numpy as np
import pytest

from resworld.geometry import can_bus_row
from service.engine import CachedFrame
from resworld_fleet.process import free_port
from service.schemas import FrameResult
from service.sessions import History, HistoryPolicy, Replay, Stamp
from service.store import Head, LocalHistoryStore, RedisHistoryStore, StoreConflict, StoreError, StoreHealth, open_store
from tests.conftest import pose
from tests.service.conftest import assert_matches_offline, drive, frame_json, metric

POLICY = HistoryPolicy(num_frames=3, spacing_s=0.5, tolerance_s=0.15, max_frames=4, replay_window=2)
L = Stamp.mint(1_700_000_000.0)  # one lineage: its versions L1, L2, ...
L1, L2 = L, L.next()


@pytest.fixture(scope="module")
def redis_server(tmp_path_factory):
    """A throwaway redis-server (the fleet's own launcher): no persistence, loopback only."""
    from resworld_fleet.supervisor import RedisProcess
    from resworld_fleet.router import MissingProgram

    try:
        server = RedisProcess(tmp_path_factory.mktemp("redis"))
    except MissingProgram as exc:
        pytest.fail(str(exc))
    with server:
        yield server


def redis_cli(server, *args: str) -> str:
    return subprocess.run(["redis-cli", "-p", str(server.port), *args], capture_output=True, text=True, check=True).stdout.strip()


@pytest.fixture(params=["local", "redis"])
def make_store(request, redis_server):
    opened = []

    def make(model_hash: str = "m1") -> LocalHistoryStore | RedisHistoryStore:
        store = LocalHistoryStore() if request.param == "local" else RedisHistoryStore(redis_server.url, model_hash, ttl_s=60)
        opened.append(store)
        return store

    yield make
    if request.param == "redis":
        redis_cli(redis_server, "FLUSHALL")


@pytest.fixture
def run():
    """Run coroutines on one event loop for the whole test (a Redis connection belongs to its loop)."""
    loop = asyncio.new_event_loop()
    yield loop.run_until_complete
    loop.close()


def cached(t: float, project: bool = False) -> CachedFrame:
    rng = np.random.default_rng(int(t * 1000))
    p = pose(8.0 * t, 1.0, 0.1 * t)
    extra = {}
    if project:
        extra = dict(
            intrinsics=rng.normal(size=(2, 3, 3)),
            cam_to_ego=rng.normal(size=(2, 4, 4)),
            post_rot=rng.normal(size=(2, 3, 3)),
            post_tran=rng.normal(size=(2, 3)),
        )
    shape = (2, 3, 4, 5) if project else (4, 6, 6)
    return CachedFrame(t, p, can_bus_row(p), rng.normal(size=shape).astype(np.float32), **extra)


def result(t: float) -> FrameResult:
    from service.schemas import HistoryInfo, HistorySlot, ModelRef, Timing

    wp = [[0.1 * i, 1.0 * i] for i in range(6)]
    return FrameResult(
        session_id="s",
        timestamp=t,
        command="straight",
        prior_waypoints=wp,
        final_waypoints=wp,
        history=HistoryInfo(frames=[HistorySlot(slot=0, target_timestamp=t, timestamp=t, stand_in=False)], reset=False, history_length=1),
        timing=Timing(decode_ms=1, queue_ms=0, image_ms=1, bev_ms=1, head_ms=1, total_ms=4, batch_size=1),
        model=ModelRef(name="m", version="v", hash="h"),
    )


def grow(history: History, times: list[float], project: bool = False) -> History:
    from service.engine import FrameInput

    for t in times:
        c = cached(t, project)
        frame = FrameInput(t, 2, np.zeros((1, 1, 1, 3), np.uint8), np.eye(3)[None], np.eye(4)[None], np.eye(3)[None], np.zeros((1, 3)), c.ego_to_global, c.can_bus_row)
        history = history.with_frame(history.admit(frame, False, POLICY), c, POLICY)
        history = history.with_replay(Replay(t, f"digest-{t}", result(t)), POLICY)
    return history


# --------------------------------------------------------------------------- the cached-entry codec


@pytest.mark.parametrize("project", [False, True])
def test_cached_frame_round_trips_bit_for_bit(project):
    c = cached(0.5, project)
    back = CachedFrame.from_bytes(c.to_bytes())
    assert back.timestamp == c.timestamp
    for a, b in zip(c.arrays(), back.arrays()):
        assert (a is None) == (b is None)
        if a is not None:
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes() and b.flags.writeable
    assert len(c.to_bytes()) < c.nbytes + 1024  # no overhead worth the name, no lossy compression


@pytest.mark.parametrize("blob", [b"", b"RWCF1\n\x05\x00\x00\x00{}", b"something else"])
def test_foreign_blobs_are_refused(blob):
    with pytest.raises((ValueError, KeyError)):
        CachedFrame.from_bytes(blob)


def test_truncated_blob_is_refused():
    data = cached(0.5).to_bytes()
    with pytest.raises(ValueError):
        CachedFrame.from_bytes(data[:-1])


# --------------------------------------------------------------------------- the interface, both implementations


@pytest.mark.parametrize("project", [False, True])
def test_commit_then_load_is_the_same_history(make_store, project, run):
    store = make_store()
    h = grow(History(), [0.0, 0.5, 1.0], project)
    assert run(store.head("s")) == Head(None, None) and run(store.load("s")) is None
    run(store.commit("s", None, History(), h, L1))
    stored = run(store.load("s"))
    assert stored.stamp == L1 == run(store.head("s")).stamp
    assert stored.history.digest() == h.digest()
    assert [r.result for r in stored.history.replays] == [r.result for r in h.replays]


def test_commits_are_checked_against_the_copy_read_and_a_stale_writer_loses(make_store, run):
    store = make_store()
    h1 = grow(History(), [0.0])
    h2 = grow(h1, [0.5, 1.0, 1.5, 2.0])  # past max_frames: frames are dropped, the store drops them too
    run(store.commit("s", None, History(), h1, L1))
    run(store.commit("s", L1, h1, h2, L2))
    with pytest.raises(StoreConflict) as info:
        run(store.commit("s", L1, h1, grow(h1, [0.7]), L2))  # wrote from version 1, but the store is at 2
    assert (info.value.expected, info.value.current) == (L1, L2)
    with pytest.raises(StoreConflict):
        run(store.commit("s", None, History(), h1, L1))  # "no copy" is a copy read too
    assert run(store.load("s")).history.digest() == h2.digest()  # the losers changed nothing
    # a replica putting its whole copy back under its own stamp, against what it read
    h3 = grow(h2, [2.5])
    run(store.commit("s", L2, History(), h3, Stamp(L.lineage, 7)))
    stored = run(store.load("s"))
    assert stored.stamp == Stamp(L.lineage, 7) and stored.history.digest() == h3.digest()


def test_racing_writers_commit_exactly_once(make_store, run):
    store = make_store()
    base = grow(History(), [0.0])
    run(store.commit("s", None, History(), base, L1))

    async def race():
        return await asyncio.gather(
            *(store.commit("s", L1, base, grow(base, [0.5 + 0.01 * i]), L2) for i in range(4)), return_exceptions=True
        )

    outcomes = run(race())
    assert sum(1 for o in outcomes if o is None) == 1
    assert sum(1 for o in outcomes if isinstance(o, StoreConflict)) == 3
    assert run(store.head("s")).stamp == L2


def test_delete_leaves_a_tombstone_naming_the_newest_lineage(make_store, run):
    store = make_store()
    run(store.commit("s", None, History(), grow(History(), [0.0, 0.5]), L1))
    assert run(store.delete("s")) is True
    assert run(store.head("s")) == Head(None, L.lineage) and run(store.load("s")) is None
    assert run(store.delete("s", "0000000000000-older")) is False  # an older lineage never lowers the tombstone
    assert run(store.head("s")).tombstone == L.lineage
    newer = Stamp.mint(1_800_000_000.0)
    assert run(store.delete("s", newer.lineage)) is False  # nothing stored, but the caller's copy is deleted too
    assert run(store.head("s")).tombstone == newer.lineage
    run(store.commit("s", None, History(), grow(History(), [9.0]), Stamp.mint(1_900_000_000.0)))  # started afresh
    assert run(store.head("s")).stamp.lineage > run(store.head("s")).tombstone


def test_keys_carry_the_model_hash(make_store, run):
    a, same, other = make_store("model-a"), make_store("model-a"), make_store("model-b")
    run(a.commit("s", None, History(), grow(History(), [0.0]), L1))
    assert run(same.head("s")).stamp == (L1 if a.shared else None)  # a replica of the same model shares it
    assert run(other.head("s")).stamp is None  # another model's replica never sees these features


def test_released_hot_copy_drops_only_an_unshared_store(make_store, run):
    store = make_store()
    run(store.commit("s", None, History(), grow(History(), [0.0]), L1))
    store.released("s")
    assert (run(store.head("s")).stamp is None) == (not store.shared)


# --------------------------------------------------------------------------- Redis specifics


def test_redis_keys_have_the_session_ttl_and_dropped_frames_are_deleted(redis_server, run):
    store = RedisHistoryStore(redis_server.url, "ttl-model", ttl_s=30)
    h1 = grow(History(), [0.0, 0.5, 1.0, 1.5])
    run(store.commit("s", None, History(), h1, L1))
    h2 = grow(h1, [2.0, 2.5])
    run(store.commit("s", L1, h1, h2, L2))
    keys = redis_cli(redis_server, "--scan", "--pattern", "resworld:ttl-model:*").split()
    assert len(keys) == 1 + len(h2.entries)  # the meta hash and one key per cached frame, no leftovers
    for key in keys:
        assert 0 < int(redis_cli(redis_server, "PTTL", key)) <= 30_000


def test_unreachable_redis_is_a_store_error_not_a_hang(run):
    store = RedisHistoryStore(f"redis://127.0.0.1:{free_port()}/0", "m", ttl_s=30, timeout_s=0.2)
    with pytest.raises(StoreError):
        run(store.head("s"))
    with pytest.raises(StoreError):
        run(store.commit("s", None, History(), grow(History(), [0.0]), L1))
    with pytest.raises(StoreError):
        run(store.delete("s"))


def test_open_store_by_url():
    assert isinstance(open_store(None, "m", 60, 0.5), LocalHistoryStore)
    assert isinstance(open_store("valkey://127.0.0.1:1/0", "m", 60, 0.5), RedisHistoryStore)
    with pytest.raises(ValueError, match="redis://"):
        open_store("memcached://x", "m", 60, 0.5)


def test_health_backs_off_exponentially_and_recovers():
    h = StoreHealth(min_backoff_s=0.5, max_backoff_s=4.0)
    assert h.may_try(0.0)
    h.failed(RuntimeError("down"), now=10.0)
    assert not h.up and not h.may_try(10.4) and h.may_try(10.5)
    for expected in (1.0, 2.0, 4.0, 4.0):
        h.failed(RuntimeError("still down"), now=20.0)
        assert h.backoff_s == expected
    h.succeeded()
    assert h.up and h.may_try(0.0) and h.detail is None


# --------------------------------------------------------------------------- the conflict policy


@pytest.mark.parametrize(
    ("copy", "dirty", "head", "expected"),
    [
        (None, False, Head(None), "current"),  # nothing anywhere
        (None, False, Head(L2), "adopt"),  # this replica lacks the session
        (L2, False, Head(L2), "current"),
        (L1, False, Head(L2), "adopt"),  # another replica committed since
        (L2, True, Head(L2), "adopt"),  # a write that may have landed: the store's copy is the one others see
        (L2, False, Head(None), "repair"),  # the store lost it (restarted empty)
        (L2, True, Head(L1), "repair"),  # the store holds an older copy (restored from a snapshot)
        (L2, False, Head(Stamp("0000000000001-aaaa", 9)), "repair"),  # an older lineage, whatever its version
        (L1, False, Head(Stamp(Stamp.mint(1_800_000_000.0).lineage, 1)), "adopt"),  # deleted, then started afresh elsewhere
        (L2, False, Head(None, L.lineage), "deleted"),  # deleted through another replica
        (L2, True, Head(None, Stamp.mint(1_800_000_000.0).lineage), "deleted"),  # a newer deletion covers older lineages
        (L2, False, Head(None, "0000000000001-aaaa"), "repair"),  # an older lineage's tombstone is not this one's
    ],
)
def test_a_store_copy_is_adopted_only_when_strictly_newer(copy, dirty, head, expected):
    from service.replication import verdict

    assert verdict(copy, dirty, head) == expected


@pytest.fixture
def replicas(redis_server, warp_model, client_factory):
    """Two apps (replicas A and B) of the warp model on the module's redis-server."""
    make = lambda: client_factory(warp_model.model_dir, max_batch_size=2, store_url=redis_server.url)  # noqa: E731
    yield make(), make()
    redis_cli(redis_server, "FLUSHALL")


def plan(client, frame, cameras: list[str], sid: str) -> dict:
    r = client.post("/v1/plan", json={"frames": [frame_json(frame, cameras, session_id=sid)], "all_modes": True})
    assert r.status_code == 200, r.text
    return r.json()["results"][0]


def info(client, sid: str) -> dict:
    r = client.get(f"/v1/sessions/{sid}", params={"digest": "true"})
    assert r.status_code == 200, r.text
    return r.json()


def replica_store(redis_server, warp_model) -> RedisHistoryStore:
    """The store as the replicas see it (their model hash, their encoding)."""
    return RedisHistoryStore(redis_server.url, warp_model.manifest.model_hash, ttl_s=60)


def test_an_emptied_store_loses_nothing_and_is_repaired(replicas, redis_server, warp_model, warp_references, client_factory):
    _, b = replicas
    # A's sweeper stays away: the session's next frame alone finds the store empty and repairs it
    a = client_factory(warp_model.model_dir, max_batch_size=2, store_url=redis_server.url, sweep_interval_s=600)
    ref = warp_references["12hz"]
    for i, f in enumerate(ref.frames):
        if i == 7:  # idle while the store restarts empty
            redis_cli(redis_server, "FLUSHALL")
            assert b.get("/v1/sessions/empty").status_code == 404
        result = plan(a, f, warp_model.cameras, "empty")
        assert (result["history"]["reset"], result["history"]["store"]) == (i == 0, "written")
        assert result["history"]["source"] == ("none" if i == 0 else "memory")
        if i in ref.compare:
            assert_matches_offline(result, ref, i)
        if i == 7:  # repaired by this frame: the other replica finds the whole history, at the version it had
            mine, theirs = info(a, "empty"), info(b, "empty")
            assert theirs["source"] == "store" and theirs["digest"] == mine["digest"]
            assert theirs["version"] == mine["version"] == 8 and theirs["frames_seen"] == 8


def test_the_sweeper_repairs_idle_sessions_once_the_store_restarted_empty(replicas, redis_server, warp_model):
    a, b = replicas
    frames = drive(warp_model.cfg, [0.0, 0.5], seed=20)
    for sid in ("idle-1", "idle-2"):
        for f in frames:
            plan(a, f, warp_model.cameras, sid)
    wait = lambda: time.monotonic() + 30  # noqa: E731  (the test apps sweep every 0.05 s)
    deadline = wait()
    while metric(a, "resworld_store_seconds_count", op="ping") in (None, 0.0):  # A has read the store's epoch
        assert time.monotonic() < deadline
        time.sleep(0.02)
    redis_cli(redis_server, "FLUSHALL")  # no frame follows: the sweeper finds the new epoch and writes both back
    deadline = wait()
    while any(b.get(f"/v1/sessions/{sid}").status_code == 404 for sid in ("idle-1", "idle-2")):
        assert time.monotonic() < deadline, "the sweeper never wrote the sessions back"
        time.sleep(0.05)
    for sid in ("idle-1", "idle-2"):
        mine, theirs = info(a, sid), info(b, sid)
        assert theirs["source"] == "store" and theirs["digest"] == mine["digest"] and theirs["version"] == 2


def test_an_older_store_never_rolls_a_session_back(replicas, redis_server, warp_model, warp_references, run):
    a, b = replicas
    ref = warp_references["12hz"]
    store = replica_store(redis_server, warp_model)
    for i, f in enumerate(ref.frames):
        if i == 7:
            snapshot = run(store.load("older"))  # the store as a snapshot taken after frame 6 holds it
        if i == 10:  # restored from that snapshot (AOF everysec crash, a lagging replica): version 7 of 10
            run(store.commit("older", run(store.head("older")).stamp, History(), snapshot.history, snapshot.stamp))
            assert info(b, "older")["version"] == 7
        result = plan(a, f, warp_model.cameras, "older")
        assert not result["history"]["reset"] or i == 0
        assert result["history"]["source"] == ("none" if i == 0 else "memory")  # never the older copy
        if i in ref.compare:
            assert_matches_offline(result, ref, i)
    mine, theirs = info(a, "older"), info(b, "older")
    assert mine["frames_seen"] == theirs["frames_seen"] == len(ref.frames)  # every frame counted, none lost
    assert theirs["source"] == "store" and theirs["digest"] == mine["digest"] and theirs["version"] == len(ref.frames)
    run(store.close())


def test_an_older_store_is_repaired_by_a_resent_frame_alone(replicas, redis_server, warp_model, run):
    a, b = replicas
    frames = drive(warp_model.cfg, [0.0, 0.5, 1.0], seed=21)
    store = replica_store(redis_server, warp_model)
    plan(a, frames[0], warp_model.cameras, "idle")
    snapshot = run(store.load("idle"))
    for f in frames[1:]:
        plan(a, f, warp_model.cameras, "idle")
    run(store.commit("idle", run(store.head("idle")).stamp, History(), snapshot.history, snapshot.stamp))
    assert info(b, "idle")["version"] == 1
    # a request of replays only commits nothing, but its read finds the store behind and writes the copy back
    again = a.post("/v1/plan", json={"frames": [frame_json(frames[-1], warp_model.cameras, session_id="idle")]})
    assert again.status_code == 200, again.text
    history = again.json()["results"][0]
    assert history["replay"] is True and history["history"]["store"] == "written"
    mine, theirs = info(a, "idle"), info(b, "idle")
    assert theirs["version"] == mine["version"] == 3 and theirs["digest"] == mine["digest"]
    run(store.close())


def test_a_delete_through_another_replica_still_deletes(replicas, warp_model):
    a, b = replicas
    frames = drive(warp_model.cfg, [0.0, 0.5, 1.0], seed=22)
    for f in frames[:2]:
        plan(a, f, warp_model.cameras, "gone")
    r = b.delete("/v1/sessions/gone")  # B holds no hot copy: the store's half alone
    assert r.status_code == 200 and r.json()["deleted"] is True
    assert b.get("/v1/sessions/gone").status_code == 404
    result = plan(a, frames[2], warp_model.cameras, "gone")  # A's hot copy goes: the tombstone names its lineage
    assert (result["history"]["reset_reason"], result["history"]["source"]) == ("session_start", "none")
    assert info(b, "gone")["frames_seen"] == 1  # started afresh, and the other replica sees the new lineage


def test_a_delete_with_the_store_down_is_refused_and_keeps_the_session(warp_model, client_factory):
    client = client_factory(warp_model.model_dir, max_batch_size=2, store_url=f"redis://127.0.0.1:{free_port()}/0", store_timeout_s=0.2)
    f = drive(warp_model.cfg, [0.0], seed=23)[0]
    assert plan(client, f, warp_model.cameras, "kept")["history"]["store"] == "degraded"
    before = info(client, "kept")
    r = client.delete("/v1/sessions/kept")
    assert r.status_code == 503 and r.json()["error"]["code"] == "store_unavailable" and "Retry-After" in r.headers
    assert info(client, "kept")["digest"] == before["digest"]  # nothing deleted here either


def test_a_memory_budget_refusal_leaves_the_store_as_it_was(redis_server, warp_model, client_factory, run):
    bev = 64 * 32 * 32 * 4
    client = client_factory(warp_model.model_dir, max_batch_size=2, store_url=redis_server.url, max_cached_bytes=bev + bev // 2)
    frames = drive(warp_model.cfg, [0.0, 0.5], seed=24)
    store = replica_store(redis_server, warp_model)
    plan(client, frames[0], warp_model.cameras, "budget")
    before = run(store.load("budget"))
    r = client.post("/v1/plan", json={"frames": [frame_json(frames[1], warp_model.cameras, session_id="budget")]})
    assert r.status_code == 503 and r.json()["error"]["code"] == "memory_budget"
    after = run(store.load("budget"))
    assert after.stamp == before.stamp and after.history.digest() == before.history.digest()
    run(store.close())
    redis_cli(redis_server, "FLUSHALL")


def test_a_reservation_holds_the_room_until_its_commit():
    """The room a commit needs is taken before its store write: a request that comes meanwhile is the one refused."""
    from service.errors import Unavailable
    from service.sessions import SessionState, SessionStore

    frame = cached(0.0)
    store = SessionStore(10, ttl_s=600, max_cached_bytes=3 * frame.nbytes)
    a, b = SessionState("a", 0.0, 0.0), SessionState("b", 0.0, 0.0)
    a.users = b.users = 1  # both in use: nothing may be evicted for the other
    grow_a = {"a": grow(History(), [0.0, 0.5])}
    grow_b = {"b": grow(History(), [0.0, 0.5])}
    with store.reserve({"a": a}, grow_a):
        with pytest.raises(Unavailable) as refused:
            store.check_room({"b": b}, grow_b)  # 2 + 2 frames > 3: b is refused while a's write is under way
        assert refused.value.code == "memory_budget"
        store.commit({"a": a}, grow_a, reserved=True)  # never refused once reserved
    assert store.cached_bytes == 2 * frame.nbytes and a.stamp is not None and a.stamp.version == 1


def test_a_write_through_repairs_a_store_that_lost_the_copy_but_never_rolls_one_back(redis_server, run):
    """The connector's write path alone (no read before it, as when a backoff skipped the read)."""
    from service.errors import Conflict
    from service.metrics import Metrics
    from service.replication import connect
    from service.sessions import SessionState, SessionStore

    store = RedisHistoryStore(redis_server.url, "connector", ttl_s=60)
    sessions = SessionStore(10, ttl_s=600)
    replication = connect(store, sessions, Metrics(2), retry_max_s=1.0, retry_after_s=1)
    s = SessionState("w", 0.0, 0.0)
    h = [grow(History(), [0.0])]
    for t in (0.5, 1.0, 1.5):
        h.append(grow(h[-1], [t]))

    def write(new: History) -> Stamp:
        stamp, label = run(replication.write(s, new))
        assert label == "written" and not s.dirty
        sessions.replace(s, new, stamp)
        return stamp

    first = write(h[0])
    redis_cli(redis_server, "FLUSHALL")  # lost while the request ran: the commit against version 1 is written back whole
    assert write(h[1]) == first.next() == run(store.head("w")).stamp
    assert run(store.load("w")).history.digest() == h[1].digest()
    # another replica advances the session: this replica's stale write is refused, the store keeps the newer copy
    ahead = s.stamp.next()
    run(store.commit("w", s.stamp, h[1], h[2], ahead))
    with pytest.raises(Conflict) as refused:
        run(replication.write(s, grow(h[1], [1.2])))
    assert refused.value.code == "session_conflict"
    assert run(store.head("w")).stamp == ahead and run(store.load("w")).history.digest() == h[2].digest()
    # deleted through another replica: the write does not bring it back
    sessions.replace(s, h[2], ahead)
    run(store.delete("w"))
    with pytest.raises(Conflict):
        run(replication.write(s, h[3]))
    assert run(store.head("w")) == Head(None, ahead.lineage)
    run(store.close())
    redis_cli(redis_server, "FLUSHALL")


def test_a_frame_gone_from_the_store_leaves_the_rest_of_the_session(redis_server, run):
    """An evicted frame blob (maxmemory) costs that frame only: no StoreError, the same stamp, and the
    next commit against it writes the whole copy again."""
    store = RedisHistoryStore(redis_server.url, "evicted", ttl_s=60)
    h1 = grow(History(), [0.0, 0.5, 1.0])
    run(store.commit("s", None, History(), h1, L1))
    middle = next(k for k in redis_cli(redis_server, "--scan", "--pattern", "resworld:evicted:*:f:*").split() if ":f:0.5:" in k)
    redis_cli(redis_server, "DEL", middle)
    stored = run(store.load("s"))
    assert stored.stamp == L1 and [e.timestamp for e in stored.history.entries] == [0.0, 1.0]
    assert stored.history.dropped == (0, 1)  # the frame before 1.0 counts as dropped
    h2 = grow(stored.history, [1.5])
    run(store.commit("s", L1, stored.history, h2, L2))
    assert run(store.load("s")).history.digest() == h2.digest()


def test_a_session_gone_between_head_and_load_starts_afresh_on_a_replica_without_it(run):
    """The store's copy expires (or is deleted) between the connector's two reads, and this replica has
    no copy of its own: nothing to adopt, nothing to repair, no error."""
    from service.metrics import Metrics
    from service.replication import connect
    from service.sessions import SessionState, SessionStore

    class Vanishing(LocalHistoryStore):
        shared = True

        async def head(self, session_id: str) -> Head:
            return Head(L2)  # a copy is there when asked about ...

        async def load(self, session_id: str):
            return None  # ... and gone when loaded

    sessions = SessionStore(10, ttl_s=600)
    replication = connect(Vanishing(), sessions, Metrics(2), retry_max_s=1.0, retry_after_s=1)
    s = SessionState("gone", 0.0, 0.0)
    assert run(replication.sync(s)) == "none"
    assert s.stamp is None and not s.history.entries and replication.degraded() is None


def test_a_store_lists_its_sessions_up_to_a_limit(make_store, run):
    store = make_store()
    assert run(store.sessions(10)) == ([], False)
    run(store.commit("a", None, History(), grow(History(), [0.0, 0.5]), L1))
    run(store.commit("b", None, History(), grow(History(), [3.0]), Stamp.mint(1_700_000_001.0)))
    listed, more = run(store.sessions(10))
    assert not more and sorted((s.session_id, s.last_timestamp, s.history_length) for s in listed) == [("a", 0.5, 2), ("b", 3.0, 1)]
    one, more = run(store.sessions(1))
    assert len(one) == 1 and more


def test_every_replica_lists_the_fleets_sessions(replicas, warp_model):
    a, b = replicas
    f = drive(warp_model.cfg, [0.0, 0.5], seed=24)
    for frame in f:
        plan(a, frame, warp_model.cameras, "on-a")
    plan(b, f[0], warp_model.cameras, "on-b")
    for client, here in ((a, "on-a"), (b, "on-b")):
        body = client.get("/v1/sessions").json()
        assert body["scope"] == "fleet" and not body["truncated"]
        rows = {s["session_id"]: s for s in body["sessions"]}
        assert set(rows) == {"on-a", "on-b"}
        assert [sid for sid, s in rows.items() if s["held_here"]] == [here]
    assert {k: v for k, v in rows["on-a"].items() if k != "held_here"} == {
        "session_id": "on-a", "last_timestamp": 0.5, "history_length": 2, "watchers": 0}


def test_without_a_reachable_store_the_list_is_this_replicas(warp_model, client_factory):
    client = client_factory(warp_model.model_dir, max_batch_size=2, store_url=f"redis://127.0.0.1:{free_port()}/0", store_timeout_s=0.2)
    plan(client, drive(warp_model.cfg, [0.0], seed=25)[0], warp_model.cameras, "alone")
    body = client.get("/v1/sessions").json()
    assert body["scope"] == "replica" and [s["session_id"] for s in body["sessions"]] == ["alone"]
