"""``resworld fleet``: a history store, N replicas and a session router on one machine.

What runs (all children of this process, all on loopback, all stopped with it):

- **store**: ``redis-server`` on a free port with no persistence (``--save ''
  --appendonly no``, its working directory a temporary one), unless ``--store-url``
  names a store that already runs;
- **replicas**: N ``resworld serve`` processes (:class:`resworld_fleet.process.ServerProcess`),
  each with ``RESWORLD_STORE_URL`` and its own ``RESWORLD_REPLICA_ID``;
- **router**: nginx hashing each session onto one replica (:mod:`resworld_fleet.router`).

Once every replica answers ``/readyz`` the state file (``--state-file``) is written:
``{"router": {"url", "pid"}, "store": {"url", "pid"}, "replicas": [{"id", "url", "pid"}]}``.
A replica that exits is logged with the tail of its output, dropped from the ring
(its sessions move to the next replica on the ring, which loads them from the store)
and from the state file; it is not restarted. When the router, the store or the last
replica exits, the fleet stops with status 1. SIGINT and SIGTERM stop everything
(router first, so no request reaches a replica that is going away) with status 0;
the state file is removed then.

Only the standard library, httpx and resworld_fleet.process are imported (no torch).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

from resworld_fleet.process import ServerProcess, die_with_parent, free_port, stop_process
from resworld_fleet.router import MissingProgram, Nginx, RouterConfig, RouterError, find_program, worker_user

STORE_SCHEMES = ("redis://", "rediss://", "unix://")


class FleetError(RuntimeError):
    """A part of the fleet did not start, or a part the fleet cannot do without exited."""


class Stopped(BaseException):
    """SIGINT or SIGTERM arrived: stop the fleet (raised from the signal handler)."""


# --------------------------------------------------------------------------- the store


class RedisProcess:
    """``redis-server`` on a free loopback port, nothing persisted: ``with RedisProcess(tmp) as r: r.url``.

    Entering returns once the server answers PING; leaving stops it (TERM, then KILL).
    """

    def __init__(self, workdir: Path, binary: str | None = None, *, ready_timeout_s: float = 30.0, stop_timeout_s: float = 10.0):
        self.workdir = Path(workdir)
        self.binary = binary or find_program("redis-server", "redis-server")
        self.ready_timeout_s = ready_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.process: subprocess.Popen | None = None
        self._log_path = self.workdir / "redis.log"

    @property
    def pid(self) -> int:
        assert self.process is not None, "store not started"
        return self.process.pid

    def log_tail(self, chars: int = 2000) -> str:
        try:
            return self._log_path.read_text(errors="replace")[-chars:]
        except FileNotFoundError:
            return ""

    def ping(self) -> bool:
        try:
            with socket.create_connection(("127.0.0.1", self.port), timeout=1.0) as s:
                s.sendall(b"PING\r\n")
                return s.recv(64).startswith(b"+PONG")
        except OSError:
            return False

    def __enter__(self) -> RedisProcess:
        self.workdir.mkdir(parents=True, exist_ok=True)
        args = [
            self.binary, "--port", str(self.port), "--bind", "127.0.0.1", "--daemonize", "no",
            "--save", "", "--appendonly", "no", "--dir", str(self.workdir), "--logfile", str(self._log_path),
        ]  # fmt: skip
        self.process = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, preexec_fn=die_with_parent())
        deadline = time.monotonic() + self.ready_timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                self._fail(f"redis-server exited with {self.process.returncode}: {self.log_tail()}")
            if self.ping():
                return self
            time.sleep(0.05)
        self._fail(f"redis-server on port {self.port} not answering after {self.ready_timeout_s:g} s: {self.log_tail()}")

    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def __exit__(self, *exc) -> None:
        stop_process(self.process, self.stop_timeout_s)

    def _fail(self, message: str) -> NoReturn:
        self.__exit__(None, None, None)
        raise FleetError(message)


# --------------------------------------------------------------------------- the fleet


@dataclass(frozen=True)
class FleetConfig:
    """What ``resworld fleet`` runs.

    Args:
        model_dir: the exported model every replica serves.
        replicas: how many ``resworld serve`` processes.
        port: the router's port (the fleet's one public address).
        host: the address the router binds.
        store_url: an already running store; None starts a private ``redis-server``.
        state_file: where the JSON state goes once everything is ready (None: nowhere).
        replica_settings: extra ``RESWORLD_*`` environment of every replica.
        max_body_bytes: the router's body limit; the replicas' ``max_body_bytes``.
        ready_timeout_s: how long one replica's start-up may take.
        poll_interval_s: how often the children are checked while the fleet runs.
    """

    model_dir: Path
    replicas: int = 2
    port: int = 8000
    host: str = "127.0.0.1"
    store_url: str | None = None
    state_file: Path | None = None
    replica_settings: dict[str, str] = field(default_factory=dict)
    max_body_bytes: int = 64 * 1024 * 1024
    ready_timeout_s: float = 180.0
    poll_interval_s: float = 0.5

    def __post_init__(self) -> None:
        if not (Path(self.model_dir) / "manifest.json").is_file():
            raise ValueError(f"model_dir: no manifest.json in {self.model_dir} (export a model first: resworld export)")
        if self.replicas < 1:
            raise ValueError(f"replicas must be >= 1, got {self.replicas}")
        if not 0 < self.port < 65536:
            raise ValueError(f"port: {self.port} is not a TCP port")
        if self.store_url is not None and not self.store_url.startswith(STORE_SCHEMES):
            raise ValueError(f"store_url must start with one of {', '.join(STORE_SCHEMES)}, got {self.store_url!r}")
        for name in ("RESWORLD_STORE_URL", "RESWORLD_REPLICA_ID", "RESWORLD_MAX_BODY_BYTES", "RESWORLD_HOST", "RESWORLD_PORT"):
            if name in self.replica_settings:
                raise ValueError(f"replica_settings: {name} is set by the fleet itself")


@dataclass
class Replica:
    id: str
    server: ServerProcess


class Fleet:
    """Store, replicas and router: ``with Fleet(config) as fleet: fleet.watch(stop_event)``.

    Entering starts the store, then the replicas (in parallel), then the router, and
    writes the state file; leaving stops the router, the replicas and the store, and
    removes the state file. Whatever fails to start is reported as :class:`FleetError`
    (or :class:`resworld_fleet.router.MissingProgram`) after the parts already running stop.

    Args:
        config: what to run.
        log: where progress and failures are reported (one line per call).
    """

    def __init__(self, config: FleetConfig, log: Callable[[str], None] | None = None):
        self.config = config
        self.log = log or (lambda line: print(f"resworld fleet: {line}", file=sys.stderr, flush=True))
        # the programs are looked up before anything starts, so a missing one costs nothing
        self._nginx_binary = find_program("nginx", "nginx")
        self._redis_binary = None if config.store_url else find_program("redis-server", "redis-server")
        self._tmp = tempfile.TemporaryDirectory(prefix="resworld-fleet-")
        self.workdir = Path(self._tmp.name)
        self.store: RedisProcess | None = None
        self.store_url = config.store_url
        self.replicas: list[Replica] = []
        self.router: Nginx | None = None

    # ----------------------------------------------------------------- start

    def __enter__(self) -> Fleet:
        try:
            self._start()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _start(self) -> None:
        c = self.config
        if self._redis_binary is not None:
            self.store = RedisProcess(self.workdir / "store", self._redis_binary).__enter__()
            self.store_url = self.store.url
            self.log(f"store: redis-server {self.store.url} (pid {self.store.pid}, nothing persisted)")
        else:
            self.log(f"store: {self.store_url} (not started here)")
        self._start_replicas()
        router = Nginx(
            RouterConfig(
                replicas=tuple(self._address(r) for r in self.replicas),
                port=c.port,
                host=c.host,
                prefix=self.workdir / "router",
                max_body_bytes=c.max_body_bytes,
                user=worker_user(),
            ),
            self._nginx_binary,
        )
        self.router = router.__enter__()
        self.log(f"router: nginx {router.url} (pid {router.pid}, config and logs in {router.config.prefix})")
        self.write_state()

    def _start_replicas(self) -> None:
        c = self.config
        base = {"RESWORLD_STORE_URL": self.store_url or "", "RESWORLD_MAX_BODY_BYTES": str(c.max_body_bytes), **c.replica_settings}
        for i in range(c.replicas):
            replica_id = f"replica-{i}"
            settings = {**base, "RESWORLD_REPLICA_ID": replica_id}
            self.replicas.append(Replica(replica_id, ServerProcess(c.model_dir, settings, ready_timeout_s=c.ready_timeout_s)))
        # launched from this thread, which outlives them (a child dies with the thread that started it),
        # then waited for in parallel: each start loads and warms a model
        for replica in self.replicas:
            replica.server.start()
        pool = concurrent.futures.ThreadPoolExecutor(max_workers=len(self.replicas), thread_name_prefix="fleet-start")
        futures = {pool.submit(r.server.wait_ready): r for r in self.replicas}
        try:
            for future in concurrent.futures.as_completed(futures):
                replica = futures[future]
                try:
                    future.result()
                except Exception as exc:
                    raise FleetError(f"{replica.id} did not start: {exc}") from exc
                self.log(f"{replica.id}: {replica.server.url} ready (pid {replica.server.pid})")
        except BaseException:
            self._abort_starts(futures)
            raise
        finally:
            pool.shutdown(wait=False)

    def _abort_starts(self, futures: dict[concurrent.futures.Future, Replica]) -> None:
        """Stop replicas still starting: each start thread ends once its process is gone."""
        while not all(f.done() for f in futures):
            for replica in futures.values():
                process = replica.server.process
                if process is not None and process.poll() is None:
                    process.terminate()
            concurrent.futures.wait(futures, timeout=0.2)

    @staticmethod
    def _address(replica: Replica) -> str:
        return f"127.0.0.1:{replica.server.port}"

    # ----------------------------------------------------------------- state

    def state(self) -> dict[str, Any]:
        """What the state file holds: router, store and the live replicas, with pids."""
        assert self.router is not None, "fleet not started"
        return {
            "router": {"url": self.router.url, "pid": self.router.pid},
            "store": {"url": self.store_url, "pid": self.store.pid if self.store else None},
            "replicas": [{"id": r.id, "url": r.server.url, "pid": r.server.pid} for r in self.replicas],
        }

    def write_state(self) -> None:
        path = self.config.state_file
        if path is None:
            return
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.state(), indent=2) + "\n")
        tmp.replace(path)  # readers never see half a file

    # ----------------------------------------------------------------- run

    def check(self) -> None:
        """One look at the children: drop replicas that exited; raise FleetError when the fleet cannot go on."""
        assert self.router is not None, "fleet not started"
        if not self.router.alive():
            raise FleetError(f"router (nginx pid {self.router.pid}) exited with {self.router.process.returncode}: {self.router.error_log_tail()}")
        if self.store is not None and not self.store.alive():
            raise FleetError(f"store (redis-server pid {self.store.pid}) exited with {self.store.process.returncode}: {self.store.log_tail()}")
        dead = [r for r in self.replicas if r.server.process is not None and r.server.process.poll() is not None]
        if not dead:
            return
        for replica in dead:
            self.log(
                f"{replica.id} (pid {replica.server.pid}) exited with {replica.server.process.returncode}; "
                f"its sessions move to the other replicas. Its last output:\n{replica.server.log_tail() or '(none)'}"
            )
            replica.server.__exit__(None, None, None)
        self.replicas = [r for r in self.replicas if r not in dead]
        if not self.replicas:
            raise FleetError("every replica has exited")
        try:
            self.router.reload(tuple(self._address(r) for r in self.replicas))
        except RouterError as exc:
            raise FleetError(f"router did not take the new ring: {exc}") from exc
        self.log(f"router: ring now {', '.join(r.id for r in self.replicas)}")
        self.write_state()

    def watch(self, stop: threading.Event) -> None:
        """Check the children every ``poll_interval_s`` until ``stop`` is set or the fleet cannot go on."""
        while not stop.wait(self.config.poll_interval_s):
            self.check()

    # ----------------------------------------------------------------- stop

    def __exit__(self, *exc) -> None:
        if self.router is not None:
            self.router.__exit__(None, None, None)
        for replica in self.replicas:
            replica.server.__exit__(None, None, None)
        if self.store is not None:
            self.store.__exit__(None, None, None)
        if self.config.state_file is not None:
            Path(self.config.state_file).unlink(missing_ok=True)
        self._tmp.cleanup()


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model-dir", required=True, type=Path, help="exported model directory every replica serves")
    parser.add_argument("--replicas", type=int, default=2, help="number of `resworld serve` processes (default 2)")
    parser.add_argument("--port", type=int, default=8000, help="the router's port (default 8000)")
    parser.add_argument("--host", default="127.0.0.1", help="the router's bind address (default 127.0.0.1)")
    parser.add_argument("--store-url", default=None, help="a running Redis/Valkey (redis://host:port/db); default: start a private redis-server")
    parser.add_argument("--state-file", type=Path, default=None, help="write router, store and replica urls and pids here as JSON once ready")
    parser.epilog = (
        "Replicas take every other setting from RESWORLD_* environment variables (docs/api.md). "
        "Needs nginx and redis-server: apt-get update && apt-get install -y nginx redis-server. See docs/deploy.md."
    )


def _raise_stopped(signum: int, frame: Any) -> None:
    # one signal is enough: ignore the next ones so they cannot cut the shutdown short
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise Stopped(signal.Signals(signum).name)


def run(args: argparse.Namespace) -> int:
    # replicas inherit this environment (RESWORLD_* settings included); the router's
    # body limit follows theirs
    raw_max_body = os.environ.get("RESWORLD_MAX_BODY_BYTES", str(64 * 1024 * 1024))
    if not raw_max_body.isdigit():
        print(f"resworld fleet: RESWORLD_MAX_BODY_BYTES must be a whole number of bytes, got {raw_max_body!r}", file=sys.stderr)
        return 2
    try:
        config = FleetConfig(
            model_dir=args.model_dir,
            replicas=args.replicas,
            port=args.port,
            host=args.host,
            store_url=args.store_url,
            state_file=args.state_file,
            max_body_bytes=int(raw_max_body),
        )
    except ValueError as exc:
        print(f"resworld fleet: {exc}", file=sys.stderr)
        return 2
    previous = {sig: signal.signal(sig, _raise_stopped) for sig in (signal.SIGINT, signal.SIGTERM)}
    stop = threading.Event()  # never set: a signal ends the watch by raising Stopped
    try:
        with Fleet(config) as fleet:
            fleet.log(f"ready: {len(fleet.replicas)} replicas behind {fleet.router.url}" + (f"; state in {config.state_file}" if config.state_file else ""))
            fleet.watch(stop)
    except Stopped as exc:
        print(f"resworld fleet: {exc} received; stopped router, replicas and store", file=sys.stderr, flush=True)
        return 0
    except MissingProgram as exc:
        print(f"resworld fleet: {exc}", file=sys.stderr)
        return 2
    except (FleetError, RouterError) as exc:
        print(f"resworld fleet: {exc}", file=sys.stderr)
        return 1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
