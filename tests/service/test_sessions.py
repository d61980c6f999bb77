"""History selection by time, resets, ordering, memory bound, store TTL/cap/locks (no model)."""

from __future__ import annotations

import asyncio
import subprocess
import sys

import numpy as np
import pytest

from resworld.geometry import can_bus_row
from service.types import CachedFrame, FrameInput
from service.errors import Conflict, NotFound, Unavailable
from service.sessions import History, HistoryPolicy, Replay, SessionStore, check_order, select_history
from tests.conftest import pose

POLICY = HistoryPolicy(num_frames=3, spacing_s=0.5, tolerance_s=0.15, gap_s=2.0, jump_m=10.0, max_speed_mps=70.0)


def cached(t: float, x: float = 0.0) -> CachedFrame:
    p = pose(x, 0.0, 0.0)
    return CachedFrame(timestamp=t, ego_to_global=p, can_bus_row=can_bus_row(p), features=np.full((2, 3), t, np.float32))


def frame_at(t: float, x: float = 0.0) -> FrameInput:
    p = pose(x, 0.0, 0.0)
    z = np.zeros((1, 3))
    return FrameInput(t, 2, np.zeros((1, 2, 2, 3), np.uint8), np.eye(3)[None], np.eye(4)[None], np.eye(3)[None], z, p, can_bus_row(p))


def stream(times: list[float], speed: float = 8.0) -> History:
    """Feed frames at ``times`` through admit/with_frame, as the planner does."""
    h = History()
    for t in times:
        adm = h.admit(frame_at(t, speed * t), False, POLICY)
        h = h.with_frame(adm, cached(t, speed * t), POLICY)
    return h


def test_the_session_table_and_the_store_load_without_onnxruntime():
    """Reading and writing history needs no inference runtime (a fresh interpreter, so nothing is loaded yet)."""
    code = (
        "import sys, service.types, service.sessions, service.store; "
        "loaded = [m for m in ('onnxruntime', 'service.engine', 'resworld_runtime.loader') if m in sys.modules]; "
        "assert not loaded, loaded"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def test_keyframes_at_2hz():
    entries = [cached(t) for t in (0.0, 0.5, 1.0)]
    targets, chosen = select_history(entries, 1.5, POLICY)
    assert targets == [1.0, 0.5]
    assert [c.timestamp for c in chosen] == [1.0, 0.5]


def test_12hz_stream_gets_half_second_spacing():
    times = [i / 12 for i in range(30)]
    entries = [cached(t) for t in times[:-1]]
    _, chosen = select_history(entries, times[-1], POLICY)
    got = [times[-1] - c.timestamp for c in chosen]
    assert got == pytest.approx([0.5, 1.0], abs=1 / 24)


def test_jittered_stream_picks_nearest():
    rng = np.random.default_rng(0)
    times = np.cumsum(rng.uniform(0.06, 0.11, 40)).tolist()
    entries = [cached(t) for t in times[:-1]]
    t = times[-1]
    _, chosen = select_history(entries, t, POLICY)
    for j, c in enumerate(chosen, start=1):
        best = min(times[:-1], key=lambda s: abs(s - (t - 0.5 * j)))
        assert c.timestamp == best


def test_missing_history_stands_in():
    entries = [cached(0.0), cached(0.2)]  # 0.8 s before t = 1.0: nothing near t - 0.5 or t - 1.0 except 0.0
    _, chosen = select_history(entries, 1.0, POLICY)
    assert chosen[0] is None and chosen[1].timestamp == 0.0
    _, chosen = select_history([], 1.0, POLICY)
    assert chosen == [None, None]


def test_tolerance_edge():
    assert select_history([cached(0.35)], 1.0, POLICY)[1][0] is not None  # |0.35 - 0.5| = 0.15
    assert select_history([cached(0.34)], 1.0, POLICY)[1][0] is None


def test_memory_is_bounded_by_time():
    h = stream([i / 12 for i in range(60)])
    span = h.entries[-1].timestamp - h.entries[0].timestamp
    assert span <= POLICY.horizon_s + 1e-9
    assert len(h.entries) <= int(POLICY.horizon_s * 12) + 2
    assert h.nbytes == sum(e.nbytes for e in h.entries)
    assert h.frames_seen == 60 and h.resets == 1


@pytest.mark.parametrize(
    "t,x,reset,reason",
    [
        (1.0, 8.0, False, None),
        (4.0, 32.0, False, "gap"),  # 3.5 s > 2 s
        (1.0, 100.0, False, "pose_jump"),  # 92 m in 0.5 s
        (1.0, 8.0, True, "client_reset"),
    ],
)
def test_reset_reasons(t, x, reset, reason):
    h = stream([0.0, 0.5])
    adm = h.admit(frame_at(t, x), reset, POLICY)
    assert adm.reset_reason == reason and adm.reset == (reason is not None)
    if reason:
        assert adm.history == [None, None] and adm.base == ()


def test_highway_speed_is_no_pose_jump():
    h = stream([0.0, 0.5], speed=35.0)  # 17.5 m per keyframe: more than 10 m, but plausible
    assert h.admit(frame_at(1.0, 35.0), False, POLICY).reset_reason is None
    # a small displacement at a tiny time step is jitter, not a jump
    assert h.admit(frame_at(0.501, 17.5 + 5.0), False, POLICY).reset_reason is None


def test_first_frame_is_a_session_start():
    assert History().admit(frame_at(3.0), False, POLICY).reset_reason == "session_start"


def test_order():
    h = stream([0.0, 0.5])
    with pytest.raises(Conflict) as info:
        check_order(0.5, h.last_timestamp, False, "frames[0].timestamp")
    assert (info.value.code, info.value.status, info.value.field) == ("duplicate_timestamp", 409, "frames[0].timestamp")
    with pytest.raises(Conflict) as info:
        check_order(0.2, h.last_timestamp, False, "f")
    assert info.value.code == "out_of_order"
    check_order(0.2, h.last_timestamp, True, "f")  # a client reset restarts the clock
    check_order(0.6, 0.5, False, "f")
    check_order(0.0, None, False, "f")  # a session's first frame may have any time


def test_digest_tracks_state():
    a, b = stream([0.0, 0.5]), stream([0.0, 0.5])
    assert a.digest() == b.digest()
    assert stream([0.0, 0.5, 1.0]).digest() != a.digest()


# --------------------------------------------------------------------------- store


class Clock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self):
        return self.now


def commit(store: SessionStore, sid: str, t: float = 0.0) -> None:
    async def go():
        async with store.acquire([sid], 1.0) as sessions:
            h = sessions[sid].history
            adm = h.admit(frame_at(t), False, POLICY)
            store.commit(sessions, {sid: h.with_frame(adm, cached(t), POLICY)})

    asyncio.run(go())


def test_ttl_eviction():
    clock, evicted = Clock(), []
    store = SessionStore(10, ttl_s=60, clock=clock, on_evict=evicted.append)
    commit(store, "a")
    commit(store, "b")
    clock.now += 30
    commit(store, "b", 1.0)
    clock.now += 31
    assert store.get("a") is None and evicted == ["ttl"]  # lazily on access
    assert store.get("b") is not None
    clock.now += 61
    assert store.evict_expired() == 1 and len(store) == 0


def test_cap_evicts_expired_first_then_refuses():
    clock = Clock()
    store = SessionStore(2, ttl_s=60, clock=clock)
    commit(store, "a")
    commit(store, "b")
    with pytest.raises(Unavailable) as info:
        commit(store, "c")
    assert (info.value.status, info.value.code) == (503, "too_many_sessions")
    assert "Retry-After" in info.value.headers
    assert set(store._sessions) == {"a", "b"}
    clock.now += 61
    commit(store, "c")
    assert set(store._sessions) == {"c"}


def test_failed_first_request_leaves_no_session():
    store = SessionStore(2, ttl_s=60)

    async def go():
        with pytest.raises(RuntimeError):
            async with store.acquire(["new"], 1.0):
                raise RuntimeError("inference failed")

    asyncio.run(go())
    assert "new" not in store


def test_requests_for_one_session_are_serialised():
    store = SessionStore(4, ttl_s=60)
    log: list[str] = []

    async def request(name: str):
        async with store.acquire(["s"], 5.0):
            log.append(f"{name}-in")
            await asyncio.sleep(0.01)
            log.append(f"{name}-out")

    async def go():
        await asyncio.gather(request("a"), request("b"), request("c"))

    asyncio.run(go())
    assert log == ["a-in", "a-out", "b-in", "b-out", "c-in", "c-out"]


def test_delete():
    store = SessionStore(4, ttl_s=60)
    commit(store, "a")
    freed = asyncio.run(store.delete("a", 1.0))
    assert freed > 0 and "a" not in store
    with pytest.raises(NotFound):
        asyncio.run(store.delete("a", 1.0))


# --------------------------------------------------------------------------- bounds


def test_frame_cap_holds_whatever_the_timestamps():
    """1500 frames 0.5 ms apart: the time bound alone would keep all of them."""
    policy = HistoryPolicy(num_frames=3, spacing_s=0.5, tolerance_s=0.15, max_frames=48)
    h = History()
    for i in range(1500):
        t = i * 0.0005
        h = h.with_frame(h.admit(frame_at(t), False, policy), cached(t), policy)
    assert len(h.entries) == 48 and h.nbytes == 48 * cached(0.0).nbytes
    times = np.array([e.timestamp for e in h.entries])
    assert times[-1] == pytest.approx(1499 * 0.0005) and times[0] == 0.0  # newest and oldest kept
    gaps = np.diff(times)
    assert gaps.max() < 4 * gaps.mean()  # spread over the span, not bunched at one end
    assert sum(h.dropped) == 1500 - 48
    adm = h.admit(frame_at(1.0), False, policy)  # wants t=0.5: between kept frames where some were dropped
    assert adm.thinned == [True, False]  # t=0.0 is kept exactly, so slot 2 is not thinned


def test_cap_does_not_change_a_24hz_history():
    rng = np.random.default_rng(3)
    times = np.cumsum(rng.uniform(1 / 24 - 0.01, 1 / 24 + 0.01, 200)).tolist()
    bounded = HistoryPolicy(num_frames=3, spacing_s=0.5, tolerance_s=0.15, max_frames=48)
    unbounded = HistoryPolicy(num_frames=3, spacing_s=0.5, tolerance_s=0.15, max_frames=10**6)
    a = b = History()
    for t in times:
        adm_a, adm_b = a.admit(frame_at(t), False, bounded), b.admit(frame_at(t), False, unbounded)
        assert [c and c.timestamp for c in adm_a.history] == [c and c.timestamp for c in adm_b.history]
        assert not any(adm_a.thinned)
        a, b = a.with_frame(adm_a, cached(t), bounded), b.with_frame(adm_b, cached(t), unbounded)
    assert len(a.entries) == len(b.entries) < 48


def test_replay_window_is_bounded_and_cleared_by_a_reset():
    policy = HistoryPolicy(num_frames=3, spacing_s=0.5, tolerance_s=0.15, replay_window=2)
    h = History()
    for i, t in enumerate([0.0, 0.5, 1.0]):
        h = h.with_frame(h.admit(frame_at(t), False, policy), cached(t), policy)
        h = h.with_replay(Replay(t, f"d{i}", f"result {i}"), policy)
    assert h.replay_of(0.0, lambda: "d0") is None  # fell out of the window
    assert h.replay_of(1.0, lambda: "d2").result == "result 2"
    assert h.replay_of(1.0, lambda: "other") is None  # same time, other content: not a replay
    h = h.with_frame(h.admit(frame_at(5.0), True, policy), cached(5.0), policy)
    assert h.replays == ()


def test_budget_evicts_the_least_recently_used_idle_session():
    clock, evicted = Clock(), []
    frame_bytes = cached(0.0).nbytes
    store = SessionStore(10, ttl_s=600, max_cached_bytes=3 * frame_bytes, clock=clock, on_evict=evicted.append)
    for sid in ("a", "b", "c"):
        commit(store, sid)
        clock.now += 1
    commit(store, "a", 0.5)  # a is now the most recently used; b the least
    assert "b" not in store and evicted == ["budget"]
    assert store.cached_bytes == 3 * frame_bytes == store.max_cached_bytes  # a: 2 frames, c: 1

    async def next_frame_of_b():
        async with store.acquire(["b"], 1.0) as sessions:
            return sessions["b"].history.admit(frame_at(9.0), False, POLICY).reset_reason

    assert asyncio.run(next_frame_of_b()) == "evicted"


def test_budget_held_by_busy_sessions_refuses_and_changes_nothing():
    frame_bytes = cached(0.0).nbytes
    store = SessionStore(10, ttl_s=600, max_cached_bytes=2 * frame_bytes)
    commit(store, "a")

    async def go():
        async with store.acquire(["a", "b"], 1.0) as sessions:
            before = {sid: sessions[sid].history for sid in sessions}
            updates = {}
            for sid, t in (("a", 0.5), ("b", 0.0)):
                h = sessions[sid].history
                updates[sid] = h.with_frame(h.admit(frame_at(t), False, POLICY), cached(t), POLICY)
            with pytest.raises(Unavailable) as info:
                store.commit(sessions, updates)  # 3 frames > the budget of 2, and both sessions are in use
            assert (info.value.code, info.value.status) == ("memory_budget", 503)
            assert "Retry-After" in info.value.headers
            assert all(sessions[sid].history is before[sid] for sid in sessions)
            assert store.cached_bytes == frame_bytes

    asyncio.run(go())
    assert "b" not in store and len(store.get("a").history.entries) == 1
