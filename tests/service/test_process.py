"""``resworld_fleet.process.ServerProcess``: the real ``resworld serve`` the tests and the benchmark start."""

from __future__ import annotations

import http.server
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from resworld_fleet.process import ServerProcess, free_port, listens_on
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
    server = ServerProcess(tmp_path, SERVER_SETTINGS, ready_timeout_s=3600)
    with pytest.raises(RuntimeError, match="manifest.json") as caught:
        with server:
            pytest.fail("a server without a model turned ready")
    assert f"for port {server.port} exited with 2" in str(caught.value)


def test_serves_until_the_block_ends(warp_model):
    with ServerProcess(warp_model.model_dir, {**SERVER_SETTINGS, "RESWORLD_API_KEY": "k"}) as server:
        assert httpx.get(server.url + "/healthz", timeout=10).status_code == 200
        assert server.api_key == "k" and server.ws_url == server.url.replace("http://", "ws://")
        assert server.rss()["VmRSS"] > 0
        process = server.process
    assert process.poll() is not None, "the server outlived its with block"


class _AlwaysReady(http.server.BaseHTTPRequestHandler):
    """Some other HTTP server: 200 to everything, /readyz included."""

    def do_GET(self) -> None:  # noqa: N802 (http.server's name)
        self.send_response(200)
        self.send_header("Content-Length", "0")
        self.end_headers()

    def log_message(self, *args) -> None:
        pass


@pytest.mark.timeout(180)
def test_a_ready_answer_from_another_server_on_the_port_is_an_error(warp_model):
    other = http.server.ThreadingHTTPServer(("127.0.0.1", free_port()), _AlwaysReady)
    threading.Thread(target=other.serve_forever, daemon=True).start()
    port = other.server_address[1]
    try:
        server = ServerProcess(warp_model.model_dir, SERVER_SETTINGS, port=port, ready_timeout_s=3600)
        with pytest.raises(RuntimeError, match=f"port {port}") as caught:
            with server:
                pytest.fail("returned on the other server's /readyz")
        assert "another server" in str(caught.value) or "exited with" in str(caught.value), caught.value
        assert server.process.poll() is not None, "the server this started was left running"
        assert listens_on(os.getpid(), port), "this test's own server holds the port"
    finally:
        other.shutdown()
        other.server_close()


def _alive(pid: int) -> bool:
    """Running (a zombie, dead but not yet reaped by its new parent, is not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state not in ("Z", "X")


def _accepts(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=5).close()
    except OSError:
        return False
    return True


LAUNCHER = """
import json, sys, time
from pathlib import Path
from resworld_fleet.process import ServerProcess
from resworld_fleet.supervisor import RedisProcess

kind, where = sys.argv[1], Path(sys.argv[2])
with ServerProcess(where, json.loads(sys.argv[3])) if kind == "server" else RedisProcess(where) as child:
    print(json.dumps({"pid": child.pid, "port": child.port}), flush=True)
    time.sleep(3600)
"""


@pytest.mark.timeout(240)
@pytest.mark.parametrize("kind", ["server", "store"])
def test_children_die_with_a_killed_launcher(kind, warp_model, tmp_path):
    """A launcher SIGKILLed (as pytest-timeout or the OOM killer does) takes its server (or redis-server) with it."""
    where = warp_model.model_dir if kind == "server" else tmp_path / "store"
    launcher = subprocess.Popen(
        [sys.executable, "-c", LAUNCHER, kind, str(where), json.dumps(SERVER_SETTINGS)],
        cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE, text=True,
    )
    child: dict[str, int] = {}
    try:
        line = launcher.stdout.readline()
        assert line, f"the launcher exited with {launcher.wait(30)} before its {kind} was up"
        child = json.loads(line)
        assert _alive(child["pid"])
        launcher.send_signal(signal.SIGKILL)
        launcher.wait(30)
        # a multithreaded process's leader turns zombie before its last thread has exited
        # and closed the files they share: wait for the port to close as well
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and (_alive(child["pid"]) or _accepts(child["port"])):
            time.sleep(0.1)
        assert not _alive(child["pid"]), f"the {kind} outlived its killed launcher"
        assert not _accepts(child["port"]), f"the {kind}'s port {child['port']} still accepts connections"
    finally:
        launcher.kill()
        launcher.wait(30)
        if child and _alive(child["pid"]):  # never leave what this test started, whatever it found
            os.kill(child["pid"], signal.SIGKILL)
