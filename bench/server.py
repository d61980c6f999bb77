"""A real ``resworld serve`` (uvicorn) in a subprocess on a free loopback port."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rss_bytes(pid: int) -> dict[str, int]:
    """VmRSS and VmHWM (peak) of a process, bytes, from /proc/PID/status."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM", "RssAnon"):
            out[key] = int(value.split()[0]) * 1024
    return out


class ServerProcess:
    """``with ServerProcess(model_dir, {"RESWORLD_MAX_BATCH_SIZE": "1"}) as server: server.url``.

    Settings travel as ``RESWORLD_*`` environment variables (``service/settings.py``);
    ``session_config`` adds onnxruntime session entries through
    ``bench/serve_patched.py``. The server inherits this process's niceness. Waits
    for ``/readyz``.
    """

    def __init__(
        self,
        model_dir: Path,
        settings: dict[str, str] | None = None,
        session_config: dict[str, str] | None = None,
        ready_timeout_s: float = 180.0,
    ):
        self.model_dir = Path(model_dir)
        self.settings = dict(settings or {})
        self.session_config = dict(session_config or {})
        self.ready_timeout_s = ready_timeout_s
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.process: subprocess.Popen | None = None
        self._log = tempfile.TemporaryFile()

    @property
    def pid(self) -> int:
        assert self.process is not None, "server not started"
        return self.process.pid

    def rss(self) -> dict[str, int]:
        return rss_bytes(self.pid)

    def log_tail(self, chars: int = 3000) -> str:
        self._log.seek(0)
        return self._log.read().decode("utf-8", "replace")[-chars:]

    def __enter__(self) -> "ServerProcess":
        env = dict(os.environ, RESWORLD_LOG_LEVEL="warning", **self.settings)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
        serve = ["--model-dir", str(self.model_dir), "--host", "127.0.0.1", "--port", str(self.port)]
        if self.session_config:  # onnxruntime entries the service has no setting for (bench/serve_patched.py)
            extra = [arg for k, v in self.session_config.items() for arg in ("--session-config", f"{k}={v}")]
            cmd = [sys.executable, "-m", "bench.serve_patched", *extra, "--", *serve]
        else:
            cmd = [sys.executable, "-m", "resworld.cli", "serve", *serve]
        self.process = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=self._log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + self.ready_timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"server exited with {self.process.returncode}: {self.log_tail()}")
            try:
                if httpx.get(self.url + "/readyz", timeout=2.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        self.__exit__(None, None, None)
        raise TimeoutError(f"server on {self.url} not ready after {self.ready_timeout_s:g} s: {self.log_tail()}")

    def __exit__(self, *exc) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(15)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(5)
        self._log.close()
