"""Where session history lives between requests: this process, or Redis/Valkey shared by replicas.

One small interface, :class:`HistoryStore`, with two implementations picked by
configuration (``store_url``): :class:`LocalHistoryStore` (the default: the process's
own memory, nothing else to run) and :class:`RedisHistoryStore` (``redis://...``, also
Valkey; one server, or a cluster with ``redis+cluster://...``). A store answers three
questions and takes two writes: which copy of a session it holds
(:meth:`HistoryStore.head`: the copy's :class:`service.sessions.Stamp`, and the
tombstone of a deleted one), the history of that copy, a commit of a new copy against
the one the writer read (so that of two replicas racing on one session exactly one
commits a step: :class:`StoreConflict`), and a delete that leaves a tombstone.
What a replica makes of the answers (adopt, keep, repair, drop) is
:mod:`service.replication`'s conflict policy.

What a store holds per session is what the replica caches (``docs/deploy.md``,
"Store layout"): every cached frame as the engine's own lossless blob
(:meth:`service.types.CachedFrame.to_bytes`), and the session's metadata (counters,
dropped counts, the replay window). Keys carry the model hash, so a replica never
reads another model's features, and the session id as a Redis Cluster hash tag, so all of
a session's keys live in one slot and its commit script runs on one node.
"""

from __future__ import annotations

import abc
import asyncio
import hashlib
import json
import secrets
import threading
import time
from dataclasses import dataclass
from typing import Any

from service.types import CachedFrame
from service.sessions import History, Replay, Stamp


class StoreError(Exception):
    """The store could not be reached or answered garbage (the service degrades, never 5xx)."""


class StoreConflict(Exception):
    """The store does not hold the copy ``expected`` the writer read (another writer came first); it holds ``current``."""

    def __init__(self, session_id: str, expected: Stamp | None, current: Stamp | None):
        super().__init__(f"session {session_id!r} is at {current}, not {expected}")
        self.session_id, self.expected, self.current = session_id, expected, current


@dataclass(frozen=True)
class Stored:
    """A session as a store holds it."""

    history: History
    stamp: Stamp


@dataclass(frozen=True)
class Head:
    """What a store says about a session without loading it.

    ``stamp``: the copy it holds (None: none). ``tombstone``: the newest lineage a
    ``DELETE`` removed within the last session TTL (None: no deletion known); a copy of
    that lineage or an older one was deleted, not lost.
    """

    stamp: Stamp | None
    tombstone: str | None = None


@dataclass(frozen=True)
class Listed:
    """A session as a store lists it: no history loaded, only what its metadata says."""

    session_id: str
    last_timestamp: float | None
    history_length: int


class HistoryStore(abc.ABC):
    """Session history outside a request: the interface every implementation passes the same tests for.

    ``shared``: other processes see what this one commits (a replica that evicts its hot
    copy must then *not* delete the session here; with an unshared store the hot copy is
    all there is).
    """

    kind: str
    shared: bool

    @abc.abstractmethod
    async def head(self, session_id: str) -> Head:
        """Which copy of the session the store holds, and the tombstone of a deleted one (one round trip)."""

    @abc.abstractmethod
    async def load(self, session_id: str) -> Stored | None:
        """The session's history and stamp, None when absent."""

    @abc.abstractmethod
    async def commit(self, session_id: str, expected: Stamp | None, old: History, new: History, stamp: Stamp) -> None:
        """Replace the copy ``expected`` (None: no copy) by ``new``, stamped ``stamp``.

        ``old`` is the history the caller read at ``expected`` (frames it shares with
        ``new`` are not sent again); pass ``History()`` to send every frame (a replica
        putting its whole copy back). Raises :class:`StoreConflict` when the store does
        not hold ``expected``, and changes nothing then.
        """

    @abc.abstractmethod
    async def delete(self, session_id: str, lineage: str | None = None) -> bool:
        """Drop the session and leave a tombstone (session TTL) naming the newest lineage deleted:
        the stored copy's, or ``lineage`` (the caller's copy) when newer. True when the store had a copy."""

    def released(self, session_id: str) -> None:
        """This process dropped its hot copy (evicted or deleted). An unshared store drops the
        session with it (it was the only copy); a shared one keeps it for other replicas."""

    @abc.abstractmethod
    async def sessions(self, limit: int) -> tuple[list[Listed], bool]:
        """The sessions the store holds, at most ``limit`` of them, and whether it holds more."""

    async def ping(self) -> None:
        """Raise :class:`StoreError` unless the store answers."""

    async def epoch(self) -> str:
        """The store's epoch: an id written at its first use, so a store that restarted empty has a new one."""
        return "local"

    async def close(self) -> None:
        """Release connections."""


class LocalHistoryStore(HistoryStore):
    """The process's own memory (the default). Holds the same immutable ``History`` values as the
    replica's hot copy, so it costs references, not bytes."""

    kind = "local"
    shared = False

    def __init__(self) -> None:
        self._sessions: dict[str, Stored] = {}
        self._tombstones: dict[str, str] = {}  # no TTL: a process's own memory never outlives its sessions much

    def __len__(self) -> int:
        return len(self._sessions)

    async def head(self, session_id: str) -> Head:
        stored = self._sessions.get(session_id)
        return Head(None if stored is None else stored.stamp, self._tombstones.get(session_id))

    async def load(self, session_id: str) -> Stored | None:
        return self._sessions.get(session_id)

    async def commit(self, session_id: str, expected: Stamp | None, old: History, new: History, stamp: Stamp) -> None:
        current = self._sessions.get(session_id)
        if (None if current is None else current.stamp) != expected:
            raise StoreConflict(session_id, expected, None if current is None else current.stamp)
        self._sessions[session_id] = Stored(new, stamp)

    async def delete(self, session_id: str, lineage: str | None = None) -> bool:
        stored = self._sessions.pop(session_id, None)
        gone = max((x for x in (lineage, stored and stored.stamp.lineage, self._tombstones.get(session_id)) if x), default=None)
        if gone is not None:
            self._tombstones[session_id] = gone
        return stored is not None

    async def sessions(self, limit: int) -> tuple[list[Listed], bool]:
        listed = [Listed(sid, stored.history.last_timestamp, len(stored.history.entries)) for sid, stored in self._sessions.items()]
        return listed[:limit], len(listed) > limit

    def released(self, session_id: str) -> None:
        self._sessions.pop(session_id, None)
        self._tombstones.pop(session_id, None)


# ----------------------------------------------------------------------------- Redis / Valkey

# One commit is one round trip: a pipeline of plain SETs of the new frames' blobs (each
# under a key with a fresh token, so a writer that loses never overwrites anything a
# reader can see) and this script, which runs alone on the server: check that the
# stored copy is the one the writer read (lineage and version; none at all: ''), keep
# or delete the stored frames, refresh the TTLs, replace the metadata; on a lost race
# it deletes the blobs just written. Blobs go through SET, not through the script's
# arguments: copying a 256 KiB argument into Lua and out again cost 0.8 ms.
# KEYS: meta, then the new blobs' keys. ARGV: expected lineage ('' for no copy),
# expected version, ttl ms, the frames as JSON [[timestamp, new key or ""], ...] (oldest
# first), the new lineage, the new version, then the metadata as field, value pairs.
# On a cluster every key the scripts touch (the declared ones and the frame keys the
# metadata lists) carries the session's hash tag: one slot, so one node runs it whole.
_COMMIT = """
local current = redis.call('HMGET', KEYS[1], 'lineage', 'version')
local lineage, version = current[1] or '', tonumber(current[2] or '0')
if lineage ~= ARGV[1] or (lineage ~= '' and version ~= tonumber(ARGV[2])) then
  for i = 2, #KEYS do redis.call('DEL', KEYS[i]) end
  return {0, lineage, version}
end
local ttl = tonumber(ARGV[3])
local old = {}
local stored = redis.call('HGET', KEYS[1], 'frames')
if stored then
  for _, f in ipairs(cjson.decode(stored)) do old[f[1]] = f[2] end
end
local frames, keep = {}, {}
for i, f in ipairs(cjson.decode(ARGV[4])) do
  local key = f[2]
  if key == '' then key = old[f[1]] end
  if not key then return redis.error_reply('the stored history lacks frame ' .. f[1]) end
  keep[key] = true
  redis.call('PEXPIRE', key, ttl)
  frames[i] = {f[1], key}
end
for _, key in pairs(old) do
  if not keep[key] then redis.call('DEL', key) end
end
redis.call('DEL', KEYS[1])
for at = 7, #ARGV - 1, 2 do redis.call('HSET', KEYS[1], ARGV[at], ARGV[at + 1]) end
redis.call('HSET', KEYS[1], 'frames', cjson.encode(frames), 'lineage', ARGV[5], 'version', ARGV[6])
redis.call('PEXPIRE', KEYS[1], ttl)
return {1, ARGV[5], tonumber(ARGV[6])}
"""

# A delete: the metadata and every frame it lists go; the tombstone (KEYS[2]) keeps the
# newest lineage ever deleted (stored copy's, the caller's ARGV[1], an earlier
# tombstone's), for one session TTL (ARGV[2] ms): long enough for every replica's hot
# copy of it to be used (and dropped) or to expire. Lineages sort by their birth time.
_DELETE = """
local lineage = redis.call('HGET', KEYS[1], 'lineage') or ''
local stored = redis.call('HGET', KEYS[1], 'frames')
if stored then
  for _, f in ipairs(cjson.decode(stored)) do redis.call('DEL', f[2]) end
end
local removed = redis.call('DEL', KEYS[1])
local gone = ARGV[1]
if lineage > gone then gone = lineage end
local prior = redis.call('GET', KEYS[2]) or ''
if prior > gone then gone = prior end
if gone ~= '' then redis.call('SET', KEYS[2], gone, 'PX', tonumber(ARGV[2])) end
return removed
"""


# script -> its SHA1, the name EVALSHA calls it by (computed here: loading it with SCRIPT LOAD
# would need every master of a cluster up, even for a session whose master is)
_SHA = {script: hashlib.sha1(script.encode()).hexdigest() for script in (_COMMIT, _DELETE)}

NODE_SCHEMES = ("redis", "rediss", "valkey", "valkeys", "unix")
CLUSTER_SCHEMES = ("redis+cluster", "rediss+cluster", "valkey+cluster", "valkeys+cluster")
STORE_URL_FORMS = (
    "redis://host:port/db (also rediss://, unix:///path/to.sock, valkey://) for one server, "
    "redis+cluster://host:port[,host:port...] (also rediss+cluster://, valkey+cluster://) for a cluster"
)


@dataclass(frozen=True)
class ClusterAddress:
    """A cluster store URL taken apart: ``redis+cluster://[user[:password]@]host:port[,host:port...][/0]``.

    ``nodes``: the startup nodes, (host, port); any one that answers tells the client
    the rest (masters, replicas, slot map). ``tls``: a ``rediss+`` / ``valkeys+`` scheme.
    """

    nodes: tuple[tuple[str, int], ...]
    tls: bool = False
    username: str | None = None
    password: str | None = None


def is_cluster_url(url: str) -> bool:
    return url.split("://", 1)[0].lower() in CLUSTER_SCHEMES


def parse_cluster_url(url: str) -> ClusterAddress:
    """The parts of a cluster URL; ValueError naming what is wrong (the credentials are never quoted)."""
    from urllib.parse import unquote

    scheme, sep, rest = url.partition("://")
    if scheme.lower() not in CLUSTER_SCHEMES or not sep:
        raise ValueError(f"store_url: a cluster URL starts with one of {', '.join(s + '://' for s in CLUSTER_SCHEMES)}")
    if "?" in rest or "#" in rest:
        raise ValueError("store_url: a cluster URL takes no query or fragment (redis+cluster://host:port[,host:port...])")
    userinfo, _, rest = rest.rpartition("@")
    hosts, _, db = rest.partition("/")
    if db not in ("", "0"):
        raise ValueError(f"store_url: a cluster has one database, 0, not {db!r}: drop the /{db}")
    nodes = []
    for node in hosts.split(","):
        if node.startswith("["):  # [IPv6]:port
            host, bracket, port = node[1:].partition("]")
            if not bracket or not port.startswith(":"):
                raise ValueError(f"store_url: cluster node {node!r} is not [address]:port")
            port = port[1:]
        else:
            host, _, port = node.rpartition(":")
        if not host or not port:
            raise ValueError(f"store_url: cluster node {node!r} is not host:port (every node needs both)")
        if not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"store_url: cluster node {node!r} has no TCP port (1 to 65535) after the colon")
        nodes.append((host, int(port)))
    username, _, password = userinfo.partition(":")
    return ClusterAddress(
        nodes=tuple(nodes),
        tls=scheme.lower().startswith(("rediss", "valkeys")),
        username=unquote(username) or None,
        password=unquote(password) or None,
    )


def check_store_url(url: str | None) -> None:
    """ValueError unless ``url`` names a store :func:`open_store` opens (None and ``local``: this process)."""
    if url is None or url == "local":
        return
    if is_cluster_url(url):
        parse_cluster_url(url)
    elif url.split("://", 1)[0].lower() not in NODE_SCHEMES or "://" not in url:
        raise ValueError(f"store_url: use {STORE_URL_FORMS}, or leave it unset; got {url.split('://', 1)[0]!r}")


def frame_key(prefix: str, timestamp: float, token: str) -> str:
    return f"{prefix}:f:{timestamp!r}:{token}"


def stored_frames(meta: dict[str, str]) -> list[tuple[str, str]]:
    """The (timestamp, key) pairs the metadata lists, oldest first (Lua's cjson writes an empty list as {})."""
    frames = json.loads(meta.get("frames") or "[]")
    return [(t, k) for t, k in frames] if isinstance(frames, list) else []


def encode_meta(history: History) -> dict[str, str]:
    """The metadata fields of a session (everything but the frame blobs and their keys)."""
    return {
        "frames_seen": str(history.frames_seen),
        "resets": str(history.resets),
        "dropped": json.dumps(list(history.dropped)),
        "replays": json.dumps([[r.timestamp, r.digest, r.result.model_dump_json()] for r in history.replays]),
    }


def decode_history(meta: dict[str, str], blobs: list[bytes | None]) -> History:
    """The inverse of :func:`encode_meta` plus the frames' blobs (in :func:`stored_frames` order).

    A frame whose blob is gone (evicted under ``maxmemory``, expired ahead of its metadata)
    is left out: the session's history is the frames the store still has, which the
    planner treats as any gap in the history (stand-ins, reported in the reply), and the
    copy's stamp is unchanged, so the next commit against it replaces the whole copy. A
    missing frame is not a store failure: every other session goes on being read.
    """
    from service.schemas import FrameResult

    entries, dropped, gone = [], [], 0
    for blob, count in zip(blobs, json.loads(meta["dropped"]), strict=True):
        if blob is None:  # counted as dropped before the next frame that is still there
            gone += count + 1
            continue
        entries.append(CachedFrame.from_bytes(blob))
        dropped.append(count + gone)
        gone = 0
    replays = tuple(Replay(float(t), d, FrameResult.model_validate_json(r)) for t, d, r in json.loads(meta["replays"]))
    return History(
        entries=tuple(entries),
        frames_seen=int(meta["frames_seen"]),
        resets=int(meta["resets"]),
        dropped=tuple(dropped),
        replays=replays,
    )


class RedisHistoryStore(HistoryStore):
    """Redis or Valkey through redis-py (hiredis parser): one server (``redis://host:port/db``) or a
    cluster (``redis+cluster://host:port[,host:port...]``, through redis-py's ``RedisCluster``).

    Commands run on redis-py's blocking client, one worker thread hop per call
    (``asyncio.to_thread``), not on its asyncio client: writing a 256 KiB frame blob
    through the asyncio client took 0.82 ms (its transport drains the write over several
    loop iterations), through the blocking one 0.17 ms, measured side by side on
    loopback; the difference is 3 % of a tiny frame, more than half the write-through budget.

    Keys: ``resworld:<model hash>:{<session id>}:meta`` (a hash: lineage, version,
    counters, the cached frames' timestamps and keys, dropped counts, the replay window),
    ``...:f:<timestamp>:<token>`` (one frame's blob) and ``...:deleted`` (the tombstone: the
    newest lineage a ``DELETE`` removed). Every key has the session TTL, refreshed by
    each commit, so the store forgets idle sessions by itself. ``{<session id>}`` is a
    Redis Cluster hash tag (a session id holds no braces): every key of a session hashes
    to one slot, so on a cluster a commit's pipeline and script go to the one master that
    owns the slot, and the script (version check, writes, TTLs, metadata, tombstone) stays
    atomic there. ``resworld:<model hash>:epoch`` (no tag) is one key in one slot: while
    its master is down and not yet replaced, the sweeper's epoch read fails as a store
    that is down does (the replica backs off); the promoted replica holds the same epoch.

    A cluster client never retries a command itself (``Retry`` with 0 retries): a commit
    whose reply a failing master lost may have run, and sending it again would make the
    writer lose the race to itself. The error is a :class:`StoreError` (the service
    degrades), and the connection error has the client fetch a fresh slot map, so once a
    replica is promoted the next command goes to it.

    Args:
        url: a ``redis://``, ``rediss://`` or ``unix://`` URL, or ``redis+cluster://`` /
            ``rediss+cluster://`` with one or more startup nodes (:func:`parse_cluster_url`).
        model_hash: the served model's hash (part of every key).
        ttl_s: how long an idle session's keys live.
        timeout_s: per-command socket timeout; a slower store counts as down.
    """

    kind = "redis"
    shared = True

    def __init__(self, url: str, model_hash: str, ttl_s: float, timeout_s: float = 0.5):
        import redis

        assert "{" not in model_hash and "}" not in model_hash, f"model hash {model_hash!r} would break the keys' hash tag"
        self.url = url
        self.ttl_ms = max(1, int(ttl_s * 1000))
        self.prefix = f"resworld:{model_hash}"
        self.cluster = parse_cluster_url(url) if is_cluster_url(url) else None
        self._errors = (redis.RedisError, redis.exceptions.RedisClusterException, OSError)
        self._timeout_s = timeout_s
        self._client: Any = None
        self._connecting = threading.Lock()
        if self.cluster is None:
            self._client = redis.Redis.from_url(
                url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s, retry_on_timeout=False, health_check_interval=0
            )

    def _redis(self) -> Any:
        """The client (worker thread). A cluster's is made at first use: making one asks a node for the
        slot map, and a store that is down must not fail start-up."""
        if self._client is None:
            from redis.backoff import NoBackoff
            from redis.cluster import ClusterNode, RedisCluster
            from redis.retry import Retry

            assert self.cluster is not None, "a single server's client is made in __init__"
            with self._connecting:
                if self._client is None:
                    self._client = RedisCluster(
                        startup_nodes=[ClusterNode(host, port) for host, port in self.cluster.nodes],
                        require_full_coverage=False,  # a shard that is down fails its own sessions only
                        retry=Retry(NoBackoff(), 0),
                        ssl=self.cluster.tls,
                        username=self.cluster.username,
                        password=self.cluster.password,
                        socket_timeout=self._timeout_s,
                        socket_connect_timeout=self._timeout_s,
                        health_check_interval=0,
                    )
        return self._client

    def _key(self, session_id: str) -> str:
        # {session id} is a Redis Cluster hash tag: all of a session's keys share one slot
        return f"{self.prefix}:{{{session_id}}}"

    async def _call(self, what: str, fn: Any, *args: Any, **kwargs: Any) -> Any:
        try:
            return await asyncio.to_thread(fn, *args, **kwargs)
        except self._errors as exc:
            raise StoreError(f"store {what} failed: {type(exc).__name__}: {exc}") from None

    async def ping(self) -> None:
        await self._call("ping", lambda: self._redis().ping())

    async def epoch(self) -> str:
        return (await self._call("read", self._run_epoch)).decode()

    def _run_epoch(self) -> bytes:
        """One round trip (worker thread): the epoch key set if absent (the first replica's token wins), then read."""
        pipe = self._redis().pipeline(transaction=False)
        pipe.set(self.prefix + ":epoch", secrets.token_hex(8), nx=True)
        pipe.get(self.prefix + ":epoch")
        return pipe.execute()[1]

    async def head(self, session_id: str) -> Head:
        key = self._key(session_id)
        lineage, version, tombstone = await self._call("read", self._run_head, key)
        stamp = None if lineage is None or version is None else Stamp(lineage.decode(), int(version))
        return Head(stamp, None if tombstone is None else tombstone.decode())

    def _run_head(self, key: str) -> list[Any]:
        """One round trip (worker thread): the copy's lineage and version, and the tombstone."""
        pipe = self._redis().pipeline(transaction=False)
        pipe.hmget(key + ":meta", "lineage", "version")
        pipe.get(key + ":deleted")
        (lineage, version), tombstone = pipe.execute()
        return [lineage, version, tombstone]

    async def load(self, session_id: str) -> Stored | None:
        key = self._key(session_id)
        raw = await self._call("read", lambda: self._redis().hgetall(key + ":meta"))
        if not raw or b"lineage" not in raw:
            return None
        meta = {k.decode(): v.decode() for k, v in raw.items()}
        keys = [k for _, k in stored_frames(meta)]
        blobs = await self._call("read", lambda: self._redis().mget(keys)) if keys else []
        return Stored(decode_history(meta, blobs), Stamp(meta["lineage"], int(meta["version"])))

    async def commit(self, session_id: str, expected: Stamp | None, old: History, new: History, stamp: Stamp) -> None:
        key = self._key(session_id)
        before = {e.timestamp for e in old.entries} if expected is not None else set()
        token = secrets.token_hex(4)
        fresh = {e.timestamp: (frame_key(key, e.timestamp, token), e) for e in new.entries if e.timestamp not in before}
        frames = [[repr(e.timestamp), fresh[e.timestamp][0] if e.timestamp in fresh else ""] for e in new.entries]
        args: list[Any] = [
            "" if expected is None else expected.lineage,
            0 if expected is None else expected.version,
            self.ttl_ms,
            json.dumps(frames),
            stamp.lineage,
            stamp.version,
        ]
        for field, value in encode_meta(new).items():
            args += [field, value]
        keys = [key + ":meta", *(k for k, _ in fresh.values())]
        blobs = [(k, e.to_bytes()) for k, e in fresh.values()]
        ok, lineage, version = await self._call("commit", self._run_script, _COMMIT, blobs, keys, args)
        if not ok:
            current = Stamp(lineage.decode(), int(version)) if lineage else None
            raise StoreConflict(session_id, expected, current)

    def _run_script(self, script: str, blobs: list[tuple[str, bytes]], keys: list[str], args: list[Any]) -> Any:
        """One round trip (worker thread): the blobs' SETs and ``script`` (by its SHA1) in one pipeline;
        a server that lacks the script (new, restarted, a promoted replica) gets its text once."""
        import redis

        for attempt in (0, 1):
            pipe = self._redis().pipeline(transaction=False)
            for k, blob in blobs:
                pipe.set(k, blob, px=self.ttl_ms)
            if attempt == 0:
                pipe.execute_command("EVALSHA", _SHA[script], len(keys), *keys, *args)
            else:
                pipe.execute_command("EVAL", script, len(keys), *keys, *args)  # which also caches it there
            results = pipe.execute(raise_on_error=False)
            outcome = results[-1]
            if isinstance(outcome, redis.exceptions.NoScriptError) and attempt == 0:
                continue
            for r in results:
                if isinstance(r, Exception):
                    raise r
            return outcome
        raise AssertionError("unreachable")

    async def delete(self, session_id: str, lineage: str | None = None) -> bool:
        key = self._key(session_id)
        keys = [key + ":meta", key + ":deleted"]
        removed = await self._call("delete", self._run_script, _DELETE, [], keys, [lineage or "", self.ttl_ms])
        return bool(removed)

    async def sessions(self, limit: int) -> tuple[list[Listed], bool]:
        return await self._call("read", self._run_sessions, limit)

    def _run_sessions(self, limit: int) -> tuple[list[Listed], bool]:
        """A SCAN over this model's metadata keys (every master of a cluster), then their frame lists in one pipeline."""
        client = self._redis()
        keys: list[bytes] = []
        for key in client.scan_iter(match=self.prefix + ":{*}:meta", count=1000):
            keys.append(key)
            if len(keys) > limit:
                break
        more, keys = len(keys) > limit, keys[:limit]
        pipe = client.pipeline(transaction=False)
        for key in keys:
            pipe.hget(key, "frames")
        listed = []
        for key, frames in zip(keys, pipe.execute()):
            if frames is None:  # expired between the two round trips
                continue
            session_id = key.decode()[len(self.prefix) + 2 : -len("}:meta")]
            entries = stored_frames({"frames": frames.decode()})
            listed.append(Listed(session_id, float(entries[-1][0]) if entries else None, len(entries)))
        return listed, more

    async def close(self) -> None:
        if self._client is not None:
            await asyncio.to_thread(self._client.close)


def open_store(url: str | None, model_hash: str, ttl_s: float, timeout_s: float) -> HistoryStore:
    """The store ``url`` names: None or ``local`` for this process; ``redis://`` / ``rediss://`` /
    ``unix://`` / ``valkey://`` for one server; ``redis+cluster://host:port[,host:port...]`` (also
    ``rediss+cluster://``, ``valkey+cluster://``) for a Redis or Valkey Cluster."""
    check_store_url(url)
    if url is None or url == "local":
        return LocalHistoryStore()
    scheme, rest = url.split("://", 1)
    if scheme.lower().startswith("valkey"):
        url = scheme.lower().replace("valkey", "redis", 1) + "://" + rest
    return RedisHistoryStore(url, model_hash, ttl_s, timeout_s)


@dataclass
class StoreHealth:
    """Whether the store answers, with exponential backoff between tries once it did not.

    ``clock`` is monotonic seconds. While down, :meth:`may_try` is False until the
    backoff has passed, so a dead store costs no timeouts on the request path.
    """

    min_backoff_s: float = 0.5
    max_backoff_s: float = 10.0
    up: bool = True
    detail: str | None = None
    backoff_s: float = 0.0
    retry_at: float = 0.0

    def may_try(self, now: float | None = None) -> bool:
        return self.up or (time.monotonic() if now is None else now) >= self.retry_at

    def failed(self, error: Exception, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        self.backoff_s = self.min_backoff_s if self.up else min(self.max_backoff_s, self.backoff_s * 2)
        self.up, self.detail, self.retry_at = False, str(error), now + self.backoff_s

    def succeeded(self) -> None:
        self.up, self.detail, self.backoff_s = True, None, 0.0


__all__ = [
    "ClusterAddress",
    "Head",
    "HistoryStore",
    "LocalHistoryStore",
    "RedisHistoryStore",
    "StoreConflict",
    "StoreError",
    "StoreHealth",
    "Stored",
    "check_store_url",
    "open_store",
    "parse_cluster_url",
]
