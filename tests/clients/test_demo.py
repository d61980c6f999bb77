"""``resworld demo``'s streaming loop against a real server, paced by a fake clock (no sleeping)."""

from __future__ import annotations

import argparse
import http.server
import threading

import httpx

from clients import demo
from clients.demo import stream_scenes
from resworld_fleet.process import ServerProcess, free_port


class FakeTime:
    """``sleep`` advances ``clock``: the loop's pacing is observable without waiting."""

    def __init__(self) -> None:
        self.now = 100.0
        self.slept: list[float] = []

    def clock(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.slept.append(seconds)
        self.now += seconds


def test_demo_streams_each_scene_at_its_own_pace_and_restarts_each_pass(tiny_model_dir):
    fake = FakeTime()
    lines: list[str] = []
    with ServerProcess(tiny_model_dir, {"RESWORLD_INTRA_OP_THREADS": "2", "RESWORLD_MAX_BATCH_SIZE": "2"}) as server:
        sent = stream_scenes(server.url, scenes=1, frame_rate_hz=2.0, duration_s=5.0, loops=2, sleep=fake.sleep, clock=fake.clock, log=lines.append)
        info = httpx.get(server.url + "/v1/sessions/demo-0", timeout=30).json()
    per_pass = sent // 2
    assert sent == 2 * per_pass and per_pass >= 10  # 5 s of keyframes, twice
    assert len(fake.slept) == sent - 2 and all(abs(s - 0.5) < 1e-6 for s in fake.slept)  # 2 Hz, each pass's first frame at once
    assert info["frames_seen"] == sent and info["resets"] == 2  # every pass restarts the session's clock
    assert len(lines) == 2 and lines[0].startswith("pass 1, demo-0:")


def test_demo_streams_its_scenes_together(tiny_model_dir):
    """Every session has frames from the start: the scenes' frames interleave by time, not one scene after another."""
    fake = FakeTime()
    lines: list[str] = []
    with ServerProcess(tiny_model_dir, {"RESWORLD_INTRA_OP_THREADS": "2", "RESWORLD_MAX_BATCH_SIZE": "2"}) as server:
        sent = stream_scenes(server.url, scenes=2, frame_rate_hz=2.0, duration_s=3.0, loops=1, sleep=fake.sleep, clock=fake.clock, log=lines.append)
        seen = [httpx.get(f"{server.url}/v1/sessions/demo-{i}", timeout=30).json()["frames_seen"] for i in range(2)]
    assert seen[0] == seen[1] and sum(seen) == sent
    # one wait per time step, shared by both sessions (one after another would wait twice as often)
    assert len(fake.slept) == seen[0] - 1 and all(abs(s - 0.5) < 1e-6 for s in fake.slept)
    assert [line.split(":")[0] for line in lines] == ["pass 1, demo-0", "pass 1, demo-1"]  # both start at once


class _Impostor(http.server.BaseHTTPRequestHandler):
    """Another service on the demo's port: ready, and counting what is sent to it."""

    posts: list[str]  # each test gives its subclass its own list

    def do_GET(self) -> None:  # noqa: N802 (http.server's name)
        self.send_response(200)
        self.send_header("Content-Length", "2")
        self.end_headers()
        self.wfile.write(b"{}")

    def do_POST(self) -> None:  # noqa: N802
        type(self).posts.append(self.path)
        self.send_response(500)
        self.send_header("Content-Length", "0")
        self.end_headers()

    def log_message(self, *args) -> None:
        pass


def test_demo_refuses_a_port_another_server_answers(tiny_model_dir, capsys):
    handler = type("Impostor", (_Impostor,), {"posts": []})
    other = http.server.ThreadingHTTPServer(("127.0.0.1", free_port()), handler)
    threading.Thread(target=other.serve_forever, daemon=True).start()
    port = other.server_address[1]
    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)
    try:
        code = demo.run(parser.parse_args(["--model-dir", str(tiny_model_dir), "--port", str(port), "--loops", "1"]))
    finally:
        other.shutdown()
        other.server_close()
    assert code == 1
    assert f"--port {port}" in capsys.readouterr().err
    assert handler.posts == [], "the demo streamed into a server it did not start"
