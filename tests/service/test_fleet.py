"""``resworld fleet`` end to end: redis-server, two real replicas and nginx, as a user runs it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import httpx
import pytest
from websockets.sync.client import connect

from resworld_fleet import supervisor as fleet_module
from resworld_fleet.supervisor import FleetConfig
from resworld_fleet.process import free_port
from resworld_fleet.router import MissingProgram
from tests.service.conftest import drive, fleet_process, frame_json


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie has exited; only its parent has not collected it yet
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.exists() and stat.read_text().rsplit(")", 1)[1].split()[0] == "Z")


def _children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(p) for p in path.read_text().split()] if path.exists() else []


def _wait_for(predicate, what: str, proc: subprocess.Popen, timeout_s: float = 180.0):
    """Poll ``predicate`` until it returns something truthy; fail with the fleet's output if it exits."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        if proc.poll() is not None:
            pytest.fail(f"resworld fleet exited with {proc.returncode} before {what}: {proc.stdout.read()}")
        time.sleep(0.1)
    pytest.fail(f"no {what} after {timeout_s:g} s")


def _read_state(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def test_fleet_runs_routes_survives_a_replica_and_stops_every_child(tmp_path, programs, warp_model):
    state_file = tmp_path / "fleet.json"
    port = free_port()
    proc = fleet_process(warp_model.model_dir, state_file, port)
    try:
        state = _wait_for(lambda: _read_state(state_file), "state file", proc)
        router = state["router"]["url"]
        assert router == f"http://127.0.0.1:{port}"
        assert [r["id"] for r in state["replicas"]] == ["replica-0", "replica-1"]
        assert state["store"]["url"].startswith("redis://127.0.0.1:")
        pids = [state["router"]["pid"], state["store"]["pid"], *(r["pid"] for r in state["replicas"])]
        assert all(_alive(p) for p in pids), state
        workers = _children(state["router"]["pid"])
        assert workers, "nginx runs its workers"
        for replica in state["replicas"]:
            assert httpx.get(replica["url"] + "/readyz", timeout=5).status_code == 200

        assert httpx.get(router + "/readyz", timeout=5).status_code == 200
        model = httpx.get(router + "/v1/model", timeout=5).json()
        assert model["hash"] == warp_model.manifest.model_hash

        frames = drive(warp_model.cfg, [0.0, 0.5], seed=3)
        with connect(f"ws://127.0.0.1:{port}/v1/sessions/fleet-ws/stream", max_size=2**26) as ws:
            for f in frames:
                ws.send(json.dumps(frame_json(f, warp_model.cameras)))
                reply = json.loads(ws.recv(timeout=60))
                assert "error" not in reply, reply
                assert len(reply["final_waypoints"]) == 6 and reply["timestamp"] == f.timestamp

        # a replica dies: the fleet says so, drops it from the ring and the state, and goes on
        os.kill(state["replicas"][0]["pid"], signal.SIGKILL)
        state = _wait_for(lambda: (s := _read_state(state_file)) and len(s["replicas"]) == 1 and s, "state without the dead replica", proc)
        assert [r["id"] for r in state["replicas"]] == ["replica-1"]
        assert httpx.get(router + "/readyz", timeout=5).status_code == 200
        # the session committed before the death is still found, whichever replica held it (the store has it)
        session = httpx.get(router + "/v1/sessions/fleet-ws", timeout=30)
        assert session.status_code == 200, session.text
        assert session.json()["frames_seen"] == len(frames), session.json()

        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, out
    assert "replica-0 (pid" in out and "exited" in out, out
    left = [p for p in pids + workers if _alive(p)]
    assert not left, f"still running after SIGTERM: {left}\n{out}"
    assert not state_file.exists()


def test_bad_fleet_arguments_name_the_field(tmp_path, warp_model):
    with pytest.raises(ValueError, match="model_dir"):
        FleetConfig(model_dir=tmp_path)
    with pytest.raises(ValueError, match="replicas"):
        FleetConfig(model_dir=warp_model.model_dir, replicas=0)
    with pytest.raises(ValueError, match="store_url"):
        FleetConfig(model_dir=warp_model.model_dir, store_url="http://127.0.0.1:6379")
    with pytest.raises(ValueError, match="RESWORLD_REPLICA_ID"):
        FleetConfig(model_dir=warp_model.model_dir, replica_settings={"RESWORLD_REPLICA_ID": "x"})


def test_fleet_without_nginx_exits_with_the_install_line(tmp_path, warp_model, monkeypatch, capsys):
    # nginx is installed here; a lookup that fails stands in for a machine without it
    def missing(name: str, package: str) -> str:
        raise MissingProgram(f"{name} not found; install it with: apt-get update && apt-get install -y {package}")

    monkeypatch.setattr(fleet_module, "find_program", missing)
    import argparse

    parser = argparse.ArgumentParser()
    fleet_module.add_arguments(parser)
    args = parser.parse_args(["--model-dir", str(warp_model.model_dir), "--port", str(free_port())])
    assert fleet_module.run(args) == 2
    assert "apt-get install -y nginx" in capsys.readouterr().err
