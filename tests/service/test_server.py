"""A real ``resworld serve`` on a loopback port: websocket streaming and HTTP, both temporal modes."""

from __future__ import annotations

import json

import httpx
import msgpack
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from resworld_fleet.process import ServerProcess
from tests.service.conftest import SERVER_SETTINGS, assert_matches_offline, frame_json, frame_msgpack


@pytest.fixture(scope="module")
def server(any_model):
    with ServerProcess(any_model.model_dir, {**SERVER_SETTINGS, "RESWORLD_MAX_BATCH_SIZE": "2"}) as srv:
        yield srv


def test_websocket_stream_equals_offline(server, any_model, references):
    """12 Hz over JSON text, 2 Hz over msgpack binary; bad messages in between change nothing."""
    cams = any_model.cameras
    ref = references["12hz"]
    with connect(f"{server.ws_url}/v1/sessions/ws-12hz/stream", max_size=2**26) as ws:
        for i, f in enumerate(ref.frames):
            ws.send(json.dumps(frame_json(f, cams, all_modes=True)))
            result = json.loads(ws.recv(timeout=30))
            assert "error" not in result, result
            if i in ref.compare:
                assert_matches_offline(result, ref, i)
            if i == 3:  # a few bad messages: each gets its error, the stream goes on unchanged
                ws.send("{not json")
                assert json.loads(ws.recv(timeout=30))["error"]["code"] == "bad_json"
                ws.send(json.dumps(frame_json(ref.frames[i], cams, all_modes=True)))  # a re-send: the same reply
                assert json.loads(ws.recv(timeout=30)) == {**result, "replay": True}
                changed = frame_json(ref.frames[i], cams)
                changed["command"] = (changed["command"] + 1) % 3
                ws.send(json.dumps(changed))  # other content at a committed time
                assert json.loads(ws.recv(timeout=30))["error"]["code"] == "duplicate_timestamp"
                ws.send(json.dumps(frame_json(ref.frames[i + 1], cams, session_id="someone-else")))
                assert json.loads(ws.recv(timeout=30))["error"] == {
                    "code": "session_mismatch",
                    "message": "session_id 'someone-else' differs from the stream's 'ws-12hz'",
                    "field": "session_id",
                }
                broken = frame_json(ref.frames[i + 1], cams)
                del broken["cameras"][cams[2]]
                ws.send(json.dumps(broken))
                err = json.loads(ws.recv(timeout=30))["error"]
                assert (err["code"], err["field"]) == ("missing_camera", f"cameras.{cams[2]}")

    ref = references["2hz"]
    with connect(f"{server.ws_url}/v1/sessions/ws-2hz/stream", max_size=2**26) as ws:
        for i, f in enumerate(ref.frames):
            ws.send(msgpack.packb(frame_msgpack(f, cams, all_modes=True), use_bin_type=True))
            reply = ws.recv(timeout=30)
            assert isinstance(reply, bytes)
            assert_matches_offline(msgpack.unpackb(reply, raw=False), ref, i)

    info = httpx.get(f"{server.url}/v1/sessions/ws-12hz").json()
    assert info["last_timestamp"] == references["12hz"].frames[-1].timestamp
    assert info["frames_seen"] == len(references["12hz"].frames)


def test_http_on_the_real_server(server, any_model, references):
    ref = references["2hz"]
    with httpx.Client(base_url=server.url, timeout=30) as client:
        for i, f in enumerate(ref.frames):
            r = client.post("/plan", json={"frames": [frame_json(f, any_model.cameras, session_id="real-http")]}, headers={"X-Request-ID": f"req-{i}"})
            assert r.status_code == 200, r.text
            assert r.headers["x-request-id"] == f"req-{i}"
            assert_matches_offline(r.json()["results"][0], ref, i)
        r = client.post("/v1/plan", content=b"{", headers={"Content-Type": "application/json"})
        assert (r.status_code, r.json()["error"]["code"]) == (400, "bad_json")
        metrics = client.get("/metrics").text
        assert f'resworld_requests_total{{endpoint="plan_alias",status="200"}} {float(len(ref.frames))}' in metrics
        assert 'resworld_failures_total{reason="bad_json"}' in metrics
        assert client.get("/v1/model").json()["temporal_mode"] == any_model.mode


def test_websocket_bad_session_id_closes(server):
    with connect(f"{server.ws_url}/v1/sessions/bad%20id/stream") as ws:
        assert json.loads(ws.recv(timeout=10))["error"]["code"] == "bad_session_id"
        with pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=10)
        assert info.value.rcvd.code == 1008
