"""Settings from the environment, the ``resworld serve`` entry point, and the torch-free runtime."""

from __future__ import annotations

import argparse
import asyncio
import subprocess
import sys

import pytest
from pydantic import ValidationError

from resworld_cli import SUBCOMMANDS
from service.settings import Settings
from tests.service.conftest import ROOT


def test_env_prefix(monkeypatch, tmp_path):
    monkeypatch.setenv("RESWORLD_MODEL_DIR", str(tmp_path))
    monkeypatch.setenv("RESWORLD_MAX_BATCH_SIZE", "3")
    monkeypatch.setenv("RESWORLD_API_KEY", "tok-42")
    s = Settings()
    assert s.model_dir == tmp_path and s.max_batch_size == 3
    assert s.api_key.get_secret_value() == "tok-42" and "tok-42" not in repr(s)
    assert Settings(model_dir=tmp_path, max_batch_size=5).max_batch_size == 5  # arguments beat the environment


@pytest.mark.parametrize(
    "changes",
    [
        {"max_batch_size": 0}, {"max_queue_size": 2, "max_batch_size": 4}, {"graph_optimization": "max"}, {"port": 70000},
        {"colour": 1}, {"max_header_bytes": 100}, {"header_timeout_s": 0}, {"min_body_rate_bytes_s": -1},
        {"max_connections": 4, "max_connections_per_client": 8},
    ],
)
def test_bad_settings(tmp_path, changes):
    with pytest.raises(ValidationError):
        Settings(model_dir=tmp_path, **changes)


def test_serve_is_a_subcommand():
    assert SUBCOMMANDS["serve"][0] == "service.cli"


def test_serve_refuses_a_bad_model_dir(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "resworld_cli", "serve", "--model-dir", str(tmp_path)],
        cwd=ROOT, capture_output=True, text=True, timeout=60, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
    )
    assert out.returncode == 2 and "manifest.json" in out.stderr


def _serve_args(*argv: str) -> argparse.Namespace:
    from service import cli as serve_cli

    parser = argparse.ArgumentParser()
    serve_cli.add_arguments(parser)
    return parser.parse_args(argv)


def test_serve_takes_its_settings_from_the_environment(monkeypatch, tmp_path):
    from service.cli import settings_from_args

    monkeypatch.setenv("RESWORLD_MODEL_DIR", str(tmp_path))
    monkeypatch.setenv("RESWORLD_PORT", "9001")
    monkeypatch.setenv("RESWORLD_HOST", "0.0.0.0")
    monkeypatch.setenv("RESWORLD_MAX_BATCH_SIZE", "2")
    s = settings_from_args(_serve_args())
    assert (s.model_dir, s.port, s.host, s.max_batch_size) == (tmp_path, 9001, "0.0.0.0", 2)
    other = tmp_path / "other"
    s = settings_from_args(_serve_args("--model-dir", str(other), "--port", "9002"))  # flags override
    assert (s.model_dir, s.port, s.host) == (other, 9002, "0.0.0.0")


@pytest.mark.parametrize("parser", ["httptools", "h11"])
def test_serve_wires_the_connection_bounds_into_uvicorn(tmp_path, parser):
    import uvicorn
    from uvicorn.protocols.http.h11_impl import H11Protocol
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    from service.cli import uvicorn_options
    from service.connections import GuardedConnection

    settings = Settings(model_dir=tmp_path, max_header_bytes=8192, keep_alive_timeout_s=3.0, max_body_bytes=1000,
                        max_inflight_bytes=1000, http_parser=parser)
    options = uvicorn_options(settings)

    async def app(scope, receive, send):  # uvicorn needs an app to build its config; none is called here
        raise AssertionError("not served")

    config = uvicorn.Config(app, **options)
    config.load()
    base = H11Protocol if parser == "h11" else HttpToolsProtocol
    assert issubclass(config.http_protocol_class, base) and config.http_protocol_class is not base
    assert (config.h11_max_incomplete_event_size, config.timeout_keep_alive, config.ws_max_size) == (8192, 3.0, 1000)
    loop = asyncio.new_event_loop()  # the protocol binds to a loop; a test worker may have none current
    try:
        protocol = config.http_protocol_class(config=config, server_state=uvicorn.server.ServerState(), app_state={}, _loop=loop)
    finally:
        loop.close()
    assert protocol.settings.max_header_bytes == 8192
    if parser == "h11":
        assert isinstance(protocol.conn, GuardedConnection) and protocol.conn.max_header_bytes == 8192


def test_serve_without_a_model_names_both_ways_to_give_one(monkeypatch):
    from service.cli import SettingsError, settings_from_args

    monkeypatch.delenv("RESWORLD_MODEL_DIR", raising=False)
    with pytest.raises(SettingsError, match="--model-dir.*RESWORLD_MODEL_DIR"):
        settings_from_args(_serve_args())
    monkeypatch.setenv("RESWORLD_PORT", "port")
    with pytest.raises(SettingsError, match="port"):
        settings_from_args(_serve_args("--model-dir", "m"))


def test_serve_reads_resworld_model_dir(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "resworld_cli", "serve"], cwd=ROOT, capture_output=True, text=True, timeout=60,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "RESWORLD_MODEL_DIR": str(tmp_path)},
    )
    # the directory from the environment was opened (it holds no model), not refused for a missing flag
    assert out.returncode == 2 and "manifest.json" in out.stderr and str(tmp_path) in out.stderr, out.stderr


def test_service_runtime_does_not_import_torch():
    code = "import sys, service.app, service.cli, service.engine; assert 'torch' not in sys.modules and 'onnx' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=60, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})


def test_engine_module_has_no_web_framework():
    code = "import sys, service.engine, service.sessions; assert not any(m.split('.')[0] in ('fastapi', 'starlette') for m in sys.modules)"
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=60, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
