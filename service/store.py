"""Where session history lives between requests: this process, or Redis/Valkey shared by replicas.

One small interface, :class:`HistoryStore`, with two implementations picked by
configuration (``store_url``): :class:`LocalHistoryStore` (the default: the process's
own memory, nothing else to run) and :class:`RedisHistoryStore` (``redis://...``, also
Valkey). The planner is unaware which it has: it asks for a session's **version** (a
counter bumped by every commit), loads the stored history when its hot copy is missing
or behind, and commits each request's new history **before it replies**
(write-through), against the version it started from, so that of two replicas racing on
one session exactly one commits a step (:class:`StoreConflict`).

What a store holds per session is what the replica caches (``docs/deploy.md``,
"Store layout"): every cached frame as the engine's own lossless blob
(:meth:`service.types.CachedFrame.to_bytes`), and the session's metadata (counters,
dropped counts, the replay window). Keys carry the model hash, so a replica never
reads another model's features.
"""

from __future__ import annotations

import abc
import asyncio
import json
import secrets
import time
from dataclasses import dataclass
from typing import Any

from service.types import CachedFrame
from service.sessions import History, Replay


class StoreError(Exception):
    """The store could not be reached or answered garbage (the service degrades, never 5xx)."""


class StoreConflict(Exception):
    """Another writer committed this session since ``expected`` version; its version is ``current``."""

    def __init__(self, session_id: str, expected: int, current: int):
        super().__init__(f"session {session_id!r} is at version {current}, not {expected}")
        self.session_id, self.expected, self.current = session_id, expected, current


@dataclass(frozen=True)
class Stored:
    """A session as a store holds it."""

    history: History
    version: int


class HistoryStore(abc.ABC):
    """Session history outside a request: the interface every implementation passes the same tests for.

    ``shared``: other processes see what this one commits (a replica that evicts its hot
    copy must then *not* delete the session here; with an unshared store the hot copy is
    all there is).
    """

    kind: str
    shared: bool

    @abc.abstractmethod
    async def version(self, session_id: str) -> int | None:
        """The session's committed version, None when the store has no such session."""

    @abc.abstractmethod
    async def load(self, session_id: str) -> Stored | None:
        """The session's history and version, None when absent."""

    @abc.abstractmethod
    async def commit(self, session_id: str, expected: int | None, old: History, new: History) -> int:
        """Replace ``old`` (what the caller read at version ``expected``) by ``new``; returns the new version.

        ``expected=None`` writes unconditionally (a replica putting back what it committed
        while the store was down). Raises :class:`StoreConflict` when the stored version
        is not ``expected``, and changes nothing then.
        """

    @abc.abstractmethod
    async def delete(self, session_id: str) -> bool:
        """Drop the session; True when there was one."""

    def released(self, session_id: str) -> None:
        """This process dropped its hot copy (evicted or deleted). An unshared store drops the
        session with it (it was the only copy); a shared one keeps it for other replicas."""

    async def ping(self) -> None:
        """Raise :class:`StoreError` unless the store answers."""

    async def close(self) -> None:
        """Release connections."""


class LocalHistoryStore(HistoryStore):
    """The process's own memory (the default). Holds the same immutable ``History`` values as the
    replica's hot copy, so it costs references, not bytes."""

    kind = "local"
    shared = False

    def __init__(self) -> None:
        self._sessions: dict[str, Stored] = {}

    def __len__(self) -> int:
        return len(self._sessions)

    async def version(self, session_id: str) -> int | None:
        stored = self._sessions.get(session_id)
        return None if stored is None else stored.version

    async def load(self, session_id: str) -> Stored | None:
        return self._sessions.get(session_id)

    async def commit(self, session_id: str, expected: int | None, old: History, new: History) -> int:
        current = self._sessions.get(session_id)
        version = 0 if current is None else current.version
        if expected is not None and version != expected:
            raise StoreConflict(session_id, expected, version)
        self._sessions[session_id] = Stored(new, version + 1)
        return version + 1

    async def delete(self, session_id: str) -> bool:
        return self._sessions.pop(session_id, None) is not None

    def released(self, session_id: str) -> None:
        self._sessions.pop(session_id, None)


# ----------------------------------------------------------------------------- Redis / Valkey

# One commit is one round trip: a pipeline of plain SETs of the new frames' blobs (each
# under a key with a fresh token, so a writer that loses never overwrites anything a
# reader can see) and this script, which runs alone on the server: check the version,
# keep or delete the stored frames, refresh the TTLs, replace the metadata; on a lost
# race it deletes the blobs just written. Blobs go through SET, not through the
# script's arguments: copying a 256 KiB argument into Lua and out again cost 0.8 ms.
# KEYS: meta, then the new blobs' keys. ARGV: expected version (-1: unconditional),
# ttl ms, the frames as JSON [[timestamp, new key or ""], ...] (oldest first), then the
# metadata as field, value pairs.
_COMMIT = """
local current = tonumber(redis.call('HGET', KEYS[1], 'version') or '0')
local expected = tonumber(ARGV[1])
if expected >= 0 and current ~= expected then
  for i = 2, #KEYS do redis.call('DEL', KEYS[i]) end
  return {0, current}
end
local ttl = tonumber(ARGV[2])
local old = {}
local stored = redis.call('HGET', KEYS[1], 'frames')
if stored then
  for _, f in ipairs(cjson.decode(stored)) do old[f[1]] = f[2] end
end
local frames, keep = {}, {}
for i, f in ipairs(cjson.decode(ARGV[3])) do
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
for at = 4, #ARGV - 1, 2 do redis.call('HSET', KEYS[1], ARGV[at], ARGV[at + 1]) end
redis.call('HSET', KEYS[1], 'frames', cjson.encode(frames), 'version', current + 1)
redis.call('PEXPIRE', KEYS[1], ttl)
return {1, current + 1}
"""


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
    """The inverse of :func:`encode_meta` plus the frames' blobs (in :func:`stored_frames` order)."""
    from service.schemas import FrameResult

    if any(b is None for b in blobs):
        raise StoreError("a cached frame of the session expired or vanished from the store")
    entries = tuple(CachedFrame.from_bytes(b) for b in blobs)  # type: ignore[arg-type]
    replays = tuple(Replay(float(t), d, FrameResult.model_validate_json(r)) for t, d, r in json.loads(meta["replays"]))
    return History(
        entries=entries,
        frames_seen=int(meta["frames_seen"]),
        resets=int(meta["resets"]),
        dropped=tuple(json.loads(meta["dropped"])),
        replays=replays,
    )


class RedisHistoryStore(HistoryStore):
    """Redis or Valkey (``redis://host:port/db``) through redis-py (hiredis parser).

    Commands run on redis-py's blocking client, one worker thread hop per call
    (``asyncio.to_thread``), not on its asyncio client: writing a 256 KiB frame blob
    through the asyncio client took 0.82 ms (its transport drains the write over several
    loop iterations), through the blocking one 0.17 ms, measured side by side on
    loopback; the difference is 3 % of a tiny frame, more than half the write-through budget.

    Keys: ``resworld:<model hash>:{<session id>}:meta`` (a hash: version, counters, the
    cached frames' timestamps and keys, dropped counts, the replay window) and
    ``...:f:<timestamp>:<token>`` (one frame's blob). Every key has the session TTL,
    refreshed by each commit, so the store forgets idle sessions by itself.

    Args:
        url: ``redis://`` or ``rediss://`` URL.
        model_hash: the served model's hash (part of every key).
        ttl_s: how long an idle session's keys live.
        timeout_s: per-command socket timeout; a slower store counts as down.
    """

    kind = "redis"
    shared = True

    def __init__(self, url: str, model_hash: str, ttl_s: float, timeout_s: float = 0.5):
        import redis

        self.url = url
        self.ttl_ms = max(1, int(ttl_s * 1000))
        self.prefix = f"resworld:{model_hash}"
        self._errors = (redis.RedisError, OSError)
        self._client = redis.Redis.from_url(
            url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s, retry_on_timeout=False, health_check_interval=0
        )
        self._commit_sha: str | None = None  # loaded on first use (a store that is down must not fail start-up)

    def _key(self, session_id: str) -> str:
        # {session id} is a Redis Cluster hash tag: all of a session's keys share one slot
        return f"{self.prefix}:{{{session_id}}}"

    async def _call(self, what: str, fn: Any, *args: Any, **kwargs: Any) -> Any:
        try:
            return await asyncio.to_thread(fn, *args, **kwargs)
        except self._errors as exc:
            raise StoreError(f"store {what} failed: {type(exc).__name__}: {exc}") from None

    async def ping(self) -> None:
        await self._call("ping", self._client.ping)

    async def version(self, session_id: str) -> int | None:
        value = await self._call("read", self._client.hget, self._key(session_id) + ":meta", "version")
        return None if value is None else int(value)

    async def load(self, session_id: str) -> Stored | None:
        key = self._key(session_id)
        raw = await self._call("read", self._client.hgetall, key + ":meta")
        if not raw:
            return None
        meta = {k.decode(): v.decode() for k, v in raw.items()}
        keys = [k for _, k in stored_frames(meta)]
        blobs = await self._call("read", self._client.mget, keys) if keys else []
        return Stored(decode_history(meta, blobs), int(meta["version"]))

    async def commit(self, session_id: str, expected: int | None, old: History, new: History) -> int:
        key = self._key(session_id)
        before = {e.timestamp for e in old.entries} if expected is not None else set()
        token = secrets.token_hex(4)
        fresh = {e.timestamp: (frame_key(key, e.timestamp, token), e) for e in new.entries if e.timestamp not in before}
        frames = [[repr(e.timestamp), fresh[e.timestamp][0] if e.timestamp in fresh else ""] for e in new.entries]
        args: list[Any] = [-1 if expected is None else expected, self.ttl_ms, json.dumps(frames)]
        for field, value in encode_meta(new).items():
            args += [field, value]
        keys = [key + ":meta", *(k for k, _ in fresh.values())]
        blobs = [(k, e.to_bytes()) for k, e in fresh.values()]
        ok, version = await self._call("commit", self._run_commit, blobs, keys, args)
        if not ok:
            raise StoreConflict(session_id, -1 if expected is None else expected, int(version))
        return int(version)

    def _run_commit(self, blobs: list[tuple[str, bytes]], keys: list[str], args: list[Any]) -> list[int]:
        """One round trip (worker thread): the blobs' SETs and the commit script in one pipeline."""
        import redis

        for attempt in (0, 1):
            if self._commit_sha is None:
                self._commit_sha = self._client.script_load(_COMMIT)
            pipe = self._client.pipeline(transaction=False)
            for k, blob in blobs:
                pipe.set(k, blob, px=self.ttl_ms)
            pipe.execute_command("EVALSHA", self._commit_sha, len(keys), *keys, *args)
            results = pipe.execute(raise_on_error=False)
            outcome = results[-1]
            if isinstance(outcome, redis.exceptions.NoScriptError) and attempt == 0:
                self._commit_sha = None  # the store restarted (scripts are not persisted): load it again
                continue
            for r in results:
                if isinstance(r, Exception):
                    raise r
            return outcome
        raise AssertionError("unreachable")

    async def delete(self, session_id: str) -> bool:
        key = self._key(session_id)
        raw = await self._call("read", self._client.hget, key + ":meta", "frames")
        keys = [k for _, k in stored_frames({"frames": raw.decode()})] if raw else []
        removed = await self._call("delete", self._client.delete, key + ":meta", *keys)
        return bool(removed)

    async def close(self) -> None:
        await asyncio.to_thread(self._client.close)


def open_store(url: str | None, model_hash: str, ttl_s: float, timeout_s: float) -> HistoryStore:
    """The store ``url`` names: None or ``local`` for this process, ``redis://`` / ``rediss://`` / ``valkey://``."""
    if url is None or url == "local":
        return LocalHistoryStore()
    scheme = url.split("://", 1)[0].lower()
    if scheme in ("redis", "rediss", "valkey", "valkeys"):
        return RedisHistoryStore(url.replace("valkey", "redis", 1), model_hash, ttl_s, timeout_s)
    raise ValueError(f"store_url {url!r}: use redis://host:port/db (Redis or Valkey), or leave it unset")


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
    "HistoryStore",
    "LocalHistoryStore",
    "RedisHistoryStore",
    "StoreConflict",
    "StoreError",
    "StoreHealth",
    "Stored",
    "open_store",
]
