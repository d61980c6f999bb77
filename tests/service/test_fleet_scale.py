"""``resworld fleet scale``: a running fleet grows 2 -> 3 and shrinks 3 -> 2 while sessions stream through it.

Everything is real: the fleet is the ``resworld fleet`` command (redis-server, replicas,
nginx), the scaling is the ``resworld fleet scale`` command, and the plans are compared
with an undisturbed single server (an in-process app) fed the same frames in the same order.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from clients import ResWorldClient
from resworld_fleet.process import ROOT, free_port
from tests.service.conftest import drive, fleet_process, frame_json

SESSIONS = [f"scale-{i}" for i in range(4)]
PROBES = [f"probe-{i}" for i in range(64)]  # session ids only looked up: where the ring puts them
CYCLE = 24  # frames of the drive; a session that reaches the end starts it over (a pose jump: its history resets)


def _read_state(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _scale(n: int, state_file: Path, timeout_s: float = 240) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "resworld_cli", "fleet", "scale", str(n), "--state-file", str(state_file), "--timeout-s", "200"]
    return subprocess.run(cmd, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True, timeout=timeout_s)


def _owners(router: str) -> dict[str, str]:
    with httpx.Client(base_url=router, timeout=30) as client:
        return {sid: client.get(f"/v1/sessions/{sid}").headers["x-replica-id"] for sid in PROBES}


class Streams:
    """The sessions, each in a thread, sending its frames one after another until ``stop``; every reply kept."""

    def __init__(self, router: str, frames: list[dict]):
        self.router, self.frames = router, frames
        self.phase = "before"
        self.stop = threading.Event()
        self.sent: dict[str, list[dict]] = {sid: [] for sid in SESSIONS}
        self.replies: dict[str, list[tuple[str, int, str, dict | None]]] = {sid: [] for sid in SESSIONS}  # phase, status, replica, result
        self.failures: list[str] = []
        self.threads = [threading.Thread(target=self._run, args=(sid,), daemon=True) for sid in SESSIONS]

    def frame(self, k: int) -> dict:
        f = self.frames[k % CYCLE]
        return dict(f, timestamp=f["timestamp"] + 0.5 * CYCLE * (k // CYCLE))

    def _run(self, sid: str) -> None:
        # the SDK's client: it sends a request once more when a kept-alive connection closes as the request goes
        # out (a graceful reload closes idle connections; clients.sdk.client.RESENT_ON_CLOSE), and nothing else
        with ResWorldClient(self.router, timeout_s=60) as client:
            k = 0
            while not self.stop.is_set():
                frame = dict(self.frame(k), session_id=sid)
                phase = self.phase
                try:
                    r = client.request("POST", "/v1/plan", json={"frames": [frame]}, headers={"X-Session-Id": sid},
                                       ok=tuple(range(400, 600)))  # every status to the test: a 503 is not retried here
                except httpx.HTTPError as exc:  # a refused or cut connection: exactly what scaling must not cause
                    self.failures.append(f"{sid} frame {k} ({phase}): {exc!r}")
                    return
                result = r.json()["results"][0] if r.status_code == 200 else None
                self.replies[sid].append((phase, r.status_code, r.headers.get("x-replica-id", "?"), result))
                self.sent[sid].append(frame)
                if r.status_code != 200:
                    self.failures.append(f"{sid} frame {k} ({phase}): {r.status_code} {r.text[:300]}")
                    return
                k += 1

    def wait_for_frames(self, phase: str, n: int, proc: subprocess.Popen, timeout_s: float = 120) -> None:
        """Until every session has ``n`` replies sent in ``phase`` (the fleet and the threads are external to this wait)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.failures:
                pytest.fail("\n".join(self.failures))
            if all(sum(p == phase for p, *_ in self.replies[sid]) >= n for sid in SESSIONS):
                return
            if proc.poll() is not None:
                pytest.fail(f"resworld fleet exited with {proc.returncode}: {proc.stdout.read()}")
            time.sleep(0.05)
        pytest.fail(f"sessions did not reach {n} frames in phase {phase!r}")


def _owner_in(streams: Streams, sid: str, phase: str) -> str:
    owners = {replica for p, _, replica, _ in streams.replies[sid] if p == phase}
    assert len(owners) == 1, f"{sid} served by {owners} while the ring stood still ({phase})"
    return owners.pop()


def test_scale_out_and_in_while_sessions_stream(tmp_path, programs, warp_model, client_factory):
    state_file = tmp_path / "fleet.json"
    port = free_port()
    proc = fleet_process(warp_model.model_dir, state_file, port)
    frames = [frame_json(f, warp_model.cameras) for f in drive(warp_model.cfg, [0.5 * i for i in range(CYCLE)], seed=5)]
    streams = None
    try:
        deadline = time.monotonic() + 180
        while (state := _read_state(state_file)) is None:
            assert proc.poll() is None, proc.stdout.read()
            assert time.monotonic() < deadline, "no state file"
            time.sleep(0.1)
        router = state["router"]["url"]
        assert state["target"] == 2 and state["control"] == str(state_file) + ".control"
        ports_before = {r["id"]: r["url"] for r in state["replicas"]}
        ring2 = _owners(router)

        streams = Streams(router, frames)
        for t in streams.threads:
            t.start()
        streams.wait_for_frames("before", 3, proc)

        streams.phase = "out"
        out = _scale(3, state_file)
        assert out.returncode == 0, out.stderr
        state = _read_state(state_file)
        assert [r["id"] for r in state["replicas"]] == ["replica-0", "replica-1", "replica-2"], state
        assert state["target"] == 3 and state["scale"]["settled"] and not state["starting"] + state["retiring"]
        assert {r["id"]: r["url"] for r in state["replicas"][:2]} == ports_before  # the old replicas were left alone
        ring3 = _owners(router)
        streams.phase = "three"
        streams.wait_for_frames("three", 3, proc)

        streams.phase = "in"
        back = _scale(2, state_file)
        assert back.returncode == 0, back.stderr
        state = _read_state(state_file)
        assert [r["id"] for r in state["replicas"]] == ["replica-0", "replica-1"] and state["target"] == 2, state
        ring2_again = _owners(router)
        streams.phase = "two"
        streams.wait_for_frames("two", 3, proc)
        streams.stop.set()
        for t in streams.threads:
            t.join(60)

        proc.send_signal(signal.SIGTERM)
        log, _ = proc.communicate(timeout=60)
    finally:
        if streams is not None:
            streams.stop.set()
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, log
    assert not streams.failures, "\n".join(streams.failures)
    assert "scale: replica-2 leaves the ring" in log and "scale: replica-2 (pid" in log, log

    # the ring: only sessions that moved to the new replica changed hands, and they all came back
    moved = {sid for sid in PROBES if ring3[sid] != ring2[sid]}
    assert moved, "no probe session moved to the new replica (64 ids)"
    assert all(ring3[sid] == "replica-2" for sid in moved)
    assert ring2_again == ring2
    # the streaming sessions: one replica per stable ring, the same one where the ring did not move them
    for sid in SESSIONS:
        before, three, two = (_owner_in(streams, sid, phase) for phase in ("before", "three", "two"))
        assert three in (before, "replica-2") and two == before, (sid, before, three, two)

    # every reply 200, and each plan the one an undisturbed single server gives for the same frames
    reference = client_factory(warp_model.model_dir)
    total = 0
    for sid in SESSIONS:
        replies = streams.replies[sid]
        assert all(status == 200 for _, status, _, _ in replies)
        for frame, (phase, _, _, result) in zip(streams.sent[sid], replies, strict=True):
            r = reference.post("/v1/plan", json={"frames": [frame]})
            assert r.status_code == 200, r.text
            want = r.json()["results"][0]
            for key in ("final_waypoints", "prior_waypoints"):
                np.testing.assert_allclose(result[key], want[key], atol=1e-4, rtol=0, err_msg=f"{sid} t={frame['timestamp']} ({phase})")
            total += 1
    assert total >= 4 * 12


def test_scale_names_what_is_wrong(tmp_path):
    def scale(*args: str) -> subprocess.CompletedProcess:
        cmd = [sys.executable, "-m", "resworld_cli", "fleet", "scale", *args]
        return subprocess.run(cmd, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True, timeout=60)

    state_file = tmp_path / "fleet.json"
    r = scale("0", "--state-file", str(state_file))
    assert r.returncode == 2 and "replicas must be >= 1, got 0" in r.stderr, r.stderr
    r = scale("3", "--state-file", str(state_file))
    assert r.returncode == 2 and f"no running fleet at {state_file}: the file does not exist" in r.stderr, r.stderr
    state_file.write_text("{not json")
    r = scale("3", "--state-file", str(state_file))
    assert r.returncode == 2 and "not a fleet state file" in r.stderr, r.stderr
    # a state file left by a fleet that is gone: its supervisor pid is a process that has exited
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True)
    state_file.write_text(json.dumps({"supervisor": {"pid": int(gone.stdout)}, "control": str(state_file) + ".control", "replicas": []}))
    r = scale("3", "--state-file", str(state_file))
    assert r.returncode == 2 and f"its supervisor (pid {int(gone.stdout)}) is not running" in r.stderr, r.stderr
    assert not Path(str(state_file) + ".control").exists()
