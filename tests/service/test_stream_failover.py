"""The SDK's websocket stream under failure: a real fleet (redis-server, two replicas, nginx).

The replica holding a stream and its session is SIGKILLed with frames in flight; the
SDK's ``SessionStream`` opens the stream again through the router (to the live replica)
and re-sends every frame whose reply it had not received. The caller sees one reply
per frame, in order, and every plan equals the offline model, as if nothing happened.
"""

from __future__ import annotations

import json
import os
import signal
import time

import httpx
import pytest

from clients.sdk import ReconnectPolicy, SessionStream, StreamFrame, websocket_url
from tests.service.conftest import assert_matches_offline, frame_json
from tests.service.test_failover import replica_by_id, start_fleet

SESSION = "chaos-sdk"


@pytest.fixture
def fleet(warp_model):
    f = start_fleet(warp_model.model_dir)
    yield f
    f.__exit__(None, None, None)


def frames_in_store(replica_url: str, session_id: str) -> int:
    """How many frames of the session the store holds, as a replica without a hot copy reads it."""
    r = httpx.get(f"{replica_url}/v1/sessions/{session_id}", timeout=30)
    return r.json()["frames_seen"] if r.status_code == 200 else 0


def test_sdk_stream_survives_the_death_of_its_replica(fleet, warp_model, warp_references):
    ref = warp_references["12hz"]
    frames = [StreamFrame.model_validate_json(json.dumps(frame_json(f, warp_model.cameras))) for f in ref.frames]
    waits: list[float] = []  # the reconnect's backoff, recorded instead of slept
    stream = SessionStream.connect(
        websocket_url(fleet.router.url), SESSION, {}, "json", timeout_s=120.0, reconnect=ReconnectPolicy(max_attempts=4), sleep=waits.append
    )
    results = []
    with stream:
        owner = replica_by_id(fleet, stream.replica_id)
        (survivor,) = [r for r in fleet.replicas if r is not owner]
        for frame in frames[:5]:
            results.append(stream.send(frame, all_modes=True))
        # two frames in flight; the owner dies once the first of them is committed (in the store),
        # so at least one frame is sent again after its commit or before it
        stream.submit(frames[5], all_modes=True)
        stream.submit(frames[6], all_modes=True)
        deadline = time.monotonic() + 60
        while frames_in_store(survivor.server.url, SESSION) < 6:
            assert time.monotonic() < deadline, "frame 5 never reached the store"
            time.sleep(0.01)
        os.kill(owner.server.pid, signal.SIGKILL)
        results += [stream.receive(), stream.receive()]
        for frame in frames[7:]:
            results.append(stream.send(frame, all_modes=True))
        assert stream.reconnects == 1 and stream.replica_id == survivor.id
        assert stream.pending == 0

    assert [r.timestamp for r in results] == [f.timestamp for f in ref.frames]  # one reply per frame, in order
    assert all(r.session_id == SESSION for r in results)
    for i in ref.compare:
        assert_matches_offline(results[i].model_dump(mode="json"), ref, i)
    # no history lost: only the session's first frame started afresh
    assert [r.history.reset for r in results] == [True] + [False] * (len(results) - 1)
    # the survivor took the session over from the store, or answered a committed frame as a replay
    taken_over = [i for i, r in enumerate(results) if r.replay or r.history.source == "store"]
    assert taken_over and taken_over[0] >= 5, [(r.replay, r.history.source) for r in results]
    assert all(r.history.source == "memory" and not r.replay for r in results[taken_over[-1] + 1 :])


def test_async_sdk_stream_survives_the_death_of_its_replica(fleet, warp_model, warp_references):
    """The asyncio stream reconnects the same way: one reply per frame, in order, every plan exact."""
    import asyncio

    from clients.sdk import AsyncSessionStream

    ref = warp_references["12hz"]
    frames = [StreamFrame.model_validate_json(json.dumps(frame_json(f, warp_model.cameras))) for f in ref.frames]
    waits: list[float] = []

    async def record_wait(seconds: float) -> None:  # the reconnect's backoff, recorded instead of slept
        waits.append(seconds)

    async def stream_all() -> tuple[list, AsyncSessionStream]:
        stream = AsyncSessionStream(websocket_url(fleet.router.url), "chaos-async", {}, "json", timeout_s=120.0,
                                    reconnect=ReconnectPolicy(max_attempts=4), sleep=record_wait)  # fmt: skip
        results = []
        async with stream:
            owner = replica_by_id(fleet, stream.replica_id)
            (survivor,) = [r for r in fleet.replicas if r is not owner]
            for frame in frames[:5]:
                results.append(await stream.send(frame, all_modes=True))
            await stream.submit(frames[5], all_modes=True)
            await stream.submit(frames[6], all_modes=True)
            deadline = time.monotonic() + 60
            while await asyncio.to_thread(frames_in_store, survivor.server.url, "chaos-async") < 6:
                assert time.monotonic() < deadline, "frame 5 never reached the store"
                await asyncio.sleep(0.01)
            os.kill(owner.server.pid, signal.SIGKILL)
            results += [await stream.receive(), await stream.receive()]
            for frame in frames[7:]:
                results.append(await stream.send(frame, all_modes=True))
            assert stream.reconnects == 1 and stream.replica_id == survivor.id and stream.pending == 0
        return results, stream

    results, _ = asyncio.run(stream_all())
    assert [r.timestamp for r in results] == [f.timestamp for f in ref.frames]
    for i in ref.compare:
        assert_matches_offline(results[i].model_dump(mode="json"), ref, i)
    assert [r.history.reset for r in results] == [True] + [False] * (len(results) - 1)
