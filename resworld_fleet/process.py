"""A real ``resworld serve`` (uvicorn) in a subprocess on a free loopback port.

What the tests and the benchmark start when they want the real server rather than an
in-process app: settings travel as ``RESWORLD_*`` environment variables, exactly as a
deployment sets them (``service/settings.py``). Only the standard library and httpx
are imported here, so this module works in the service's runtime install (no torch).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

import httpx

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A loopback port nobody listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def stop_process(process: subprocess.Popen | None, timeout_s: float) -> None:
    """Terminate ``process`` and wait ``timeout_s`` for it, then kill it (nothing if it already exited)."""
    if process is None or process.poll() is not None:
        return
    process.terminate()
    try:
        process.wait(timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(5)


def rss_bytes(pid: int) -> dict[str, int]:
    """VmRSS, VmHWM (peak) and RssAnon of a process, bytes, from /proc/PID/status."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM", "RssAnon"):
            out[key] = int(value.split()[0]) * 1024
    return out


class ServerProcess:
    """``with ServerProcess(model_dir, {"RESWORLD_MAX_BATCH_SIZE": "1"}) as server: server.url``.

    Entering starts the server and returns once ``/readyz`` is 200; leaving stops it
    (terminate, then kill). The server inherits this process's environment and
    niceness, imports this checkout (its root leads ``PYTHONPATH``) and logs at
    ``warning`` unless ``settings`` say otherwise; its output goes to a temporary
    file (``log_tail()``), which every start-up error quotes.

    Args:
        model_dir: the exported model to serve (``--model-dir``).
        settings: ``RESWORLD_*`` environment variables, e.g. ``{"RESWORLD_API_KEY": "k"}``.
        launcher: the command line before the ``serve`` arguments; the default is
            ``python -m resworld_cli serve``. A caller that wraps the CLI passes its own
            (the benchmark's ``python -m bench.serve_patched ... --``).
        ready_timeout_s: how long start-up may take before ``TimeoutError``.
        stop_timeout_s: how long a terminated server may take to exit before it is killed.
        port: the port to listen on (default: a free one); a restart on the same port passes the old one.
    """

    def __init__(
        self,
        model_dir: Path,
        settings: dict[str, str] | None = None,
        *,
        launcher: Sequence[str] | None = None,
        ready_timeout_s: float = 180.0,
        stop_timeout_s: float = 15.0,
        port: int | None = None,
    ):
        self.model_dir = Path(model_dir)
        self.settings = dict(settings or {})
        self.launcher = list(launcher or [sys.executable, "-m", "resworld_cli", "serve"])
        self.ready_timeout_s = ready_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.port = free_port() if port is None else port
        self.url = f"http://127.0.0.1:{self.port}"
        self.ws_url = f"ws://127.0.0.1:{self.port}"
        self.process: subprocess.Popen | None = None
        self._log = tempfile.TemporaryFile()

    @property
    def api_key(self) -> str | None:
        """The key clients must send (``RESWORLD_API_KEY``), None when the server needs none."""
        return self.settings.get("RESWORLD_API_KEY")

    @property
    def pid(self) -> int:
        assert self.process is not None, "server not started"
        return self.process.pid

    def rss(self) -> dict[str, int]:
        return rss_bytes(self.pid)

    def log_tail(self, chars: int = 3000) -> str:
        """The last ``chars`` of the server's output so far (while the server is open)."""
        self._log.seek(0)
        return self._log.read().decode("utf-8", "replace")[-chars:]

    def __enter__(self) -> ServerProcess:
        env = dict(os.environ, RESWORLD_LOG_LEVEL="warning", **self.settings)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
        serve = ["--model-dir", str(self.model_dir), "--host", "127.0.0.1", "--port", str(self.port)]
        self.process = subprocess.Popen(
            [*self.launcher, *serve], cwd=ROOT, env=env, stdout=self._log, stderr=subprocess.STDOUT
        )
        deadline = time.monotonic() + self.ready_timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                self._fail(RuntimeError(f"server exited with {self.process.returncode}: {self.log_tail()}"))
            try:
                if httpx.get(self.url + "/readyz", timeout=2.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        self._fail(TimeoutError(f"server on {self.url} not ready after {self.ready_timeout_s:g} s: {self.log_tail()}"))

    def __exit__(self, *exc) -> None:
        stop_process(self.process, self.stop_timeout_s)
        self._log.close()

    def _fail(self, error: Exception) -> NoReturn:
        """Stop what started (``__exit__`` does not run when ``__enter__`` raises) and raise."""
        self.__exit__(None, None, None)
        raise error
