"""The SDK against a real ``resworld serve`` (tiny random-init export), plus its retry logic.

The retry tests use an httpx MockTransport: the only fake here, to reach a sequence of
503 replies with chosen Retry-After headers that a real server cannot be driven into
on cue.
"""

from __future__ import annotations

import asyncio
import io
import subprocess
import sys
from email.utils import format_datetime
from datetime import datetime, timedelta, timezone

import httpx
import numpy as np
import pytest
from PIL import Image

from clients.sdk import (
    APIError,
    AsyncResWorldClient,
    DeletedSession,
    FrameResult,
    HealthStatus,
    ModelInfo,
    PlanFrame,
    PlanResponse,
    ReadyStatus,
    ResWorldClient,
    RetryPolicy,
    SessionInfo,
    StreamFrame,
    camera_input,
    frame_from_world,
    parse_retry_after,
    to_plan_frame,
    to_stream_frame,
)
from tests.clients.conftest import API_KEY, ROOT


@pytest.fixture
def client(server):
    with ResWorldClient(server.url, api_key=API_KEY) as c:
        yield c


def _waypoints(result: FrameResult) -> np.ndarray:
    return np.asarray(result.final_waypoints)


# --------------------------------------------------------------------------- every endpoint


def test_every_endpoint_returns_typed_results(client, world_frames, model_info):
    assert isinstance(client.healthz(), HealthStatus)
    ready = client.readyz()
    assert isinstance(ready, ReadyStatus) and ready.ready and ready.status == "ready"
    info = client.model()
    assert isinstance(info, ModelInfo) and info.hash == model_info.hash
    assert info.cameras == list(world_frames[0].camera_names)
    assert (info.image_height, info.image_width) == world_frames[0].images.shape[1:3]

    results = [client.plan(frame_from_world(f, "sdk-sync")) for f in world_frames[:3]]
    for f, r in zip(world_frames, results):
        assert isinstance(r, FrameResult)
        assert r.session_id == "sdk-sync" and r.timestamp == pytest.approx(f.timestamp)
        assert _waypoints(r).shape == (6, 2) and np.all(np.isfinite(_waypoints(r)))
        assert r.model.hash == info.hash
    assert results[0].history.reset and results[0].history.reset_reason == "session_start"
    assert not results[2].history.reset and results[2].history.history_length == 3

    session = client.get_session("sdk-sync", digest=True)
    assert isinstance(session, SessionInfo)
    assert session.history_length == 3 and session.frames_seen == 3
    assert session.last_timestamp == pytest.approx(world_frames[2].timestamp) and session.digest

    batch = client.plan_batch([frame_from_world(world_frames[0], "sdk-batch-a"), frame_from_world(world_frames[0], "sdk-batch-b")], all_modes=True)
    assert isinstance(batch, PlanResponse)
    assert [r.session_id for r in batch.results] == ["sdk-batch-a", "sdk-batch-b"]
    assert set(batch.results[0].modes) == {"right", "left", "straight"}
    np.testing.assert_allclose(_waypoints(batch.results[0]), _waypoints(batch.results[1]), atol=1e-6)

    text = client.metrics()
    assert "resworld_frames_total" in text and "resworld_request_latency_seconds" in text

    deleted = client.delete_session("sdk-sync")
    assert isinstance(deleted, DeletedSession) and deleted.deleted and deleted.freed_bytes > 0
    with pytest.raises(APIError) as err:
        client.get_session("sdk-sync")
    assert err.value.status == 404 and err.value.code == "session_not_found"
    for sid in ("sdk-batch-a", "sdk-batch-b"):
        client.delete_session(sid)


def test_api_key_is_sent_and_needed(server, world_frames):
    with ResWorldClient(server.url) as anonymous:
        assert anonymous.healthz().status == "ok"  # health needs no key
        with pytest.raises(APIError) as err:
            anonymous.model()
    assert err.value.status == 401 and err.value.code == "unauthorized" and err.value.request_id
    with ResWorldClient(server.url, api_key="wrong") as wrong, wrong.stream("sdk-noauth") as stream:
        with pytest.raises(APIError) as err:
            stream.send(frame_from_world(world_frames[0]))  # the refusal arrives before any frame is read
    assert err.value.status is None and err.value.code == "unauthorized"


@pytest.mark.parametrize(("encoding", "image_format"), [("json", "png"), ("msgpack", "raw"), ("msgpack", "png")])
def test_encodings_give_the_same_plan(client, server, world_frames, encoding, image_format):
    reference = client.plan(frame_from_world(world_frames[0], f"sdk-ref-{encoding}-{image_format}", image_format="png"))
    with ResWorldClient(server.url, api_key=API_KEY, encoding=encoding) as other:
        result = other.plan(frame_from_world(world_frames[0], f"sdk-enc-{encoding}-{image_format}", image_format=image_format))
        other.delete_session(result.session_id)
    client.delete_session(reference.session_id)
    np.testing.assert_allclose(_waypoints(result), _waypoints(reference), atol=1e-6)  # PNG and raw are lossless


def test_bad_frame_raises_api_error_naming_the_field(client, world_frames):
    frame = frame_from_world(world_frames[0], "sdk-bad")
    small = camera_input(np.zeros((8, 8, 3), np.uint8), np.eye(3), np.eye(4))
    bad = frame.model_copy(update={"cameras": {**frame.cameras, "CAM_FRONT": small}})
    with pytest.raises(APIError) as err:
        client.plan(bad)
    assert err.value.status == 422 and err.value.code == "wrong_image_size"
    assert err.value.field == "frames[0].cameras.CAM_FRONT.image"
    with pytest.raises(APIError) as err:  # the rejected frame created no session
        client.get_session("sdk-bad")
    assert err.value.status == 404


# --------------------------------------------------------------------------- websocket


def test_sync_stream_matches_http(client, world_frames):
    http = [client.plan(frame_from_world(f, "sdk-http-twin")) for f in world_frames[:4]]
    with client.stream("sdk-ws") as stream:
        streamed = [stream.send(frame_from_world(f)) for f in world_frames[:4]]
        again = stream.send(frame_from_world(world_frames[3]))  # a re-send (lost reply): the same answer
        assert again.replay and again.final_waypoints == streamed[3].final_waypoints
        changed = frame_from_world(world_frames[1])
        changed = changed.model_copy(update={"command": "left" if changed.command != "left" else "right"})
        with pytest.raises(APIError) as err:  # a refused message is an error reply; the stream goes on
            stream.send(changed)
        assert err.value.status is None and err.value.code in ("out_of_order", "duplicate_timestamp")
        extra = stream.send(frame_from_world(world_frames[4]))
    for a, b in zip(http, streamed):
        assert b.session_id == "sdk-ws"
        np.testing.assert_allclose(_waypoints(a), _waypoints(b), atol=1e-6)
        assert [s.timestamp for s in a.history.frames] == [s.timestamp for s in b.history.frames]
    assert extra.timestamp == pytest.approx(world_frames[4].timestamp)
    assert client.get_session("sdk-ws").frames_seen == 5
    client.delete_session("sdk-ws")
    client.delete_session("sdk-http-twin")


def test_sync_stream_pipelines_in_order(server, world_frames):
    with ResWorldClient(server.url, api_key=API_KEY, encoding="msgpack") as client:
        with client.stream("sdk-pipe") as stream:
            for f in world_frames[:3]:
                stream.submit(frame_from_world(f))
            assert stream.pending == 3
            replies = [stream.receive() for _ in range(3)]
        assert [r.timestamp for r in replies] == pytest.approx([f.timestamp for f in world_frames[:3]])
        client.delete_session("sdk-pipe")


def test_async_client_and_stream(server, world_frames):
    async def main():
        async with AsyncResWorldClient(server.url, api_key=API_KEY, encoding="msgpack") as client:
            assert (await client.healthz()).status == "ok"
            assert (await client.wait_ready()).ready
            info = await client.model()
            first = await client.plan(frame_from_world(world_frames[0], "sdk-async"), all_modes=True)
            batch = await client.plan_batch([frame_from_world(world_frames[1], "sdk-async")])
            async with client.stream("sdk-async-ws") as stream:
                streamed = [await stream.send(frame_from_world(f)) for f in world_frames[:2]]
            session = await client.get_session("sdk-async")
            metrics = await client.metrics()
            deleted = [await client.delete_session(s) for s in ("sdk-async", "sdk-async-ws")]
            return info, first, batch, streamed, session, metrics, deleted

    info, first, batch, streamed, session, metrics, deleted = asyncio.run(main())
    assert isinstance(info, ModelInfo) and first.modes is not None
    assert batch.results[0].history.history_length == 2 and session.history_length == 2
    np.testing.assert_allclose(_waypoints(streamed[0]), _waypoints(first), atol=1e-6)
    np.testing.assert_allclose(_waypoints(streamed[1]), _waypoints(batch.results[0]), atol=1e-6)
    assert "resworld_active_sessions" in metrics and all(d.deleted for d in deleted)


# --------------------------------------------------------------------------- retry (MockTransport)


def _replies(*specs: tuple[int, dict[str, str]]):
    """A MockTransport handler answering /healthz with the given (status, headers) in turn, then 200."""
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request)
        i = len(calls) - 1
        if i < len(specs):
            status, headers = specs[i]
            body = {"error": {"code": "queue_full", "message": "the engine queue is full", "field": None}}
            return httpx.Response(status, json=body, headers=headers)
        return httpx.Response(200, json={"status": "ok"})

    return handler, calls


def test_retry_honours_retry_after():
    handler, calls = _replies((503, {"Retry-After": "2"}), (503, {"Retry-After": "1"}))
    sleeps: list[float] = []
    with ResWorldClient("http://127.0.0.1:1", transport=httpx.MockTransport(handler), sleep=sleeps.append) as client:
        assert client.healthz().status == "ok"
    assert sleeps == [2.0, 1.0] and len(calls) == 3


@pytest.mark.parametrize("closed", [httpx.RemoteProtocolError, httpx.ReadError, httpx.WriteError])
def test_a_connection_closed_before_any_reply_is_sent_once_more_except_a_delete(closed):
    """A kept-alive connection closed as the request went out (a router's graceful reload), cleanly or with a
    reset: GET and POST are sent again once, with no wait; a second close, or a DELETE's first, reaches the caller."""
    calls: list[str] = []
    closes = {"n": 1}

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request.method)
        if closes["n"] > 0:
            closes["n"] -= 1
            raise closed("Server disconnected without sending a response.", request=request)
        return httpx.Response(200, json={"status": "ok"})

    sleeps: list[float] = []
    with ResWorldClient("http://127.0.0.1:1", transport=httpx.MockTransport(handler), sleep=sleeps.append) as client:
        assert client.healthz().status == "ok" and calls == ["GET", "GET"] and sleeps == []
        closes["n"], calls[:] = 2, []
        with pytest.raises(closed):
            client.healthz()
        assert calls == ["GET", "GET"]
        closes["n"], calls[:] = 1, []
        with pytest.raises(closed):
            client.request("DELETE", "/v1/sessions/s")
        assert calls == ["DELETE"]


def test_retry_is_bounded():
    handler, calls = _replies(*[(503, {"Retry-After": "100"})] * 10)
    sleeps: list[float] = []
    policy = RetryPolicy(max_retries=2, max_wait_s=5.0, max_total_wait_s=60.0)
    with ResWorldClient("http://127.0.0.1:1", retry=policy, transport=httpx.MockTransport(handler), sleep=sleeps.append) as client:
        with pytest.raises(APIError) as err:
            client.healthz()
    assert err.value.status == 503 and err.value.code == "queue_full" and err.value.retry_after_s == 100.0
    assert sleeps == [5.0, 5.0] and len(calls) == 3  # capped waits, max_retries + 1 attempts


def test_retry_total_wait_is_bounded_and_backoff_without_header():
    handler, calls = _replies(*[(503, {})] * 10)
    sleeps: list[float] = []
    policy = RetryPolicy(max_retries=10, backoff_s=0.5, max_total_wait_s=3.6)
    with ResWorldClient("http://127.0.0.1:1", retry=policy, transport=httpx.MockTransport(handler), sleep=sleeps.append) as client:
        with pytest.raises(APIError):
            client.healthz()
    assert sleeps == [0.5, 1.0, 2.0] and len(calls) == 4  # the next wait (4 s) would pass the 3.6 s total


def test_no_retry_on_client_errors_or_when_disabled():
    handler, calls = _replies((422, {}))
    with ResWorldClient("http://127.0.0.1:1", transport=httpx.MockTransport(handler), sleep=lambda s: None) as client:
        with pytest.raises(APIError) as err:
            client.healthz()
    assert err.value.status == 422 and len(calls) == 1
    handler, calls = _replies((503, {"Retry-After": "1"}))
    with ResWorldClient("http://127.0.0.1:1", retry=RetryPolicy(max_retries=0), transport=httpx.MockTransport(handler)) as client:
        with pytest.raises(APIError):
            client.healthz()
    assert len(calls) == 1


def test_async_retry_honours_retry_after():
    handler, calls = _replies((503, {"Retry-After": "3"}))
    sleeps: list[float] = []

    async def fake_sleep(s: float) -> None:
        sleeps.append(s)

    async def main():
        async with AsyncResWorldClient("http://127.0.0.1:1", transport=httpx.MockTransport(handler), sleep=fake_sleep) as client:
            return await client.healthz()

    assert asyncio.run(main()).status == "ok"
    assert sleeps == [3.0] and len(calls) == 2


def test_readyz_503_is_a_result_not_a_retry():
    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(503, json={"ready": False, "status": "warming_up", "detail": None}, headers={"Retry-After": "1"})

    with ResWorldClient("http://127.0.0.1:1", transport=httpx.MockTransport(handler), sleep=lambda s: pytest.fail("slept")) as client:
        status = client.readyz()
    assert not status.ready and status.status == "warming_up"


def test_parse_retry_after():
    assert parse_retry_after("7") == 7.0 and parse_retry_after(None) is None and parse_retry_after("soon") is None
    now = datetime(2025, 1, 1, tzinfo=timezone.utc)
    date = format_datetime(now + timedelta(seconds=30), usegmt=True)
    assert parse_retry_after(date, now=now.timestamp()) == pytest.approx(30.0)


# --------------------------------------------------------------------------- frames


def test_camera_input_from_arrays_bytes_and_files(tmp_path):
    image = np.random.default_rng(0).integers(0, 256, (4, 6, 3), dtype=np.uint8)
    raw = camera_input(image, np.eye(3), np.eye(4), image_format="raw")
    assert raw.pixels is not None and raw.pixels.shape == [4, 6, 3] and raw.pixels.data == image.tobytes()
    png = camera_input(image, np.eye(3), np.eye(4), image_format="png")
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(png.image))), image)
    jpeg = camera_input(image, np.eye(3), np.eye(4), post_rot=np.diag([0.5, 0.5, 1.0]), post_tran=[0, -3, 0])
    assert jpeg.image[:3] == b"\xff\xd8\xff" and jpeg.post_tran == [0.0, -3.0, 0.0]

    path = tmp_path / "cam.png"
    path.write_bytes(png.image)
    assert camera_input(path, np.eye(3), np.eye(4)).image == png.image  # JPEG/PNG files travel as they are
    bmp = tmp_path / "cam.bmp"
    Image.fromarray(image).save(bmp)
    from_bmp = camera_input(bmp, np.eye(3), np.eye(4), image_format="png")
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(from_bmp.image))), image)

    with pytest.raises(ValueError):
        camera_input(image.astype(np.float32), np.eye(3), np.eye(4))
    with pytest.raises(ValueError):
        camera_input(image, np.eye(4), np.eye(4))
    with pytest.raises(ValueError):
        camera_input(b"GIF89a", np.eye(3), np.eye(4))


def test_frame_from_world(world_frames):
    f = world_frames[3]
    plan = frame_from_world(f, "s-1", image_format="png")
    assert isinstance(plan, PlanFrame) and plan.session_id == "s-1"
    assert plan.command == f.command and plan.timestamp == f.timestamp
    assert list(plan.cameras) == list(f.camera_names)
    cam = plan.cameras["CAM_FRONT"]
    i = f.camera_names.index("CAM_FRONT")
    np.testing.assert_allclose(cam.intrinsics, f.intrinsics[i])
    np.testing.assert_allclose(cam.cam_to_ego, f.cam_to_ego[i])
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(cam.image))), f.images[i])
    np.testing.assert_allclose(plan.ego_status, f.ego_status)
    stream = frame_from_world(f)
    assert isinstance(stream, StreamFrame) and stream.session_id is None
    assert to_plan_frame(stream, "s-2").session_id == "s-2"
    assert to_stream_frame(plan, all_modes=True).all_modes


def test_clients_package_imports_neither_torch_nor_the_world():
    code = (
        "import sys, clients; clients.ResWorldClient; clients.frame_from_world; "
        "assert 'torch' not in sys.modules, 'torch'; assert 'resworld_data.world' not in sys.modules, 'world'; "
        "import clients.loadtest, clients.replay; assert 'torch' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)
