"""The history store: one test suite that the in-process and the Redis implementation both pass.

The Redis tests run a real ``redis-server`` (Debian package) on a free loopback port; they
fail, not skip, when it is missing.
"""

from __future__ import annotations

import asyncio
import subprocess

import numpy as np
import pytest

from resworld.geometry import can_bus_row
from service.engine import CachedFrame
from resworld_fleet.process import free_port
from service.schemas import FrameResult
from service.sessions import History, HistoryPolicy, Replay
from service.store import LocalHistoryStore, RedisHistoryStore, StoreConflict, StoreError, StoreHealth, open_store
from tests.conftest import pose

POLICY = HistoryPolicy(num_frames=3, spacing_s=0.5, tolerance_s=0.15, max_frames=4, replay_window=2)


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
    assert run(store.version("s")) is None and run(store.load("s")) is None
    assert run(store.commit("s", 0, History(), h)) == 1
    stored = run(store.load("s"))
    assert stored.version == 1 == run(store.version("s"))
    assert stored.history.digest() == h.digest()
    assert [r.result for r in stored.history.replays] == [r.result for r in h.replays]


def test_versions_count_commits_and_a_stale_writer_loses(make_store, run):
    store = make_store()
    h1 = grow(History(), [0.0])
    h2 = grow(h1, [0.5, 1.0, 1.5, 2.0])  # past max_frames: frames are dropped, the store drops them too
    assert run(store.commit("s", 0, History(), h1)) == 1
    assert run(store.commit("s", 1, h1, h2)) == 2
    with pytest.raises(StoreConflict) as info:
        run(store.commit("s", 1, h1, grow(h1, [0.7])))  # wrote from version 1, but the store is at 2
    assert (info.value.expected, info.value.current) == (1, 2)
    assert run(store.load("s")).history.digest() == h2.digest()  # the loser changed nothing
    assert run(store.commit("s", None, History(), h1)) == 3  # unconditional: a replica putting its copy back
    assert run(store.load("s")).history.digest() == h1.digest()


def test_racing_writers_commit_exactly_once(make_store, run):
    store = make_store()
    base = grow(History(), [0.0])
    run(store.commit("s", 0, History(), base))

    async def race():
        return await asyncio.gather(
            *(store.commit("s", 1, base, grow(base, [0.5 + 0.01 * i])) for i in range(4)), return_exceptions=True
        )

    outcomes = run(race())
    assert sum(1 for o in outcomes if o == 2) == 1
    assert sum(1 for o in outcomes if isinstance(o, StoreConflict)) == 3
    assert run(store.version("s")) == 2


def test_delete(make_store, run):
    store = make_store()
    run(store.commit("s", 0, History(), grow(History(), [0.0, 0.5])))
    assert run(store.delete("s")) is True
    assert run(store.version("s")) is None and run(store.load("s")) is None
    assert run(store.delete("s")) is False


def test_keys_carry_the_model_hash(make_store, run):
    a, same, other = make_store("model-a"), make_store("model-a"), make_store("model-b")
    run(a.commit("s", 0, History(), grow(History(), [0.0])))
    assert run(same.version("s")) == (1 if a.shared else None)  # a replica of the same model shares it
    assert run(other.version("s")) is None  # another model's replica never sees these features


def test_released_hot_copy_drops_only_an_unshared_store(make_store, run):
    store = make_store()
    run(store.commit("s", 0, History(), grow(History(), [0.0])))
    store.released("s")
    assert (run(store.version("s")) is None) == (not store.shared)


# --------------------------------------------------------------------------- Redis specifics


def test_redis_keys_have_the_session_ttl_and_dropped_frames_are_deleted(redis_server, run):
    store = RedisHistoryStore(redis_server.url, "ttl-model", ttl_s=30)
    h1 = grow(History(), [0.0, 0.5, 1.0, 1.5])
    run(store.commit("s", 0, History(), h1))
    h2 = grow(h1, [2.0, 2.5])
    run(store.commit("s", 1, h1, h2))
    keys = redis_cli(redis_server, "--scan", "--pattern", "resworld:ttl-model:*").split()
    assert len(keys) == 1 + len(h2.entries)  # the meta hash and one key per cached frame, no leftovers
    for key in keys:
        assert 0 < int(redis_cli(redis_server, "PTTL", key)) <= 30_000


def test_unreachable_redis_is_a_store_error_not_a_hang(run):
    store = RedisHistoryStore(f"redis://127.0.0.1:{free_port()}/0", "m", ttl_s=30, timeout_s=0.2)
    with pytest.raises(StoreError):
        run(store.version("s"))
    with pytest.raises(StoreError):
        run(store.commit("s", 0, History(), grow(History(), [0.0])))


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
