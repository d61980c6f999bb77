"""``resworld fleet``: a history store, N replicas and a session router on one machine.

What runs (all children of this process, all on loopback, all stopped with it):

- **store**: ``redis-server`` on a free port with no persistence (``--save ''
  --appendonly no``, its working directory a temporary one), unless ``--store-url``
  names a store that already runs;
- **replicas**: N ``resworld serve`` processes (:class:`resworld_fleet.process.ServerProcess`),
  each with ``RESWORLD_STORE_URL`` and its own ``RESWORLD_REPLICA_ID``;
- **router**: nginx hashing each session onto one replica (:mod:`resworld_fleet.router`).

Once every replica answers ``/readyz`` the state file (``--state-file``) is written:
``{"router": {"url", "pid"}, "store": {"url", "pid"}, "replicas": [{"id", "url", "pid"}], ...}``
(``replicas``: those serving now, in the ring; also the supervisor's pid, the control
file, the target count and the replicas starting, down or retiring).

``resworld fleet scale N --state-file F`` changes the number of replicas of the fleet
running with that state file, live. The control channel is a small JSON file beside
the state file (``F.control``: ``{"pid", "serial", "replicas"}``, written whole, read on
every check); the fleet acknowledges the serial in the state file and the command
returns once the state shows N replicas serving and none starting or retiring:

- out: new replicas (``replica-<i>``, the lowest free ``i``) start and join the ring
  only once they answer ``/readyz``; nginx takes the new ring by a graceful reload
  (``nginx -t``, SIGHUP: the listen socket stays open, old workers finish what they hold);
- in: the newest replicas leave the ring first (the same reload), and only once the
  old nginx workers have finished (at most ``drain_timeout_s``) are they stopped (TERM:
  uvicorn finishes its requests).

The ring is nginx's ketama ring: only the sessions whose points the change moves go
to another replica, which loads them from the store on their next frame.

While it runs, the fleet heals what it started:

- a store that exits is restarted on its port (the replicas' ``RESWORLD_STORE_URL``
  stays valid); until then the replicas serve in their degraded mode (memory only);
- a replica that exits, or misses ``liveness_misses`` ``/healthz`` probes in a row (no
  200 within ``liveness_timeout_s``: hung, or SIGSTOPped), is killed, dropped from the
  ring (its sessions move to the next replica, which loads them from the store) and
  restarted on its port; once it answers ``/readyz`` it rejoins the ring;
- a router (nginx master) that exits is restarted on its port with the current ring;
  the workers a KILLed master leaves behind get SIGQUIT first (they finish the requests
  they hold and let go of the listen socket);
- restarts wait ``restart_backoff_s``, doubling with every failure in a row up to
  ``restart_backoff_max_s``; a part that stays up that long starts over at the base.

A store named by ``--store-url`` is not started here and so never restarted: while it
is down the replicas serve degraded until whoever runs it brings it back.

The router's limits follow the replicas' own (:class:`ReplicaLimits`, read from the
``RESWORLD_*`` environment the replicas run with): body size, request deadline, head
and body timeouts, head size, connection caps and Retry-After.

SIGINT and SIGTERM drain the fleet:
SIGQUIT to nginx (requests in progress finish, no new ones reach a replica that is
going away), then the replicas (TERM: uvicorn finishes its requests), then the store;
status 0, the state file removed.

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
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, NoReturn

import httpx

from resworld_fleet.process import ServerProcess, die_with_parent, free_port, port_holders, stop_process
from resworld_fleet.router import MissingProgram, Nginx, RouterConfig, RouterError, deadline_timeouts, find_program, worker_user

# the store URLs the replicas open (service.store: one server, or a cluster); the fleet checks the scheme
# before it starts anything, and the replicas check the rest (tests/service/test_fleet_heals.py keeps the lists equal)
STORE_SCHEMES = tuple(f"{s}://" for s in ("redis", "rediss", "valkey", "valkeys", "unix",
                                          "redis+cluster", "rediss+cluster", "valkey+cluster", "valkeys+cluster"))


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
        request_timeout_s: the replicas' ``request_timeout_s`` (``RESWORLD_REQUEST_TIMEOUT_S``);
            the router's read timeout is this plus ``router_margin_s``.
        router_margin_s: how much later than the deadline the router gives up on a replica.
        liveness_interval_s: how often every serving replica's ``/healthz`` is probed.
        liveness_timeout_s: the deadline of one probe.
        liveness_misses: failed probes in a row after which a replica counts as hung.
        restart_backoff_s: the wait before the first restart of a part that exited.
        restart_backoff_max_s: the longest wait between restarts.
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
    request_timeout_s: float = 30.0
    router_margin_s: float = 5.0
    liveness_interval_s: float = 2.0
    liveness_timeout_s: float = 2.0
    liveness_misses: int = 3
    restart_backoff_s: float = 1.0
    restart_backoff_max_s: float = 30.0

    def __post_init__(self) -> None:
        if not (Path(self.model_dir) / "manifest.json").is_file():
            raise ValueError(f"model_dir: no manifest.json in {self.model_dir} (export a model first: resworld export)")
        if self.replicas < 1:
            raise ValueError(f"replicas must be >= 1, got {self.replicas}")
        if not 0 < self.port < 65536:
            raise ValueError(f"port: {self.port} is not a TCP port")
        if self.store_url is not None and not self.store_url.startswith(STORE_SCHEMES):
            raise ValueError(f"store_url must start with one of {', '.join(STORE_SCHEMES)}, got {self.store_url!r}")
        for name in ("RESWORLD_STORE_URL", "RESWORLD_REPLICA_ID", "RESWORLD_MAX_BODY_BYTES", "RESWORLD_HOST", "RESWORLD_PORT",
                     "RESWORLD_REQUEST_TIMEOUT_S"):
            if name in self.replica_settings:
                raise ValueError(f"replica_settings: {name} is set by the fleet itself")
        for name in ("request_timeout_s", "router_margin_s", "liveness_interval_s", "liveness_timeout_s", "restart_backoff_s",
                     "restart_backoff_max_s", "poll_interval_s", "ready_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.liveness_misses < 1:
            raise ValueError(f"liveness_misses must be >= 1, got {self.liveness_misses}")
        if self.restart_backoff_max_s < self.restart_backoff_s:
            raise ValueError("restart_backoff_max_s must be >= restart_backoff_s")


# service/settings.py's types and bounds of the limits the router mirrors (the fleet does not import the service)
_LIMIT_BOUNDS = {"header_timeout_s": (float, 0, False), "body_timeout_s": (float, 0, False), "keep_alive_timeout_s": (float, 0, False),
                 "max_header_bytes": (int, 1024, True), "max_connections": (int, 1, True), "max_connections_per_client": (int, 0, True),
                 "retry_after_s": (int, 0, True)}  # fmt: skip


@dataclass(frozen=True)
class ReplicaLimits:
    """The replicas' own limits that the router must match (service/settings.py; defaults are the service's).

    ``from_environment`` reads them from the ``RESWORLD_*`` variables the replicas run
    with (this process's environment overlaid by ``replica_settings``), so nginx closes
    a slow head, refuses a large head or caps connections exactly where a replica would.

    Args:
        header_timeout_s: ``RESWORLD_HEADER_TIMEOUT_S``: nginx ``client_header_timeout``.
        body_timeout_s: ``RESWORLD_BODY_TIMEOUT_S``: nginx ``client_body_timeout``.
        keep_alive_timeout_s: ``RESWORLD_KEEP_ALIVE_TIMEOUT_S``: nginx ``keepalive_timeout``.
        max_header_bytes: ``RESWORLD_MAX_HEADER_BYTES``: the router's 431 bound (at least nginx's 2048).
        max_connections: ``RESWORLD_MAX_CONNECTIONS``: the router's cap over all clients.
        max_connections_per_client: ``RESWORLD_MAX_CONNECTIONS_PER_CLIENT``: the router's per-address cap
            and ``max_conns`` per replica (every router connection comes from one address); 0: no cap.
        retry_after_s: ``RESWORLD_RETRY_AFTER_S``: Retry-After of the router's own 503s.
    """

    header_timeout_s: float = 5.0
    body_timeout_s: float = 10.0
    keep_alive_timeout_s: float = 5.0
    max_header_bytes: int = 16 * 1024
    max_connections: int = 2048
    max_connections_per_client: int = 128
    retry_after_s: int = 1

    def __post_init__(self) -> None:
        for name, (kind, low, inclusive) in _LIMIT_BOUNDS.items():
            value = getattr(self, name)
            if not (value >= low if inclusive else value > low):
                raise ValueError(f"RESWORLD_{name.upper()} must be {'>=' if inclusive else '>'} {low}, got {value}")
        if self.max_connections_per_client == 1:
            raise ValueError("RESWORLD_MAX_CONNECTIONS_PER_CLIENT=1: behind the router every connection comes from the router's "
                             "one address, and it needs 2 at least (or 0: no cap)")  # fmt: skip
        if self.max_connections_per_client > self.max_connections:
            raise ValueError("RESWORLD_MAX_CONNECTIONS_PER_CLIENT must be <= RESWORLD_MAX_CONNECTIONS")

    @classmethod
    def from_environment(cls, environ: Mapping[str, str]) -> ReplicaLimits:
        """The limits set in ``environ`` (names case-insensitive, as pydantic-settings reads them); ValueError naming a bad one."""
        upper = {k.upper(): v for k, v in environ.items()}
        values: dict[str, Any] = {}
        for f in fields(cls):
            name = f"RESWORLD_{f.name.upper()}"
            if name not in upper:
                continue
            kind = _LIMIT_BOUNDS[f.name][0]
            try:
                values[f.name] = kind(upper[name])
            except ValueError:
                raise ValueError(f"{name} must be {'a whole number' if kind is int else 'a number'}, got {upper[name]!r}") from None
        return cls(**values)


@dataclass
class Replica:
    id: str
    server: ServerProcess


@dataclass
class Retiring:
    """A replica out of the ring, waiting for the nginx workers that may still talk to it (``workers``) before it stops."""

    replica: Replica
    workers: set[int]
    due: float  # stop it by then whatever the workers do
    stopping: concurrent.futures.Future | None = None


def _is_program(pid: int, binary: str) -> bool:
    """Whether ``pid`` runs ``binary`` (its executable, symlinks resolved)."""
    try:
        return os.path.realpath(f"/proc/{pid}/exe") == os.path.realpath(binary)
    except OSError:
        return False


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie counts as gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


@dataclass
class Backoff:
    """When a part that exited may be restarted: ``base_s``, doubling per failure in a row, at most ``max_s``."""

    base_s: float
    max_s: float
    failures: int = 0
    due: float | None = None  # the earliest restart; None while the part runs
    up_since: float | None = None

    def schedule(self, now: float) -> float:
        """The part is down: set ``due`` and return the wait."""
        self.failures += 1
        self.up_since = None
        delay = min(self.max_s, self.base_s * 2 ** (self.failures - 1))
        self.due = now + delay
        return delay

    def started(self, now: float) -> None:
        self.due = None
        self.up_since = now

    def settle(self, now: float) -> None:
        """The part runs: once it has run ``max_s`` the next failure waits ``base_s`` again."""
        if self.up_since is not None and now - self.up_since >= self.max_s:
            self.failures = 0


class Fleet:
    """Store, replicas and router: ``with Fleet(config) as fleet: fleet.watch(stop_event)``.

    Entering starts the store, then the replicas (in parallel), then the router, and
    writes the state file; leaving stops the router, the replicas and the store, and
    removes the state file. Whatever fails to start is reported as :class:`FleetError`
    (or :class:`resworld_fleet.router.MissingProgram`) after the parts already running stop.

    ``check()`` (what ``watch`` runs every ``poll_interval_s``) restarts a router, a
    store or a replica that exited, replaces a replica that stopped answering
    ``/healthz``, reads the control file and moves the fleet toward its target
    number of replicas (``scale(n)``; see the module docstring).

    Args:
        config: what to run.
        log: where progress and failures are reported (one line per call).
        clock: seconds, for probe intervals and restart backoff (default ``time.monotonic``).
    """

    def __init__(self, config: FleetConfig, log: Callable[[str], None] | None = None, clock: Callable[[], float] = time.monotonic):
        self.config = config
        self.clock = clock
        self.log = log or (lambda line: print(f"resworld fleet: {line}", file=sys.stderr, flush=True))
        # the programs are looked up before anything starts, so a missing one costs nothing
        self._nginx_binary = find_program("nginx", "nginx")
        self._redis_binary = None if config.store_url else find_program("redis-server", "redis-server")
        # what the replicas run with: their limits are the router's
        self.limits = ReplicaLimits.from_environment({**os.environ, **config.replica_settings})
        self._tmp = tempfile.TemporaryDirectory(prefix="resworld-fleet-")
        self.workdir = Path(self._tmp.name)
        self.store: RedisProcess | None = None
        self.store_url = config.store_url
        self.replicas: list[Replica] = []  # serving: in the ring
        self.router: Nginx | None = None
        self._order: list[str] = []  # every replica id, in ring order
        self._down: dict[str, Replica] = {}  # exited or killed, waiting for their restart
        self._starting: dict[str, tuple[Replica, concurrent.futures.Future]] = {}
        self._retiring: list[Retiring] = []
        self._backoff = {name: Backoff(config.restart_backoff_s, config.restart_backoff_max_s) for name in ("store", "router")}
        self._misses: dict[str, int] = {}
        self._next_probe = 0.0
        self._router_workers: set[int] = set()
        self._reloading: set[int] = set()  # the workers the last reload retired, while they finish
        self.target = config.replicas
        self._base_settings: dict[str, str] = {}
        state = config.state_file
        self.control_file = None if state is None else Path(state).with_name(Path(state).name + ".control")
        self._control: dict[str, Any] = {"serial": None, "target": self.target, "error": None}
        # probes, waits for /readyz and retired replicas' stops (the processes start from the watching thread);
        # threads are made only when needed, so the bound is generous
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=64, thread_name_prefix="fleet")

    # ----------------------------------------------------------------- start

    def __enter__(self) -> Fleet:
        try:
            self._start()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _start(self) -> None:
        if self.control_file is not None:
            self.control_file.unlink(missing_ok=True)  # a stale one must not scale the new fleet
        if self._redis_binary is not None:
            self.store = RedisProcess(self.workdir / "store", self._redis_binary).__enter__()
            self.store_url = self.store.url
            self.log(f"store: redis-server {self.store.url} (pid {self.store.pid}, nothing persisted)")
        else:
            self.log(f"store: {self.store_url} (not started here)")
        self._start_replicas()
        router = Nginx(self.router_config(tuple(self._address(r) for r in self.replicas)), self._nginx_binary)
        self.router = router.__enter__()
        self._router_workers = router.workers()
        self.log(f"router: nginx {router.url} (pid {router.pid}, config and logs in {router.config.prefix})")
        self.write_state()

    def router_config(self, replicas: tuple[str, ...]) -> RouterConfig:
        """The router in front of ``replicas``: its limits and proxy timeouts are the replicas' (``self.limits``, the deadline)."""
        c, lim = self.config, self.limits
        per_client = lim.max_connections_per_client
        return RouterConfig(
            replicas=replicas,
            port=c.port,
            host=c.host,
            prefix=self.workdir / "router",
            max_body_bytes=c.max_body_bytes,
            header_timeout_s=lim.header_timeout_s,
            body_timeout_s=lim.body_timeout_s,
            keepalive_timeout_s=lim.keep_alive_timeout_s,
            max_header_bytes=max(2048, lim.max_header_bytes),  # nginx needs two buffers of 1 KiB at least
            max_connections=lim.max_connections,
            max_connections_per_client=per_client or lim.max_connections,
            # a replica admits per_client connections from the router's one address: never open more; the idle pool stays under it
            replica_max_connections=per_client or None,
            keepalive=min(32, per_client - 1) if per_client else 32,
            # the replica closes an idle connection after keep_alive_timeout_s: nginx lets go of it first
            upstream_keepalive_timeout_s=0.8 * lim.keep_alive_timeout_s,
            retry_after_s=lim.retry_after_s,
            user=worker_user(),
            **deadline_timeouts(c.request_timeout_s, c.router_margin_s),
        )

    def _new_replica(self, replica_id: str) -> Replica:
        """A replica not yet started, with its backoff and probe counters (a member of the fleet from now on)."""
        c = self.config
        settings = {**self._base_settings, "RESWORLD_REPLICA_ID": replica_id}
        if replica_id not in self._order:
            self._order.append(replica_id)
            self._order.sort(key=_index)
        self._backoff[replica_id] = Backoff(c.restart_backoff_s, c.restart_backoff_max_s)
        self._misses[replica_id] = 0
        return Replica(replica_id, ServerProcess(c.model_dir, settings, ready_timeout_s=c.ready_timeout_s))

    def _start_replicas(self) -> None:
        c = self.config
        self._base_settings = {
            "RESWORLD_STORE_URL": self.store_url or "",
            "RESWORLD_MAX_BODY_BYTES": str(c.max_body_bytes),
            "RESWORLD_REQUEST_TIMEOUT_S": f"{c.request_timeout_s:g}",
            **c.replica_settings,
        }
        for i in range(c.replicas):
            self.replicas.append(self._new_replica(f"replica-{i}"))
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
        """What the state file holds: router, store and the serving replicas with pids; the supervisor and its scaling."""
        assert self.router is not None, "fleet not started"
        return {
            "router": {"url": self.router.url, "pid": self.router.pid},
            "store": {"url": self.store_url, "pid": self.store.pid if self.store else None},
            "replicas": [{"id": r.id, "url": r.server.url, "pid": r.server.pid} for r in self.replicas],
            "supervisor": {"pid": os.getpid()},
            "control": str(self.control_file) if self.control_file is not None else None,
            "target": self.target,
            "starting": sorted(self._starting, key=_index),
            "down": sorted(self._down, key=_index),
            "retiring": [e.replica.id for e in self._retiring],
            "scale": dict(self._control, settled=self.settled()),
        }

    def settled(self) -> bool:
        """The target number of replicas serves, none is starting, down or on its way out, and the router's old workers are gone."""
        return len(self.replicas) == self.target and not (self._starting or self._down or self._retiring or self._reloading)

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
        """One look at the children: restart what exited, replace what hangs, follow the control file toward the target."""
        assert self.router is not None, "fleet not started"
        now = self.clock()
        changed = self._check_router(now)
        changed = self._check_store(now) or changed
        changed = self._read_control() or changed
        for replica in [r for r in self.replicas if r.server.process.poll() is not None]:
            self._take_down(replica, now, f"exited with {replica.server.process.returncode}")
            changed = True
        changed = self._probe(now) or changed
        changed = self._finish_starts(now) or changed
        self._restart_due(now)
        leaving = self._converge()
        if changed or leaving:
            old_workers = self._publish()
            # they leave once the workers that could still send them a request are gone (a reload's old workers finish first)
            due = now + self.router.config.drain_timeout_s + 5.0
            self._retiring += [Retiring(replica, old_workers, due) for replica in leaving]
        reloaded = bool(self._reloading) and not any(_alive(pid) for pid in self._reloading)
        if reloaded:
            self._reloading = set()
        if self._retire(now) or reloaded:
            self.write_state()

    # ----------------------------------------------------------------- scaling

    def scale(self, replicas: int) -> None:
        """Aim for ``replicas`` serving replicas; ``check()`` starts or retires them (see the module docstring)."""
        if replicas < 1:
            raise ValueError(f"replicas must be >= 1, got {replicas}")
        if replicas != self.target:
            self.log(f"scale: {self.target} -> {replicas} replicas")
        self.target = replicas

    def _read_control(self) -> bool:
        """Take a new target from the control file (``{"pid", "serial", "replicas"}``); True when it named a new serial."""
        if self.control_file is None:
            return False
        try:
            request = json.loads(self.control_file.read_text())
        except FileNotFoundError:
            return False
        except (OSError, json.JSONDecodeError) as exc:  # written whole (rename), so this is someone else's file
            self.log(f"control file {self.control_file} unreadable: {exc}")
            return False
        serial = request.get("serial") if isinstance(request, dict) else None
        if serial is None or serial == self._control["serial"] or request.get("pid") != os.getpid():
            return False
        self._control = {"serial": serial, "target": request.get("replicas"), "error": None}
        try:
            replicas = request.get("replicas")
            if not isinstance(replicas, int) or isinstance(replicas, bool):
                raise ValueError(f"replicas must be a whole number, got {replicas!r}")
            self.scale(replicas)
        except ValueError as exc:
            self._control["error"] = str(exc)
            self.log(f"control file {self.control_file}: {exc}")
        return True

    def _members(self) -> list[Replica]:
        """Every replica of the fleet that is not on its way out: serving, starting or down."""
        return [*self.replicas, *(r for r, _ in self._starting.values()), *self._down.values()]

    def _converge(self) -> list[Replica]:
        """Start replicas up to the target, take the newest out down to it; returns those that left the ring."""
        members = self._members()
        leaving: list[Replica] = []
        busy = {r.id for r in members} | {e.replica.id for e in self._retiring}
        for _ in range(self.target - len(members)):
            replica_id = next(f"replica-{i}" for i in range(len(busy) + 1) if f"replica-{i}" not in busy)
            busy.add(replica_id)
            replica = self._new_replica(replica_id)
            replica.server.start()  # from this thread, like every child: it dies with the supervisor
            self._starting[replica_id] = (replica, self._pool.submit(replica.server.wait_ready))
            self.log(f"scale: {replica_id} starting on {replica.server.url} (pid {replica.server.pid}); it joins the ring once ready")
        for replica in sorted(members, key=lambda r: _index(r.id))[self.target :]:
            if replica.id in self._down:
                del self._down[replica.id]
                self.log(f"scale: {replica.id} (down) is not restarted")
            elif replica.id in self._starting:
                del self._starting[replica.id]
                self._retiring.append(Retiring(replica, set(), self.clock()))
                self.log(f"scale: {replica.id} (still starting) is stopped")
            else:
                self.replicas.remove(replica)
                leaving.append(replica)
                self.log(f"scale: {replica.id} leaves the ring; it stops once the router's old workers are done with it")
            self._order.remove(replica.id)
        return leaving

    def _retire(self, now: float) -> bool:
        """Stop the replicas out of the ring whose router workers are gone; True when one has stopped."""
        stopped = False
        for entry in list(self._retiring):
            if entry.stopping is None:
                if now < entry.due and any(_alive(pid) for pid in entry.workers):
                    continue
                # TERM: uvicorn finishes what it holds; from a pool thread, as it may take stop_timeout_s
                entry.stopping = self._pool.submit(entry.replica.server.__exit__, None, None, None)
            elif entry.stopping.done():
                self._retiring.remove(entry)
                self.log(f"scale: {entry.replica.id} (pid {entry.replica.server.pid}) stopped")
                stopped = True
        return stopped

    # ----------------------------------------------------------------- healing

    def _check_router(self, now: float) -> bool:
        """Restart a router (nginx master) that exited, on its port with the current ring; True when it came back."""
        router, backoff = self.router, self._backoff["router"]
        if router.alive():
            backoff.settle(now)
            self._router_workers = router.workers() or self._router_workers
            return False
        if backoff.due is None:
            delay = backoff.schedule(now)
            # a KILLed master leaves its workers serving and holding the port: QUIT is their graceful stop. Those
            # of a reload the last check did not see yet are found by the listen socket they hold
            holders = {p for p in port_holders(router.config.port) or set() if _is_program(p, self._nginx_binary)}
            orphans = sorted(p for p in self._router_workers | holders if _alive(p))
            for pid in orphans:
                try:
                    os.kill(pid, signal.SIGQUIT)
                except OSError:
                    pass
            self.log(
                f"router (nginx pid {router.pid}) exited with {router.process.returncode}"
                + (f"; its workers {', '.join(map(str, orphans))} drain and stop" if orphans else "")
                + f"; restart in {delay:g} s. Its error log:\n{router.error_log_tail() or '(none)'}"
            )
            return False
        if now < backoff.due:
            return False
        ring = tuple(self._address(r) for r in self.replicas) or router.config.replicas
        restarted = Nginx(self.router_config(ring), self._nginx_binary)
        try:
            restarted.__enter__()
        except RouterError as exc:
            self.log(f"router did not restart: {exc}; next try in {backoff.schedule(now):g} s")
            return False
        router.__exit__(None, None, None)  # closes what the old process left open
        self.router = restarted
        self._router_workers = restarted.workers()
        backoff.started(now)
        self.log(f"router: nginx {restarted.url} restarted (pid {restarted.pid})")
        return True

    def _check_store(self, now: float) -> bool:
        """Restart a store that exited, on its port; True when it came back."""
        store, backoff = self.store, self._backoff["store"]
        if store is None:
            return False
        if store.alive():
            backoff.settle(now)
            return False
        if backoff.due is None:
            delay = backoff.schedule(now)
            self.log(
                f"store (redis-server pid {store.pid}) exited with {store.process.returncode}; the replicas serve "
                f"without it (degraded) until it is back; restart in {delay:g} s. Its log:\n{store.log_tail() or '(none)'}"
            )
            return False
        if now < backoff.due:
            return False
        try:
            store.__enter__()  # the same port: every replica's RESWORLD_STORE_URL still names it
        except FleetError as exc:
            self.log(f"store did not restart: {exc}; next try in {backoff.schedule(now):g} s")
            return False
        backoff.started(now)
        self.log(f"store: redis-server {store.url} restarted (pid {store.pid}, with nothing persisted: the replicas write back what it lacks)")
        return True

    def _take_down(self, replica: Replica, now: float, why: str) -> None:
        """Drop ``replica`` (exited or killed) from the ring and schedule its restart."""
        process = replica.server.process
        if process.poll() is None:
            process.kill()
            process.wait(10)
        output = replica.server.log_tail() or "(none)"
        replica.server.__exit__(None, None, None)
        self.replicas.remove(replica)
        self._down[replica.id] = replica
        delay = self._backoff[replica.id].schedule(now)
        self.log(f"{replica.id} (pid {replica.server.pid}) {why}; its sessions move to the other replicas; restart in {delay:g} s. Its last output:\n{output}")

    def _probe(self, now: float) -> bool:
        """Probe every serving replica's ``/healthz`` (in parallel); kill those that missed too many in a row."""
        c = self.config
        if now < self._next_probe or not self.replicas:
            return False
        self._next_probe = now + c.liveness_interval_s
        futures = {r.id: self._pool.submit(self._healthy, r) for r in self.replicas}
        hung = []
        for replica in list(self.replicas):
            if futures[replica.id].result():
                self._misses[replica.id] = 0
                self._backoff[replica.id].settle(now)
                continue
            self._misses[replica.id] += 1
            if self._misses[replica.id] >= c.liveness_misses:
                hung.append(replica)
        for replica in hung:
            # SIGKILL: a stopped or wedged process does not act on TERM
            why = f"missed {c.liveness_misses} liveness probes in a row (/healthz within {c.liveness_timeout_s:g} s): killed"
            self._take_down(replica, now, why)
        return bool(hung)

    def _healthy(self, replica: Replica) -> bool:
        try:
            return httpx.get(replica.server.url + "/healthz", timeout=self.config.liveness_timeout_s).status_code == 200
        except httpx.HTTPError:
            return False

    def _restart_due(self, now: float) -> None:
        """Start the replicas whose backoff has passed, on their old ports (from this thread: they die with it)."""
        c = self.config
        for replica_id, old in list(self._down.items()):
            backoff = self._backoff[replica_id]
            if now < backoff.due:
                continue
            del self._down[replica_id]
            replica = Replica(replica_id, ServerProcess(c.model_dir, old.server.settings, ready_timeout_s=c.ready_timeout_s, port=old.server.port))
            replica.server.start()
            self._starting[replica_id] = (replica, self._pool.submit(replica.server.wait_ready))
            self.log(f"{replica_id}: restarting on {replica.server.url} (pid {replica.server.pid}, failure {backoff.failures} in a row)")

    def _finish_starts(self, now: float) -> bool:
        """Put restarted replicas that answer ``/readyz`` back into the ring; True when one came back."""
        back = False
        for replica_id, (replica, future) in list(self._starting.items()):
            if not future.done():
                continue
            del self._starting[replica_id]
            try:
                future.result()
            except Exception as exc:  # wait_ready stopped it already
                self._down[replica_id] = replica
                self.log(f"{replica_id} did not restart: {exc}; next try in {self._backoff[replica_id].schedule(now):g} s")
                continue
            self._backoff[replica_id].started(now)
            self._misses[replica_id] = 0
            self.replicas.append(replica)
            self.replicas.sort(key=lambda r: self._order.index(r.id))
            again = "ready again" if self._backoff[replica_id].failures else "ready, in the ring"
            self.log(f"{replica_id}: {replica.server.url} {again} (pid {replica.server.pid})")
            back = True
        return back

    def _publish(self) -> set[int]:
        """Give the router the serving replicas as its ring, and write the state file; returns the workers the reload retires."""
        assert self.router is not None, "fleet not started"
        ring = tuple(self._address(r) for r in self.replicas)
        old_workers: set[int] = set()
        if not ring:
            # nginx needs one upstream at least: the old ring stays, nginx answers 503 until a replica is back
            self.log("no replica is serving; the router answers 503 until one is back")
        elif not self.router.alive():
            pass  # its restart takes the ring of the moment
        elif ring != self.router.config.replicas:
            old_workers = self.router.workers()
            self._reloading |= old_workers
            try:
                self.router.reload(ring)
            except RouterError as exc:
                raise FleetError(f"router did not take the new ring: {exc}") from exc
            self.log(f"router: ring now {', '.join(r.id for r in self.replicas)}")
        self.write_state()
        return old_workers

    def watch(self, stop: threading.Event) -> None:
        """Check the children every ``poll_interval_s`` until ``stop`` is set."""
        while not stop.wait(self.config.poll_interval_s):
            self.check()

    # ----------------------------------------------------------------- stop

    def __exit__(self, *exc) -> None:
        # drain: the router first (no new requests; those in progress finish), then the replicas
        if self.router is not None:
            self.router.__exit__(None, None, None)
        for replica, future in self._starting.values():
            if replica.server.process.poll() is None:
                replica.server.process.terminate()  # its wait for /readyz then ends and stops it
            concurrent.futures.wait([future], timeout=replica.server.stop_timeout_s)
            replica.server.__exit__(None, None, None)
        self._starting.clear()
        for replica in self.replicas:
            replica.server.__exit__(None, None, None)
        for entry in self._retiring:
            if entry.stopping is not None:
                concurrent.futures.wait([entry.stopping], timeout=entry.replica.server.stop_timeout_s + 5)
            entry.replica.server.__exit__(None, None, None)
        self._retiring.clear()
        if self.store is not None:
            self.store.__exit__(None, None, None)
        self._pool.shutdown(wait=False)
        if self.config.state_file is not None:
            Path(self.config.state_file).unlink(missing_ok=True)
        if self.control_file is not None:
            self.control_file.unlink(missing_ok=True)
        self._tmp.cleanup()


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    actions = parser.add_subparsers(dest="action", metavar="{scale}", help="without one: start a fleet (the options below)")
    scale = actions.add_parser(
        "scale", help="change the number of replicas of a running fleet, live",
        description="Change the number of replicas of the fleet that runs with this state file, live: new replicas join "
        "the ring once ready, removed ones leave it before they drain and stop (nginx reloads gracefully). Returns once "
        "the fleet serves N replicas.",
    )  # fmt: skip
    scale.add_argument("replicas", type=int, metavar="N", help="the number of replicas to run (>= 1)")
    scale.add_argument("--state-file", type=Path, required=True, help="the --state-file the fleet was started with")
    scale.add_argument("--timeout-s", type=float, default=300.0, help="how long to wait for the fleet to settle (default 300)")

    parser.add_argument("--model-dir", type=Path, default=None, help="exported model directory every replica serves (required)")
    parser.add_argument("--replicas", type=int, default=2, help="number of `resworld serve` processes (default 2)")
    parser.add_argument("--port", type=int, default=8000, help="the router's port (default 8000)")
    parser.add_argument("--host", default="127.0.0.1", help="the router's bind address (default 127.0.0.1)")
    parser.add_argument(
        "--store-url", default=None,
        help="a running Redis/Valkey (redis://host:port/db) shared by the replicas; the fleet neither starts nor restarts it "
        "(if it goes down the replicas serve degraded until it is back). Default: start a private redis-server, restarted if it dies",
    )  # fmt: skip
    parser.add_argument("--state-file", type=Path, default=None,
                        help="write router, store and replica urls and pids here as JSON once ready; also what `resworld fleet scale` needs")
    parser.add_argument("--liveness-interval-s", type=float, default=2.0, help="seconds between /healthz probes of every replica (default 2)")
    parser.add_argument("--liveness-timeout-s", type=float, default=2.0, help="deadline of one probe, seconds (default 2)")
    parser.add_argument("--liveness-misses", type=int, default=3, help="failed probes in a row after which a replica is replaced (default 3)")
    parser.epilog = (
        "Replicas take every other setting from RESWORLD_* environment variables (docs/api.md); the router's limits "
        "(body and head size, timeouts, connection caps) follow the same variables. "
        "Needs nginx and redis-server: apt-get update && apt-get install -y nginx redis-server. See docs/deploy.md."
    )


def _index(replica_id: str) -> int:
    """``replica-<i>`` -> i: the ring's order, and which replicas a scale-in takes (the highest)."""
    return int(replica_id.rsplit("-", 1)[1])


def _raise_stopped(signum: int, frame: Any) -> None:
    # one signal is enough: ignore the next ones so they cannot cut the shutdown short
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise Stopped(signal.Signals(signum).name)


def read_state(path: Path) -> dict[str, Any]:
    """The state file of the fleet running with it; FleetError naming what is wrong when there is none."""
    try:
        state = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise FleetError(f"no running fleet at {path}: the file does not exist (a fleet writes it once ready: resworld fleet --state-file {path})") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise FleetError(f"no running fleet at {path}: not a fleet state file ({exc})") from None
    pid = state.get("supervisor", {}).get("pid") if isinstance(state, dict) else None
    if not isinstance(pid, int) or not state.get("control"):
        raise FleetError(f"no running fleet at {path}: not the state file of a fleet that can be scaled (no supervisor pid or control file)")
    if not _alive(pid):
        raise FleetError(f"no running fleet at {path}: its supervisor (pid {pid}) is not running; the file is left from an earlier fleet")
    return state


def scale_fleet(state_file: Path, replicas: int, timeout_s: float = 300.0, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Ask the fleet running with ``state_file`` for ``replicas`` replicas; the state once it serves that many.

    Raises:
        ValueError: ``replicas`` < 1.
        FleetError: no fleet runs with that state file, it refused the request, it
            exited, or it did not settle within ``timeout_s``.
    """
    if replicas < 1:
        raise ValueError(f"replicas must be >= 1, got {replicas}")
    state = read_state(state_file)
    pid, control = state["supervisor"]["pid"], Path(state["control"])
    serial = time.time_ns()
    tmp = control.with_name(control.name + ".tmp")
    tmp.write_text(json.dumps({"pid": pid, "serial": serial, "replicas": replicas}) + "\n")
    tmp.replace(control)  # the fleet never reads half a request
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            state = json.loads(Path(state_file).read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            state = {}
        ack = state.get("scale", {})
        if ack.get("serial") == serial:
            if ack.get("error"):
                raise FleetError(f"the fleet at {state_file} refused: {ack['error']}")
            if ack.get("settled") and len(state["replicas"]) == replicas:
                return state
        if not _alive(pid):
            raise FleetError(f"the fleet at {state_file} (supervisor pid {pid}) exited before it served {replicas} replicas")
        if time.monotonic() > deadline:
            waiting = ", ".join(f"{k}: {', '.join(state.get(k) or []) or '-'}" for k in ("starting", "down", "retiring"))
            raise FleetError(f"the fleet at {state_file} did not settle at {replicas} replicas within {timeout_s:g} s ({waiting})")
        time.sleep(0.1)  # the fleet rewrites the file at every change; this polls another process


def _run_scale(args: argparse.Namespace) -> int:
    try:
        state = scale_fleet(args.state_file, args.replicas, args.timeout_s)
    except (ValueError, FleetError) as exc:
        print(f"resworld fleet scale: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, ValueError) or "no running fleet" in str(exc) else 1
    ids = ", ".join(r["id"] for r in state["replicas"])
    print(f"resworld fleet scale: {len(state['replicas'])} replicas serving behind {state['router']['url']}: {ids}", file=sys.stderr)
    return 0


def run(args: argparse.Namespace) -> int:
    if getattr(args, "action", None) == "scale":
        return _run_scale(args)
    if args.model_dir is None:
        print("resworld fleet: --model-dir is required to start a fleet (or: resworld fleet scale N --state-file F)", file=sys.stderr)
        return 2
    # replicas inherit this environment (RESWORLD_* settings included); the router's
    # body limit and proxy timeouts follow theirs
    raw_max_body = os.environ.get("RESWORLD_MAX_BODY_BYTES", str(64 * 1024 * 1024))
    if not raw_max_body.isdigit():
        print(f"resworld fleet: RESWORLD_MAX_BODY_BYTES must be a whole number of bytes, got {raw_max_body!r}", file=sys.stderr)
        return 2
    raw_deadline = os.environ.get("RESWORLD_REQUEST_TIMEOUT_S", "30")
    try:
        request_timeout_s = float(raw_deadline)
    except ValueError:
        print(f"resworld fleet: RESWORLD_REQUEST_TIMEOUT_S must be a number of seconds, got {raw_deadline!r}", file=sys.stderr)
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
            request_timeout_s=request_timeout_s,
            liveness_interval_s=args.liveness_interval_s,
            liveness_timeout_s=args.liveness_timeout_s,
            liveness_misses=args.liveness_misses,
        )
    except ValueError as exc:
        print(f"resworld fleet: {exc}", file=sys.stderr)
        return 2
    try:
        fleet = Fleet(config)
    except (MissingProgram, ValueError) as exc:  # ValueError: a RESWORLD_* limit the replicas would refuse too
        print(f"resworld fleet: {exc}", file=sys.stderr)
        return 2
    previous = {sig: signal.signal(sig, _raise_stopped) for sig in (signal.SIGINT, signal.SIGTERM)}
    stop = threading.Event()  # never set: a signal ends the watch by raising Stopped
    try:
        with fleet:
            fleet.log(f"ready: {len(fleet.replicas)} replicas behind {fleet.router.url}" + (f"; state in {config.state_file}" if config.state_file else ""))
            fleet.watch(stop)
    except Stopped as exc:
        print(f"resworld fleet: {exc} received; stopped router, replicas and store", file=sys.stderr, flush=True)
        return 0
    except (FleetError, RouterError) as exc:
        print(f"resworld fleet: {exc}", file=sys.stderr)
        return 1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
