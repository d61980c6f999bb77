"""Streaming equals offline: frames sent one at a time give the PyTorch model's answer on the same k + 1 frames.

Both temporal modes; a 2 Hz stream (keyframes) and a jittered 12 Hz stream whose
history must be picked by time. The websocket variant runs against a real server
in ``test_server.py``.
"""

from __future__ import annotations

import random

import msgpack
import numpy as np
import pytest

from tests.service.conftest import assert_matches_offline, frame_json, frame_msgpack


@pytest.mark.parametrize("io_binding", [False, True], ids=["host", "device-history"])
def test_http_stream_equals_offline(any_model, references, client_factory, io_binding):
    # io_binding: the graphs run through IO binding and the sessions' history stays in OrtValues
    client = client_factory(any_model.model_dir, io_binding=io_binding)
    for name, ref in references.items():
        for i, f in enumerate(ref.frames):
            body = {"frames": [frame_json(f, any_model.cameras, session_id=f"http-{name}")], "all_modes": True}
            r = client.post("/v1/plan", json=body)
            assert r.status_code == 200, r.text
            result = r.json()["results"][0]
            assert result["history"]["reset"] == (i == 0)
            if i in ref.compare:
                assert_matches_offline(result, ref, i)


def test_msgpack_raw_pixels_and_one_batched_request(warp_model, warp_references, client_factory):
    """A whole session in one msgpack request (frames shuffled, raw pixels) equals the stream."""
    client = client_factory(warp_model.model_dir)
    ref = warp_references["2hz"]
    order = list(range(len(ref.frames)))
    random.Random(0).shuffle(order)
    body = {"frames": [frame_msgpack(ref.frames[i], warp_model.cameras, session_id="mp", raw=True) for i in order]}
    r = client.post(
        "/v1/plan",
        content=msgpack.packb(body, use_bin_type=True),
        headers={"Content-Type": "application/msgpack", "Accept": "application/msgpack"},
    )
    assert r.status_code == 200, r.content[:300]
    assert r.headers["content-type"] == "application/msgpack"
    results = msgpack.unpackb(r.content, raw=False)["results"]
    assert [res["timestamp"] for res in results] == [ref.frames[i].timestamp for i in order]  # request order
    for res, i in zip(results, order):
        assert_matches_offline(res, ref, i)
    info = client.get("/v1/sessions/mp").json()
    assert info["history_length"] == 3 and info["last_timestamp"] == 1.5


def test_frames_of_one_session_apply_in_timestamp_order(warp_model, warp_references, client_factory):
    client = client_factory(warp_model.model_dir)
    ref = warp_references["2hz"]
    frames = [frame_json(f, warp_model.cameras, session_id="tsorder") for f in ref.frames]
    r = client.post("/v1/plan", json={"frames": frames[::-1]})
    assert r.status_code == 200, r.text
    for res, i in zip(r.json()["results"], reversed(range(len(frames)))):
        np.testing.assert_allclose(res["final_waypoints"], ref.offline[i][1][ref.frames[i].command], atol=1e-4)
