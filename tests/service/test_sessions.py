"""History selection by time, resets, ordering, memory bound, store TTL/cap/locks (no model)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from resworld.geometry import can_bus_row
from service.engine import CachedFrame, FrameInput
from service.errors import Conflict, NotFound, Unavailable
from service.sessions import History, HistoryPolicy, SessionStore, check_order, select_history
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
        h.check_order(0.5, False, "frames[0].timestamp")
    assert (info.value.code, info.value.status, info.value.field) == ("duplicate_timestamp", 409, "frames[0].timestamp")
    with pytest.raises(Conflict) as info:
        h.check_order(0.2, False, "f")
    assert info.value.code == "out_of_order"
    h.check_order(0.2, True, "f")  # a client reset restarts the clock
    check_order(0.6, 0.5, False, "f")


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
            s = sessions[sid]
            adm = s.history.admit(frame_at(t), False, POLICY)
            s.history = s.history.with_frame(adm, cached(t), POLICY)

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
