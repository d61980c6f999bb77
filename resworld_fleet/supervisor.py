"""``resworld fleet``: a history store, N replicas and a session router on one machine.

What runs (all children of this process, all on loopback, all stopped with it):

- **store**: ``redis-server`` on a free port with no persistence (``--save ''
  --appendonly no``, its working directory a temporary one), unless ``--store-url``
  names a store that already runs;
- **replicas**: N ``resworld serve`` processes (:class:`resworld_fleet.process.ServerProcess`),
  each with ``RESWORLD_STORE_URL`` and its own ``RESWORLD_REPLICA_ID``;
- **router**: nginx hashing each session onto one replica (:mod:`resworld_fleet.router`).

Once every replica answers ``/readyz`` the state file (``--state-file``) is written:
``{"router": {"url", "pid"}, "store": {"url", "pid"}, "replicas": [{"id", "url", "pid"}]}``
(``replicas``: those serving now).

While it runs, the fleet heals what it started:

- a store that exits is restarted on its port (the replicas' ``RESWORLD_STORE_URL``
  stays valid); until then the replicas serve in their degraded mode (memory only);
- a replica that exits, or misses ``liveness_misses`` ``/healthz`` probes in a row (no
  200 within ``liveness_timeout_s``: hung, or SIGSTOPped), is killed, dropped from the
  ring (its sessions move to the next replica, which loads them from the store) and
  restarted on its port; once it answers ``/readyz`` it rejoins the ring;
- restarts wait ``restart_backoff_s``, doubling with every failure in a row up to
  ``restart_backoff_max_s``; a part that stays up that long starts over at the base.

Only a router that exits stops the fleet (status 1). SIGINT and SIGTERM drain it:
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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

import httpx

from resworld_fleet.process import ServerProcess, die_with_parent, free_port, stop_process
from resworld_fleet.router import MissingProgram, Nginx, RouterConfig, RouterError, deadline_timeouts, find_program, worker_user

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


@dataclass
class Replica:
    id: str
    server: ServerProcess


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

    ``check()`` (what ``watch`` runs every ``poll_interval_s``) restarts a store or a
    replica that exited and replaces a replica that stopped answering ``/healthz``
    (see the module docstring).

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
        self._tmp = tempfile.TemporaryDirectory(prefix="resworld-fleet-")
        self.workdir = Path(self._tmp.name)
        self.store: RedisProcess | None = None
        self.store_url = config.store_url
        self.replicas: list[Replica] = []  # serving: in the ring
        self.router: Nginx | None = None
        self._order: list[str] = []  # every replica id, in ring order
        self._down: dict[str, Replica] = {}  # exited or killed, waiting for their restart
        self._starting: dict[str, tuple[Replica, concurrent.futures.Future]] = {}
        self._backoff = {"store": Backoff(config.restart_backoff_s, config.restart_backoff_max_s)}
        self._misses: dict[str, int] = {}
        self._next_probe = 0.0
        # probes and restarted replicas' waits for /readyz (the processes start from the watching thread)
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=2 * config.replicas + 1, thread_name_prefix="fleet")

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
        router = Nginx(self.router_config(tuple(self._address(r) for r in self.replicas)), self._nginx_binary)
        self.router = router.__enter__()
        self.log(f"router: nginx {router.url} (pid {router.pid}, config and logs in {router.config.prefix})")
        self.write_state()

    def router_config(self, replicas: tuple[str, ...]) -> RouterConfig:
        """The router in front of ``replicas``: its proxy timeouts follow the replicas' request deadline."""
        c = self.config
        return RouterConfig(
            replicas=replicas,
            port=c.port,
            host=c.host,
            prefix=self.workdir / "router",
            max_body_bytes=c.max_body_bytes,
            user=worker_user(),
            **deadline_timeouts(c.request_timeout_s, c.router_margin_s),
        )

    def _start_replicas(self) -> None:
        c = self.config
        base = {
            "RESWORLD_STORE_URL": self.store_url or "",
            "RESWORLD_MAX_BODY_BYTES": str(c.max_body_bytes),
            "RESWORLD_REQUEST_TIMEOUT_S": f"{c.request_timeout_s:g}",
            **c.replica_settings,
        }
        for i in range(c.replicas):
            replica_id = f"replica-{i}"
            settings = {**base, "RESWORLD_REPLICA_ID": replica_id}
            self.replicas.append(Replica(replica_id, ServerProcess(c.model_dir, settings, ready_timeout_s=c.ready_timeout_s)))
            self._order.append(replica_id)
            self._backoff[replica_id] = Backoff(c.restart_backoff_s, c.restart_backoff_max_s)
            self._misses[replica_id] = 0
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
        """One look at the children: restart what exited, replace what hangs; FleetError when the router exited."""
        assert self.router is not None, "fleet not started"
        if not self.router.alive():
            raise FleetError(f"router (nginx pid {self.router.pid}) exited with {self.router.process.returncode}: {self.router.error_log_tail()}")
        now = self.clock()
        changed = self._check_store(now)
        for replica in [r for r in self.replicas if r.server.process.poll() is not None]:
            self._take_down(replica, now, f"exited with {replica.server.process.returncode}")
            changed = True
        changed = self._probe(now) or changed
        changed = self._finish_starts(now) or changed
        self._restart_due(now)
        if changed:
            self._publish()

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
        self.log(f"store: redis-server {store.url} restarted (pid {store.pid}, empty: the replicas write their sessions back)")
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
            self.log(f"{replica_id}: {replica.server.url} ready again (pid {replica.server.pid})")
            back = True
        return back

    def _publish(self) -> None:
        """Give the router the serving replicas as its ring, and write the state file."""
        assert self.router is not None, "fleet not started"
        ring = tuple(self._address(r) for r in self.replicas)
        if not ring:
            # nginx needs one upstream at least: the old ring stays, nginx answers 503 until a replica is back
            self.log("no replica is serving; the router answers 503 until one is back")
        elif ring != self.router.config.replicas:
            try:
                self.router.reload(ring)
            except RouterError as exc:
                raise FleetError(f"router did not take the new ring: {exc}") from exc
            self.log(f"router: ring now {', '.join(r.id for r in self.replicas)}")
        self.write_state()

    def watch(self, stop: threading.Event) -> None:
        """Check the children every ``poll_interval_s`` until ``stop`` is set or the router exits."""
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
        if self.store is not None:
            self.store.__exit__(None, None, None)
        self._pool.shutdown(wait=False)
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
    parser.add_argument("--liveness-interval-s", type=float, default=2.0, help="seconds between /healthz probes of every replica (default 2)")
    parser.add_argument("--liveness-timeout-s", type=float, default=2.0, help="deadline of one probe, seconds (default 2)")
    parser.add_argument("--liveness-misses", type=int, default=3, help="failed probes in a row after which a replica is replaced (default 3)")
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
