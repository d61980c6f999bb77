"""Fixtures of the client tests: a tiny exported model served by a real ``resworld serve``.

The export is a real ``export.exporter.export_model`` of a seeded random-init tiny
model; the server is a subprocess on a free loopback port, polled on ``/readyz``.
Scenes for the load tester are small synthetic-world scenes rendered once.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
API_KEY = "test-key-123"


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory) -> Path:
    pytest.importorskip("torch")
    from export.exporter import export_model
    from model.config import get_config

    out = tmp_path_factory.mktemp("clients-tiny")
    # TorchScript: ~5 s here against ~35 s for dynamo, same graphs to 1e-6 m; parity is export's test
    export_model(get_config("tiny"), out, seed=0, validate=False, log=None, exporter="torchscript")
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Server:
    url: str
    process: subprocess.Popen
    api_key: str | None = None


def start_server(model_dir: Path, **env_overrides: str) -> Server:
    """``resworld serve`` on a free loopback port; returns once ``/readyz`` is 200."""
    import httpx

    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT), RESWORLD_INTRA_OP_THREADS="2", RESWORLD_LOG_LEVEL="warning")
    env.update(env_overrides)
    proc = subprocess.Popen(
        [sys.executable, "-m", "resworld.cli", "serve", "--model-dir", str(model_dir), "--host", "127.0.0.1", "--port", str(port)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}: {proc.stdout.read().decode()[-3000:]}")
        try:
            if httpx.get(url + "/readyz", timeout=1.0).status_code == 200:
                return Server(url, proc, env_overrides.get("RESWORLD_API_KEY"))
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    proc.kill()
    raise TimeoutError("server did not turn ready")


def stop_server(server: Server) -> None:
    server.process.terminate()
    try:
        server.process.wait(15)
    except subprocess.TimeoutExpired:
        server.process.kill()
        server.process.wait(5)


@pytest.fixture(scope="session")
def server(tiny_model_dir) -> Server:
    """The served tiny model, with an API key (the SDK sends it; the tests check it is needed)."""
    srv = start_server(tiny_model_dir, RESWORLD_API_KEY=API_KEY)
    yield srv
    stop_server(srv)


@pytest.fixture(scope="session")
def model_info(server):
    from clients.sdk import ResWorldClient

    with ResWorldClient(server.url, api_key=API_KEY) as client:
        return client.model()


@pytest.fixture(scope="session")
def world_frames(model_info):
    """12 Hz frames of one small synthetic scene at the model's input size."""
    from clients.world import RenderConfig, Scene, WorldConfig

    small = WorldConfig(grid_size=(3, 3), num_vehicles=14, num_parked=8, num_pedestrians=12, warmup_s=3.0)
    scene = Scene.generate(0, config=small, duration_s=1.5)
    render = RenderConfig(height=model_info.image_height, width=model_info.image_width)
    return [scene.frame(i, "12hz", render) for i in range(12)]
