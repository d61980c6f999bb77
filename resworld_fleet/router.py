"""The session router of a fleet: an nginx config that hashes each session onto one replica.

``nginx_conf(RouterConfig(...))`` returns the text of a self-contained ``nginx.conf``:
every path nginx writes (pid, logs, request-body and proxy temp files) lies inside
the config's ``prefix`` directory, nginx stays in the foreground (``daemon off``), and
nothing of the system's ``/etc/nginx`` is read. :class:`Nginx` runs one such router
as a child process (``nginx -p PREFIX -c PREFIX/nginx.conf``).

Routing follows nginx's own consistent hashing (``hash $key consistent``, a ketama
ring): the key is data each request already carries, in this order

1. the session id path segment of ``/v1/sessions/{id}`` and ``/v1/sessions/{id}/...``
   (what the service itself acts on, so it wins over a header that disagrees);
2. the ``X-Session-Id`` header (what clients add to ``POST /v1/plan``: nginx does not
   read bodies);
3. the ``session_id`` query parameter (browsers cannot set websocket headers), taken
   as sent: the ring hashes ``a%3Ab`` and ``a:b`` apart, so clients send ids unescaped
   (every character a session id may hold is legal in a query);
4. otherwise nginx's per-request ``$request_id``: a request that concerns no one
   session (``/v1/model``, ``/healthz``, a multi-session batch) goes to any replica.

A replica that refuses connections, times out or answers 502/503 is skipped and the
request goes on to the next replica on the ring; ``POST`` is retried too
(``non_idempotent``) because the service treats a re-sent frame as an idempotent
replay. Request bodies are buffered by nginx (what makes the retry possible) up to
the service's ``max_body_bytes``. When no replica answers, the router replies with
the service's error envelope (503 + Retry-After), not an nginx HTML page.

Only the standard library and `resworld_fleet.process` (standard library and httpx) are imported here: no torch.
"""

from __future__ import annotations

import grp
import hashlib
import json
import math
import os
import pwd
import re
import shutil
import signal
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NoReturn

from resworld_fleet.process import die_with_parent, stop_process

UPSTREAM = "resworld_replicas"
_ADDRESS = re.compile(r"(?P<host>[A-Za-z0-9.-]+|\[[0-9A-Fa-f:]+\]):(?P<port>[0-9]{1,5})\Z")
# Debian keeps nginx and redis-server in /usr/sbin and /usr/bin; /usr/sbin is not on every user's PATH
_SYSTEM_DIRS = ("/usr/sbin", "/usr/local/sbin", "/usr/bin", "/usr/local/bin")


class MissingProgram(RuntimeError):
    """A system program the fleet needs (nginx, redis-server) is not installed."""


class RouterError(RuntimeError):
    """nginx rejected the config, or did not start, reload or stop as asked."""


def find_program(name: str, package: str) -> str:
    """The absolute path of ``name`` (PATH first, then the Debian system directories).

    Raises:
        MissingProgram: naming the ``apt-get`` line that installs it.
    """
    found = shutil.which(name) or shutil.which(name, path=os.pathsep.join(_SYSTEM_DIRS))
    if found is None:
        raise MissingProgram(f"{name} not found on PATH or in {', '.join(_SYSTEM_DIRS)}; install it with: apt-get update && apt-get install -y {package}")
    return found


def worker_user() -> tuple[str, str] | None:
    """The ``user`` nginx workers switch to: ``nobody`` and its group when running as root, else None.

    Only a root master can switch users (nginx warns about the directive otherwise),
    and Debian's ``nobody`` belongs to ``nogroup``, which nginx would not guess.
    """
    if os.geteuid() != 0:
        return None
    nobody = pwd.getpwnam("nobody")
    return nobody.pw_name, grp.getgrgid(nobody.pw_gid).gr_name


@dataclass(frozen=True)
class RouterConfig:
    """Everything the generated ``nginx.conf`` depends on.

    Args:
        replicas: upstream addresses ``host:port``, in ring order (the ring itself
            depends only on the set).
        port: the port the router listens on.
        prefix: directory that holds the config, pid file, logs and temp files.
        host: the address the router binds.
        max_body_bytes: largest request body; the service's ``max_body_bytes``.
        connect_timeout_s: how long a connection to one replica may take before the next is tried.
        read_timeout_s: longest wait for an HTTP reply: the service's ``request_timeout_s`` plus a
            margin (:func:`deadline_timeouts`). A replica bounds its own waits by that deadline, so
            only a hung one runs past it, and its request then goes to the next replica on the ring.
        stream_timeout_s: idle time after which a websocket through the router is closed.
        retry_timeout_s: how long one request may spend going from replica to replica; longer
            than ``connect_timeout_s + read_timeout_s``, else a request that timed out on a hung
            replica would never be passed on.
        max_fails: failed attempts within ``fail_timeout_s`` after which a replica is left
            out of the ring for ``fail_timeout_s`` (whole seconds: nginx takes no less).
        fail_timeout_s: see ``max_fails``.
        retry_after_s: Retry-After of the router's own 503 (no replica answered).
        worker_processes: nginx worker processes.
        worker_connections: connections per worker (clients and replicas together).
        keepalive: idle connections to the replicas each worker keeps open.
        header_timeout_s: a client's request head must arrive within this (``client_header_timeout``:
            closed without a reply); the service's ``header_timeout_s``.
        body_timeout_s: longest pause between two reads of a request body (``client_body_timeout``:
            closed without a reply); nginx has no whole-body deadline, the replica's ``body_timeout_s`` is one.
        keepalive_timeout_s: idle time of a client connection between requests.
        upstream_keepalive_timeout_s: idle time after which nginx closes a pooled connection to a replica
            (the upstream ``keepalive_timeout``); under the replicas' own ``keep_alive_timeout_s``, so nginx
            never sends a request on a connection the replica is closing (nginx's default, 60 s, would).
        max_header_bytes: a request head over this gets 431 with the service's envelope
            (``large_client_header_buffers 2 max_header_bytes/2``: one header line at most half of it).
        max_connections_per_client: connections with a request in progress per client address
            (``limit_conn`` on ``$binary_remote_addr``); beyond: 503 with the envelope.
        max_connections: connections with a request in progress, all clients; beyond: 503.
        replica_max_connections: connections nginx opens to one replica (``max_conns``); keep it at or
            under the replicas' ``max_connections_per_client``, as they see every router connection
            coming from the router's one address. None leaves it out.
        user: user and group the workers run as (``worker_user()``); None leaves it out.
        drain_timeout_s: on a graceful stop (SIGQUIT), how long requests in progress may go on
            (``worker_shutdown_timeout``: open websockets are closed after it).
    """

    replicas: tuple[str, ...]
    port: int
    prefix: Path
    host: str = "127.0.0.1"
    max_body_bytes: int = 64 * 1024 * 1024
    connect_timeout_s: float = 2.0
    read_timeout_s: float = 35.0
    stream_timeout_s: float = 3600.0
    retry_timeout_s: float = 75.0
    max_fails: int = 1
    fail_timeout_s: float = 5.0
    retry_after_s: int = 1
    worker_processes: int = 1
    worker_connections: int = 1024
    keepalive: int = 32
    header_timeout_s: float = 5.0
    body_timeout_s: float = 10.0
    keepalive_timeout_s: float = 5.0
    upstream_keepalive_timeout_s: float = 4.0
    max_header_bytes: int = 16 * 1024
    max_connections_per_client: int = 128
    max_connections: int = 2048
    replica_max_connections: int | None = 128
    user: tuple[str, str] | None = None
    drain_timeout_s: float = 10.0

    def __post_init__(self) -> None:
        if not self.replicas:
            raise ValueError("replicas: at least one upstream address is needed")
        for address in self.replicas:
            match = _ADDRESS.match(address)
            if match is None or not 0 < int(match["port"]) < 65536:
                raise ValueError(f"replicas: {address!r} is not host:port")
        if len(set(self.replicas)) != len(self.replicas):
            raise ValueError(f"replicas: duplicate addresses in {list(self.replicas)}")
        if not 0 < self.port < 65536:
            raise ValueError(f"port: {self.port} is not a TCP port")
        for name in ("max_body_bytes", "max_fails", "worker_processes", "worker_connections", "keepalive",
                     "max_connections_per_client", "max_connections"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("connect_timeout_s", "read_timeout_s", "stream_timeout_s", "retry_timeout_s", "fail_timeout_s",
                     "header_timeout_s", "body_timeout_s", "keepalive_timeout_s", "upstream_keepalive_timeout_s", "drain_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.retry_timeout_s > self.connect_timeout_s + self.read_timeout_s:
            raise ValueError(
                f"retry_timeout_s ({self.retry_timeout_s:g}) must exceed connect_timeout_s + read_timeout_s "
                f"({self.connect_timeout_s + self.read_timeout_s:g}): a request that timed out on a hung replica would not be passed on"
            )
        if self.max_header_bytes < 2048:
            raise ValueError(f"max_header_bytes must be >= 2048, got {self.max_header_bytes}")
        if self.replica_max_connections is not None and self.replica_max_connections <= self.keepalive:
            # idle pooled connections count against max_conns too: a pool this large would starve new requests
            raise ValueError("replica_max_connections must be > keepalive")
        if not Path(self.prefix).is_absolute():
            raise ValueError(f"prefix must be an absolute path, got {self.prefix}")

    @property
    def conf_path(self) -> Path:
        return Path(self.prefix) / "nginx.conf"

    @property
    def pid_path(self) -> Path:
        return Path(self.prefix) / "nginx.pid"

    @property
    def error_log(self) -> Path:
        return Path(self.prefix) / "logs" / "error.log"

    @property
    def access_log(self) -> Path:
        return Path(self.prefix) / "logs" / "access.log"

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"


def deadline_timeouts(request_timeout_s: float, margin_s: float = 5.0, connect_timeout_s: float = 2.0) -> dict[str, float]:
    """``read_timeout_s`` and ``retry_timeout_s`` of a router in front of replicas with this ``request_timeout_s``.

    A replica answers every request within its deadline (an error envelope at worst), so
    a reply later than deadline + ``margin_s`` means the replica hangs: nginx gives up on
    it and passes the request to the next replica on the ring, which has a whole deadline
    of its own (hence the retry budget of two attempts).
    """
    read = request_timeout_s + margin_s
    return {"connect_timeout_s": connect_timeout_s, "read_timeout_s": read, "retry_timeout_s": 2 * (connect_timeout_s + read)}


def _ms(seconds: float) -> str:
    return f"{max(1, round(seconds * 1000))}ms"


def _no_replica_body() -> str:
    """The service's error envelope (service/errors.py) for "no replica answered"."""
    envelope = {"error": {"code": "no_replica", "message": "no replica of the service answered; retry later", "field": None}}
    return json.dumps(envelope)


def _too_large_body(max_body_bytes: int) -> str:
    envelope = {"error": {"code": "payload_too_large", "message": f"body over the limit of {max_body_bytes} bytes", "field": None}}
    return json.dumps(envelope)


def _envelope(code: str, message: str) -> str:
    return json.dumps({"error": {"code": code, "message": message, "field": None}})


def nginx_conf(config: RouterConfig) -> str:
    """The ``nginx.conf`` text of a router in front of ``config.replicas`` (see the module docstring)."""
    prefix = Path(config.prefix)
    temp = prefix / "temp"
    max_conns = f" max_conns={config.replica_max_connections}" if config.replica_max_connections is not None else ""
    servers = "\n".join(
        f"        server {address} max_fails={config.max_fails} fail_timeout={max(1, math.ceil(config.fail_timeout_s))}s{max_conns};"
        for address in config.replicas
    )
    header_too_large = _envelope("header_too_large", f"the request head exceeds {config.max_header_bytes} bytes")
    bad_request = _envelope("bad_request", "the request is not valid HTTP/1.1 (Content-Length with Transfer-Encoding included)")
    too_many = _envelope("too_many_connections", "the router holds its limit of connections; retry later")
    user = f"user {config.user[0]} {config.user[1]};\n" if config.user else ""
    listen = f"[{config.host}]:{config.port}" if ":" in config.host else f"{config.host}:{config.port}"
    ring = hashlib.sha256("\n".join(sorted(config.replicas)).encode()).hexdigest()[:16]
    # every proxy_set_header sits at server level: a location that set one would inherit none
    return f"""\
# ResWorld session router, generated by resworld_fleet/router.py (`resworld fleet`); regenerate rather than edit.
# ring {ring}: {len(config.replicas)} replicas
{user}daemon off;
master_process on;
worker_processes {config.worker_processes};
pid {config.pid_path};
error_log {config.error_log} warn;
worker_shutdown_timeout {_ms(config.drain_timeout_s)};

events {{
    worker_connections {config.worker_connections};
}}

http {{
    server_tokens off;
    default_type application/octet-stream;
    client_body_temp_path {temp / "client_body"};
    proxy_temp_path {temp / "proxy"};
    fastcgi_temp_path {temp / "fastcgi"};
    uwsgi_temp_path {temp / "uwsgi"};
    scgi_temp_path {temp / "scgi"};

    log_format resworld '$remote_addr [$time_iso8601] "$request" $status $body_bytes_sent '
                        'rt=$request_time key=$resworld_session_key upstream=$upstream_addr '
                        'upstream_status=$upstream_status request_id=$resworld_request_id';
    access_log {config.access_log} resworld;

    # --- slow and hostile clients (docs/api.md, "Slow and hostile clients"): bounded here before a replica sees them
    client_header_timeout {_ms(config.header_timeout_s)};
    client_body_timeout {_ms(config.body_timeout_s)};
    keepalive_timeout {_ms(config.keepalive_timeout_s)};
    client_header_buffer_size 1k;
    large_client_header_buffers 2 {config.max_header_bytes // 2};
    limit_conn_zone $binary_remote_addr zone=resworld_per_client:10m;
    limit_conn_zone $server_port zone=resworld_all:1m;
    limit_conn_status 503;
    limit_conn_log_level warn;

    # --- the routing key: path segment, else X-Session-Id, else ?session_id=, else any replica
    map $uri $resworld_path_session {{
        "~^/v1/sessions/([^/]+)" $1;
        default "";
    }}
    map $arg_session_id $resworld_query_or_any {{
        "" $request_id;
        default $arg_session_id;
    }}
    map $http_x_session_id $resworld_header_or_query {{
        "" $resworld_query_or_any;
        default $http_x_session_id;
    }}
    map $resworld_path_session $resworld_session_key {{
        "" $resworld_header_or_query;
        default $resworld_path_session;
    }}

    # one request id from the router to the replica's log lines
    map $http_x_request_id $resworld_request_id {{
        "" $request_id;
        default $http_x_request_id;
    }}
    # websocket upgrade; an empty Connection header keeps plain requests on the upstream keepalive pool
    map $http_upgrade $resworld_connection {{
        "" "";
        default upgrade;
    }}

    upstream {UPSTREAM} {{
        hash $resworld_session_key consistent;
{servers}
        keepalive {config.keepalive};
        keepalive_timeout {_ms(config.upstream_keepalive_timeout_s)};
    }}

    server {{
        listen {listen};
        client_max_body_size {config.max_body_bytes};
        client_body_buffer_size 1m;
        limit_conn resworld_per_client {config.max_connections_per_client};
        limit_conn resworld_all {config.max_connections};

        proxy_http_version 1.1;
        proxy_set_header Host $http_host;
        proxy_set_header Upgrade $http_upgrade;
        proxy_set_header Connection $resworld_connection;
        proxy_set_header X-Request-ID $resworld_request_id;
        proxy_set_header X-Forwarded-For $proxy_add_x_forwarded_for;
        proxy_set_header X-Forwarded-Proto $scheme;
        proxy_request_buffering on;
        proxy_connect_timeout {_ms(config.connect_timeout_s)};
        proxy_send_timeout {_ms(config.read_timeout_s)};
        proxy_read_timeout {_ms(config.read_timeout_s)};
        proxy_next_upstream error timeout http_502 http_503 non_idempotent;
        proxy_next_upstream_tries {len(config.replicas)};
        proxy_next_upstream_timeout {_ms(config.retry_timeout_s)};

        error_page 502 504 =503 @no_replica;
        error_page 413 @too_large;
        error_page 494 =431 @header_too_large;
        error_page 400 @bad_request;
        error_page 503 @too_many_connections;

        # a session's websockets (/v1/sessions/{{id}}/stream and any later ones): long idle reads
        location ~ ^/v1/sessions/[^/]+/[^/]+$ {{
            proxy_pass http://{UPSTREAM};
            proxy_send_timeout {_ms(config.stream_timeout_s)};
            proxy_read_timeout {_ms(config.stream_timeout_s)};
        }}

        location / {{
            proxy_pass http://{UPSTREAM};
        }}

        location @no_replica {{
            default_type application/json;
            add_header Retry-After {config.retry_after_s} always;
            return 503 '{_no_replica_body()}';
        }}

        location @header_too_large {{
            default_type application/json;
            return 431 '{header_too_large}';
        }}

        location @bad_request {{
            default_type application/json;
            return 400 '{bad_request}';
        }}

        location @too_many_connections {{
            default_type application/json;
            add_header Retry-After {config.retry_after_s} always;
            return 503 '{too_many}';
        }}

        location @too_large {{
            default_type application/json;
            return 413 '{_too_large_body(config.max_body_bytes)}';
        }}
    }}
}}
"""


class Nginx:
    """One router process: ``with Nginx(config) as router: router.url``.

    Entering writes the config, checks it (``nginx -t``), starts nginx in the
    foreground and returns once the listen port accepts connections; leaving drains
    it: SIGQUIT (nginx's graceful shutdown: no new connections, requests in progress
    finish, at most ``drain_timeout_s``), then TERM and KILL if it has not exited.
    ``reload(replicas)`` swaps the ring of a running router.

    Args:
        config: the router to run; its ``prefix`` directory is created if missing.
        binary: the nginx executable (default: :func:`find_program`).
        ready_timeout_s: how long start-up may take.
        stop_timeout_s: how long nginx may take to exit after the drain before it is terminated.
    """

    def __init__(self, config: RouterConfig, binary: str | None = None, *, ready_timeout_s: float = 30.0, stop_timeout_s: float = 10.0):
        self.config = config
        self.binary = binary or find_program("nginx", "nginx")
        self.ready_timeout_s = ready_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.process: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return self.config.url

    @property
    def pid(self) -> int:
        assert self.process is not None, "router not started"
        return self.process.pid

    def _args(self, *extra: str) -> list[str]:
        c = self.config
        return [self.binary, "-p", f"{c.prefix}/", "-c", str(c.conf_path), "-e", str(c.error_log), *extra]

    def write(self, config: RouterConfig | None = None) -> Path:
        """Write ``config`` (default: this router's) to the prefix and check it with ``nginx -t``."""
        config = config or self.config
        prefix = Path(config.prefix)
        for sub in ("logs", "temp"):
            (prefix / sub).mkdir(parents=True, exist_ok=True)
        if config.user is not None:
            # workers (nobody) must reach the temp dirs nginx creates and chowns for them
            for path in (prefix, prefix / "temp"):
                path.chmod(path.stat().st_mode | 0o111)
        config.conf_path.write_text(nginx_conf(config))
        check = subprocess.run(self._args("-t", "-q"), capture_output=True, text=True, timeout=30)
        if check.returncode != 0:
            raise RouterError(f"nginx rejected {config.conf_path}: {(check.stderr or check.stdout).strip()}")
        return config.conf_path

    def __enter__(self) -> Nginx:
        self.write()
        # stderr to a file: nothing reads a pipe while nginx runs, and a full pipe would block it
        self._stderr_file = open(self.config.error_log.with_name("stderr.log"), "wb")
        # TERM when the launcher dies: nginx's fast shutdown, which also stops its workers (a KILLed master would orphan them)
        self.process = subprocess.Popen(
            self._args(), stdout=subprocess.DEVNULL, stderr=self._stderr_file, preexec_fn=die_with_parent(signal.SIGTERM)
        )
        deadline = time.monotonic() + self.ready_timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                self._fail(f"nginx exited with {self.process.returncode}: {self._stderr()}")
            try:
                with socket.create_connection((self.config.host, self.config.port), timeout=1.0):
                    return self
            except OSError:
                time.sleep(0.05)
        self._fail(f"nginx not listening on {self.url} after {self.ready_timeout_s:g} s: {self.error_log_tail()}")

    def reload(self, replicas: tuple[str, ...]) -> None:
        """Replace the ring by ``replicas`` (``nginx -t`` first, then SIGHUP to the master).

        nginx starts workers with the new ring and lets the old ones finish what they
        hold (open websockets stay on their replicas).
        """
        assert self.process is not None and self.process.poll() is None, "router not running"
        config = RouterConfig(**{**self.config.__dict__, "replicas": tuple(replicas)})
        self.write(config)
        self.config = config
        os.kill(self.process.pid, signal.SIGHUP)

    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def workers(self) -> set[int]:
        """Pids of the master's worker processes now (empty once it exited, or where /proc cannot tell).

        After a reload the old workers stay until they have finished what they hold; a
        KILLed master leaves its workers running, still holding the listen socket.
        """
        if not self.alive():
            return set()
        try:
            return {int(p) for p in Path(f"/proc/{self.pid}/task/{self.pid}/children").read_text().split()}
        except OSError:
            return set()

    def error_log_tail(self, chars: int = 2000) -> str:
        try:
            return self.config.error_log.read_text(errors="replace")[-chars:]
        except FileNotFoundError:
            return ""

    def _stderr(self) -> str:
        stderr = self.config.error_log.with_name("stderr.log").read_text(errors="replace")
        return (stderr + self.error_log_tail()).strip()

    def __exit__(self, *exc) -> None:
        if self.process is None:
            return
        if self.process.poll() is None:
            # QUIT, not TERM: TERM is nginx's fast shutdown, which cuts the requests in progress
            os.kill(self.process.pid, signal.SIGQUIT)
            try:
                self.process.wait(self.config.drain_timeout_s + self.stop_timeout_s)
            except subprocess.TimeoutExpired:
                stop_process(self.process, self.stop_timeout_s)  # TERM is the fast shutdown, workers included
        self._stderr_file.close()

    def _fail(self, message: str) -> NoReturn:
        self.__exit__(None, None, None)
        raise RouterError(message)
