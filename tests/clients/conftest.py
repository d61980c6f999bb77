"""Fixtures of the client tests: a tiny exported model served by a real ``resworld serve``.

The export is a real ``export.exporter.export_model`` of a seeded random-init tiny
model; the server is a subprocess on a free loopback port, polled on ``/readyz``.
Scenes for the load tester are small synthetic-world scenes rendered once.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from resworld_fleet.process import ServerProcess

ROOT = Path(__file__).resolve().parents[2]
API_KEY = "test-key-123"


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory) -> Path:
    from export.exporter import export_model
    from model.config import get_config

    out = tmp_path_factory.mktemp("clients-tiny")
    # TorchScript: ~5 s here against ~35 s for dynamo, same graphs to 1e-6 m; parity is export's test
    export_model(get_config("tiny"), out, seed=0, validate=False, log=None, exporter="torchscript")
    return out


@pytest.fixture(scope="session")
def server(tiny_model_dir) -> Iterator[ServerProcess]:
    """The served tiny model, with an API key (the SDK sends it; the tests check it is needed)."""
    settings = {"RESWORLD_INTRA_OP_THREADS": "2", "RESWORLD_API_KEY": API_KEY}
    with ServerProcess(tiny_model_dir, settings) as srv:
        yield srv


@pytest.fixture(scope="session")
def model_info(server):
    from clients.sdk import ResWorldClient

    with ResWorldClient(server.url, api_key=API_KEY) as client:
        return client.model()


@pytest.fixture(scope="session")
def world_frames(model_info):
    """12 Hz frames of one small synthetic scene at the model's input size."""
    from resworld_data.world import RenderConfig, Scene, WorldConfig

    small = WorldConfig(grid_size=(3, 3), num_vehicles=14, num_parked=8, num_pedestrians=12, warmup_s=3.0)
    scene = Scene.generate(0, config=small, duration_s=1.5)
    render = RenderConfig(height=model_info.image_height, width=model_info.image_width)
    return [scene.frame(i, "12hz", render) for i in range(12)]
