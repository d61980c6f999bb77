"""Settings from the environment, the ``resworld serve`` entry point, and the torch-free runtime."""

from __future__ import annotations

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
    [{"max_batch_size": 0}, {"max_queue_size": 2, "max_batch_size": 4}, {"graph_optimization": "max"}, {"port": 70000}, {"colour": 1}],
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


def test_service_runtime_does_not_import_torch():
    code = "import sys, service.app, service.cli, service.engine; assert 'torch' not in sys.modules and 'onnx' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=60, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})


def test_engine_module_has_no_web_framework():
    code = "import sys, service.engine, service.sessions; assert not any(m.split('.')[0] in ('fastapi', 'starlette') for m in sys.modules)"
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=60, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
