"""``resworld_fleet.process.ServerProcess``: the real ``resworld serve`` the tests and the benchmark start."""

from __future__ import annotations

import subprocess
import sys

import httpx
import pytest

from resworld_fleet.process import ServerProcess
from tests.service.conftest import ROOT, SERVER_SETTINGS


def test_imports_neither_torch_nor_a_web_framework():
    code = "import sys, resworld_fleet.process; assert not {'torch', 'fastapi', 'starlette', 'onnxruntime'} & {m.split('.')[0] for m in sys.modules}"
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=60, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})


@pytest.mark.timeout(120)
def test_a_server_that_cannot_start_raises_with_its_log(tmp_path):
    """A model dir without a manifest: the CLI exits at once; the error quotes what it said.

    The readiness timeout is an hour: only noticing the exit (not waiting it out) ends this
    test inside its two-minute limit, and the error says it exited rather than timed out.
    """
    with pytest.raises(RuntimeError, match="manifest.json") as caught:
        with ServerProcess(tmp_path, SERVER_SETTINGS, ready_timeout_s=3600):
            pytest.fail("a server without a model turned ready")
    assert "exited with 2" in str(caught.value)


def test_serves_until_the_block_ends(warp_model):
    with ServerProcess(warp_model.model_dir, {**SERVER_SETTINGS, "RESWORLD_API_KEY": "k"}) as server:
        assert httpx.get(server.url + "/healthz", timeout=10).status_code == 200
        assert server.api_key == "k" and server.ws_url == server.url.replace("http://", "ws://")
        assert server.rss()["VmRSS"] > 0
        process = server.process
    assert process.poll() is not None, "the server outlived its with block"
