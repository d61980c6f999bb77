"""A real ``resworld serve`` (uvicorn) in a subprocess on a free loopback port.

What the tests and the benchmark start when they want the real server rather than an
in-process app: settings travel as ``RESWORLD_*`` environment variables, exactly as a
deployment sets them (``service/settings.py``). Only the standard library and httpx
are imported here, so this module works in the service's runtime install (no torch).

Two things every child started here gets (the servers, and the fleet's nginx and
redis-server through :func:`die_with_parent`):

- it dies with its launcher: on Linux the kernel signals it when the thread that
  started it ends, so a launcher that is SIGKILLed (a test stopped by pytest-timeout,
  a crashed benchmark) leaves no server holding a port;
- a server counts as started only when the socket listening on its port is held by
  that child (or a process below it), read from ``/proc/net/tcp*`` and
  ``/proc/<pid>/fd``: a ``/readyz`` 200 from some other server already on the port
  is an error, not a start.
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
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


_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(sig: signal.Signals = signal.SIGKILL) -> Callable[[], None] | None:
    """A ``preexec_fn`` for ``subprocess.Popen`` that has the kernel send ``sig`` to the child when its launcher dies.

    Linux ``prctl(PR_SET_PDEATHSIG)``; the signal comes when the *thread* that called
    ``Popen`` ends, so start children from a thread that lives as long as they should
    (the fleet starts its replicas from its own thread and only waits for them in a pool).
    SIGKILL by default, so a stopped (SIGSTOP) or hung server goes too; nginx gets
    SIGTERM, its fast shutdown, which takes its workers with it. None where there is no
    prctl (not Linux): the child then outlives a killed launcher.
    """
    if not sys.platform.startswith("linux"):
        return None
    prctl = ctypes.CDLL(None, use_errno=True).prctl  # looked up here: the child only calls it
    parent = os.getpid()
    signum = int(sig)

    def preexec() -> None:
        if prctl(_PR_SET_PDEATHSIG, signum, 0, 0, 0) != 0:
            os._exit(126)
        if os.getppid() != parent:  # the launcher died between fork and prctl: nobody will signal us
            os._exit(1)

    return preexec


def _listening_inodes(port: int) -> set[str] | None:
    """Inodes of the TCP sockets listening on ``port`` (IPv4 and IPv6); None without ``/proc/net/tcp``."""
    tables = [Path("/proc/net/tcp"), Path("/proc/net/tcp6")]
    if not tables[0].is_file():
        return None
    inodes = set()
    for table in tables:
        try:
            lines = table.read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            # sl local_address rem_address st ... inode; st 0A is LISTEN
            if len(fields) > 9 and fields[3] == "0A" and int(fields[1].rsplit(":", 1)[1], 16) == port:
                inodes.add(fields[9])
    return inodes


def _holds_socket(pid: int, inodes: set[str]) -> bool:
    targets = {f"socket:[{inode}]" for inode in inodes}
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:  # gone, or another user's process
        return False
    for fd in fds:
        try:
            if os.readlink(f"/proc/{pid}/fd/{fd}") in targets:
                return True
        except OSError:
            continue
    return False


def _descendants(pid: int) -> set[int]:
    """``pid`` and every process below it (a launcher may run the server as its own child)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])  # the command name may hold spaces and parentheses
        children.setdefault(ppid, []).append(int(entry))
    tree, todo = set(), [pid]
    while todo:
        p = todo.pop()
        if p not in tree:
            tree.add(p)
            todo += children.get(p, [])
    return tree


def port_holders(port: int) -> set[int] | None:
    """Pids of the processes whose sockets listen on ``port`` (those this user may inspect); None where /proc cannot tell."""
    inodes = _listening_inodes(port)
    if inodes is None:
        return None
    if not inodes:
        return set()
    return {int(e) for e in os.listdir("/proc") if e.isdigit() and _holds_socket(int(e), inodes)}


def listens_on(pid: int, port: int) -> bool | None:
    """Whether ``pid`` (or a process below it) holds the socket listening on ``port``; None where /proc cannot tell."""
    inodes = _listening_inodes(port)
    if inodes is None:
        return None
    return bool(inodes) and any(_holds_socket(p, inodes) for p in _descendants(pid))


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

    Entering starts the server and returns once ``/readyz`` is 200 *from that server*:
    the socket on the port must belong to the child, else ``RuntimeError`` names the
    port and whoever holds it; a child that exits fails the start at once. Leaving stops
    it (terminate, then kill). The server dies with the thread that entered (Linux,
    :func:`die_with_parent`), inherits this process's environment and niceness, imports
    this checkout (its root leads ``PYTHONPATH``) and logs at ``warning`` unless
    ``settings`` say otherwise; its output goes to a temporary file (``log_tail()``),
    which every start-up error quotes. ``start()`` then ``wait_ready()`` is the same
    in two steps (start in a long-lived thread, wait anywhere).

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
        self.start()
        return self.wait_ready()

    def start(self) -> None:
        """Launch the server (returns at once); it dies with the calling thread (Linux)."""
        assert self.process is None, "server already started"
        env = dict(os.environ, RESWORLD_LOG_LEVEL="warning", **self.settings)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
        serve = ["--model-dir", str(self.model_dir), "--host", "127.0.0.1", "--port", str(self.port)]
        self.process = subprocess.Popen(
            [*self.launcher, *serve], cwd=ROOT, env=env, stdout=self._log, stderr=subprocess.STDOUT,
            preexec_fn=die_with_parent(),
        )

    def wait_ready(self) -> ServerProcess:
        """Block until the started server answers ``/readyz`` with 200 on its own socket; stop it and raise otherwise."""
        assert self.process is not None, "start() first"
        deadline = time.monotonic() + self.ready_timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                self._fail(RuntimeError(
                    f"server (pid {self.process.pid}) for port {self.port} exited with {self.process.returncode}: {self.log_tail()}"
                ))
            try:
                ready = httpx.get(self.url + "/readyz", timeout=2.0).status_code == 200
            except httpx.HTTPError:
                ready = False
            if ready:
                if listens_on(self.process.pid, self.port) is not False:
                    return self
                self._fail(RuntimeError(self._someone_else_message()))
            time.sleep(0.1)
        self._fail(TimeoutError(f"server on {self.url} not ready after {self.ready_timeout_s:g} s: {self.log_tail()}"))

    def _someone_else_message(self) -> str:
        holders = port_holders(self.port) or set()
        holders -= _descendants(self.process.pid) if self.process is not None else set()
        who = f"pid {', '.join(map(str, sorted(holders)))}" if holders else "a process this user cannot inspect"
        return (
            f"port {self.port} is answered by another server ({who}), not by the one started here "
            f"(pid {self.pid}); pass a free port or stop the other one. Its log so far: {self.log_tail()}"
        )

    def __exit__(self, *exc) -> None:
        stop_process(self.process, self.stop_timeout_s)
        self._log.close()

    def _fail(self, error: Exception) -> NoReturn:
        """Stop what started (``__exit__`` does not run when ``__enter__`` raises) and raise."""
        self.__exit__(None, None, None)
        raise error
