"""``resworld demo``'s streaming loop against a real server, paced by a fake clock (no sleeping)."""

from __future__ import annotations

import httpx

from clients.demo import stream_scenes
from resworld_fleet.process import ServerProcess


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
        sent = stream_scenes(server.url, scenes=1, rate="2hz", duration_s=5.0, loops=2, sleep=fake.sleep, clock=fake.clock, log=lines.append)
        info = httpx.get(server.url + "/v1/sessions/demo-0", timeout=30).json()
    per_pass = sent // 2
    assert sent == 2 * per_pass and per_pass >= 10  # 5 s of keyframes, twice
    assert len(fake.slept) == sent - 2 and all(abs(s - 0.5) < 1e-6 for s in fake.slept)  # 2 Hz, each pass's first frame at once
    assert info["frames_seen"] == sent and info["resets"] == 2  # every pass restarts the session's clock
    assert len(lines) == 2 and lines[0].startswith("pass 1, demo-0:")
