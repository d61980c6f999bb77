"""Per-session temporal history: what is cached, which frames a plan uses, when to reset.

A session's state is an immutable :class:`History` value; a request computes the
next value for every frame it carries and the store swaps it in only when the
whole request succeeded, so a refused or failed request leaves no trace.

History selection (``docs/api.md``, "History"): for a frame at time ``t`` slot ``j``
(1 .. T-1) wants the cached frame nearest ``t - j * spacing`` within ``tolerance``;
if there is none the current frame stands in (the released code does this at a
scene start).

Memory is bounded by settings, whatever timestamps a client sends (``docs/api.md``,
"Bounds"):

* by time: frames older than ``(T - 1) * spacing + tolerance`` before the newest
  frame can never be chosen again and are dropped (exact);
* by count: beyond ``max_frames`` cached frames, the frame whose removal leaves the
  smallest hole in time is dropped (never the newest, never the oldest), which keeps
  the remaining frames spread over the horizon. A history slot whose target falls
  where frames were dropped says so (``thinned``);
* by bytes, over all sessions: :class:`SessionStore` (``max_cached_bytes``).

A committed frame is also remembered in a small replay window (timestamp, content
digest, the result sent), so that a client whose reply was lost can re-send the same
frame and get the same answer without changing anything.
"""

from __future__ import annotations

import asyncio
import bisect
import collections
import contextlib
import functools
import hashlib
import math
import secrets
import time
from dataclasses import dataclass, field, replace
from typing import Any, AsyncIterator, Awaitable, Callable, Iterable, Iterator, Sequence

import numpy as np

from service.types import CachedFrame, FrameInput
from service.errors import Conflict, NotFound, Timeout, Unavailable


@dataclass(frozen=True)
class HistoryPolicy:
    """How history frames are chosen, when history is dropped, how much of it is kept.

    Args:
        num_frames: T = k + 1 (manifest).
        spacing_s: time between the frames the model was trained on (manifest).
        tolerance_s: how far a chosen frame may sit from its target time.
        gap_s: a larger step between consecutive frames resets history.
        jump_m, max_speed_mps: a displacement larger than ``jump_m`` whose implied
            speed is above ``max_speed_mps`` is a pose jump and resets history.
        max_frames: cached frames per session (count bound; >= 3).
        replay_window: committed frames per session that a re-send is answered from.
    """

    num_frames: int
    spacing_s: float
    tolerance_s: float
    gap_s: float = 2.0
    jump_m: float = 10.0
    max_speed_mps: float = 70.0
    max_frames: int = 48
    replay_window: int = 8

    def __post_init__(self) -> None:
        assert self.max_frames >= 3, "max_frames must be >= 3 (the newest, the oldest and one to thin)"
        assert self.replay_window >= 0, "replay_window must be >= 0"

    @property
    def horizon_s(self) -> float:
        """How far back (from the newest frame) a future selection can reach."""
        return (self.num_frames - 1) * self.spacing_s + self.tolerance_s


def select_history(
    entries: Sequence[CachedFrame], timestamp: float, policy: HistoryPolicy
) -> tuple[list[float], list[CachedFrame | None]]:
    """Target times and chosen frames for slots 1 .. T-1 (``None``: the current frame stands in).

    ``entries`` are sorted by timestamp, all older than ``timestamp``.
    """
    times = [e.timestamp for e in entries]
    targets, chosen = [], []
    for j in range(1, policy.num_frames):
        target = timestamp - j * policy.spacing_s
        i = bisect.bisect_left(times, target)
        best: CachedFrame | None = None
        best_err = math.inf
        for k in (i - 1, i):  # the neighbours of the target; ties go to the newer frame
            if 0 <= k < len(entries):
                err = abs(times[k] - target)
                if err <= policy.tolerance_s + 1e-9 and err <= best_err:
                    best, best_err = entries[k], err
        targets.append(target)
        chosen.append(best)
    return targets, chosen


def check_order(timestamp: float, last: float | None, reset: bool, field: str) -> None:
    """409 unless ``timestamp`` is newer than ``last``; a client reset may restart a session's clock."""
    if reset or last is None:
        return
    if timestamp == last:
        raise Conflict(
            f"duplicate timestamp {timestamp!r}: the session already has a different frame at this time "
            "(a re-sent frame must carry the same content to be answered as a replay)",
            field,
            code="duplicate_timestamp",
        )
    if timestamp < last:
        raise Conflict(
            f"out-of-order timestamp {timestamp!r}: the session's newest frame is at {last!r}; "
            "send reset=true to restart the session's clock",
            field,
            code="out_of_order",
        )


@dataclass(frozen=True)
class Admission:
    """The decision for one frame before it runs: reset or not, and the history it gets."""

    reset: bool
    reset_reason: str | None
    targets: list[float]
    history: list[CachedFrame | None]
    base: tuple[CachedFrame, ...]  # the entries the new frame is appended to (after any reset)
    base_dropped: tuple[int, ...]  # their dropped-frame counts (History.dropped)
    thinned: list[bool]  # per slot 1 .. T-1: frames near the target were dropped by the count bound


@dataclass(frozen=True)
class Replay:
    """A committed frame as a re-send of it is recognised and answered."""

    timestamp: float
    digest: str  # content digest of the frame as sent (service.validation.frame_digest)
    result: Any  # the service.schemas.FrameResult sent the first time


@dataclass(frozen=True, eq=False)
class History:
    """A session's cached frames (oldest first) and counters. Immutable: updates return a new one.

    ``dropped[i]`` counts the frames the count bound removed between ``entries[i - 1]``
    and ``entries[i]`` (before ``entries[0]`` for ``i == 0``); ``evicted`` marks the
    empty history of a session that the byte budget evicted, so its next frame says so.
    """

    entries: tuple[CachedFrame, ...] = ()
    frames_seen: int = 0
    resets: int = 0
    dropped: tuple[int, ...] = ()
    replays: tuple[Replay, ...] = ()
    evicted: bool = False

    def __post_init__(self) -> None:
        if not self.dropped and self.entries:
            object.__setattr__(self, "dropped", (0,) * len(self.entries))
        assert len(self.dropped) == len(self.entries), "one dropped count per entry"

    @property
    def last_timestamp(self) -> float | None:
        return self.entries[-1].timestamp if self.entries else None

    @functools.cached_property
    def nbytes(self) -> int:
        return sum(e.nbytes for e in self.entries)

    def replay_of(self, timestamp: float, digest: Callable[[], str]) -> Replay | None:
        """The committed frame this one re-sends (same timestamp and content), if it is in the window.

        ``digest`` gives the frame's digest; it is called only when a committed frame has this timestamp.
        """
        for r in reversed(self.replays):
            if r.timestamp == timestamp and r.digest == digest():
                return r
        return None

    def admit(self, frame: FrameInput, reset: bool, policy: HistoryPolicy) -> Admission:
        """Decide reset and choose history for ``frame`` (order already checked)."""
        reason = None
        if reset:
            reason = "client_reset"
        elif self.frames_seen == 0:
            reason = "evicted" if self.evicted else "session_start"
        elif self.entries:
            last = self.entries[-1]
            dt = frame.timestamp - last.timestamp
            dist = float(np.linalg.norm(frame.ego_to_global[:3, 3] - last.ego_to_global[:3, 3]))
            if dt > policy.gap_s:
                reason = "gap"
            elif dist > policy.jump_m and dist > policy.max_speed_mps * dt:
                reason = "pose_jump"
        base, dropped = ((), ()) if reason else (self.entries, self.dropped)
        targets, history = select_history(base, frame.timestamp, policy)
        times = [e.timestamp for e in base]
        thinned = []
        for target in targets:
            i = bisect.bisect_left(times, target)
            exact = i < len(times) and times[i] == target
            thinned.append(not exact and i < len(dropped) and dropped[i] > 0)
        return Admission(reason is not None, reason, targets, history, base, dropped, thinned)

    def with_frame(self, admission: Admission, cached: CachedFrame, policy: HistoryPolicy) -> "History":
        """The next state: the new frame appended, frames no future plan can use dropped, the count bounded."""
        horizon = cached.timestamp - policy.horizon_s - 1e-9
        keep = [i for i, e in enumerate(admission.base) if e.timestamp >= horizon]
        entries = [admission.base[i] for i in keep] + [cached]
        dropped = [admission.base_dropped[i] for i in keep] + [0]
        while len(entries) > policy.max_frames:
            # the hole a removal leaves is t[i + 1] - t[i - 1]; the smallest one goes (ties: the older)
            i = min(range(1, len(entries) - 1), key=lambda k: entries[k + 1].timestamp - entries[k - 1].timestamp)
            dropped[i + 1] += dropped[i] + 1
            del entries[i], dropped[i]
        return History(
            entries=tuple(entries),
            frames_seen=self.frames_seen + 1,
            resets=self.resets + int(admission.reset),
            dropped=tuple(dropped),
            replays=() if admission.reset else self.replays,
        )

    def with_replay(self, replay: Replay, policy: HistoryPolicy) -> "History":
        """The same state with ``replay`` remembered (the window keeps the newest ``replay_window``)."""
        window = (self.replays + (replay,))[-policy.replay_window :] if policy.replay_window else ()
        return replace(self, replays=window)

    def digest(self) -> str:
        """sha256 over everything the state holds (tests compare it before and after)."""
        h = hashlib.sha256(f"{self.frames_seen}:{self.resets}:{len(self.entries)}:{self.dropped}:{self.evicted}".encode())
        for e in self.entries:
            h.update(np.float64(e.timestamp).tobytes())
            for a in e.arrays():
                h.update(b"-" if a is None else (str(a.dtype) + str(a.shape)).encode() + np.ascontiguousarray(a).tobytes())
        for r in self.replays:
            h.update(f"{r.timestamp!r}:{r.digest}".encode())
        return h.hexdigest()


@dataclass(frozen=True, order=True)
class Stamp:
    """Which committed copy of a session a history is: its lineage and its version in it.

    ``lineage`` is minted when a session is first committed (and again after a delete):
    ``<birth time, ms, 13 digits>-<random>``, so lineages sort by birth. ``version``
    counts the commits of the lineage: a copy that replicas and stores hold at a higher
    version saw more commits. Survives a store that restarts or is restored: replicas
    carry their copy's stamp and write it back with the copy.
    """

    lineage: str
    version: int

    @staticmethod
    def mint(wall_s: float | None = None) -> "Stamp":
        """The stamp of a session's first commit (version 1 of a new lineage)."""
        born = int((time.time() if wall_s is None else wall_s) * 1000)
        return Stamp(f"{born:013d}-{secrets.token_hex(4)}", 1)

    def next(self) -> "Stamp":
        return Stamp(self.lineage, self.version + 1)


@dataclass(eq=False)
class SessionState:
    """One session: its history, its lock (requests for it run one at a time), its clock."""

    session_id: str
    created: float
    last_used: float
    history: History = field(default_factory=History)
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    users: int = 0  # requests holding or waiting for the lock; a session in use is never evicted
    stamp: Stamp | None = None  # which committed copy this history is (None: never committed)
    dirty: bool = False  # not known to be in the shared store (committed while it was down, or it lost the copy)

    @property
    def version(self) -> int:
        """The copy's version in its lineage (0: never committed)."""
        return 0 if self.stamp is None else self.stamp.version

    @property
    def nbytes(self) -> int:
        return self.history.nbytes


class SessionStore:
    """The live sessions of one app: TTL eviction, a session cap, a byte budget, per-session locks.

    Args:
        max_sessions: live sessions; a new one beyond this (after evicting expired
            ones) gets 503 ``too_many_sessions``.
        ttl_s: idle time after which a session is evicted.
        max_cached_bytes: budget for the cached frames of all sessions (None: no budget).
            A commit that would exceed it first evicts the least recently used idle
            sessions (their next frame reports reset reason ``evicted``); when the
            sessions holding the budget are all busy, the request gets 503
            ``memory_budget`` and nothing changes.
        retry_after_s: the Retry-After of this store's 503s.
        clock: monotonic seconds (injectable for tests).
        on_evict: called with the reason (``ttl`` | ``budget``) per evicted session.
        on_drop: called with the id of every session this store drops (evicted or deleted).
    """

    def __init__(
        self,
        max_sessions: int,
        ttl_s: float,
        max_cached_bytes: int | None = None,
        retry_after_s: int = 1,
        clock: Callable[[], float] = time.monotonic,
        on_evict: Callable[[str], None] | None = None,
        on_drop: Callable[[str], None] | None = None,
    ):
        self.max_sessions = max_sessions
        self.ttl_s = ttl_s
        self.max_cached_bytes = max_cached_bytes
        self.retry_after_s = retry_after_s
        self.clock = clock
        self.on_evict = on_evict
        self.on_drop = on_drop
        self._sessions: dict[str, SessionState] = {}
        self._bytes = 0  # sum of the committed histories' nbytes
        self._reserved = 0  # bytes held for commits under way (:meth:`reserve`)
        self._frame_bytes = 0  # the largest cached frame seen: what a new session needs first
        self._evicted: collections.OrderedDict[str, float] = collections.OrderedDict()  # budget evictions -> time

    def __len__(self) -> int:
        return len(self._sessions)

    def __contains__(self, session_id: str) -> bool:
        return session_id in self._sessions

    def ids(self) -> list[str]:
        return sorted(self._sessions)

    def sessions(self) -> list[SessionState]:
        return list(self._sessions.values())

    @property
    def cached_bytes(self) -> int:
        return self._bytes

    def _expired(self, s: SessionState, now: float) -> bool:
        return now - s.last_used > self.ttl_s and s.users == 0

    def get(self, session_id: str) -> SessionState | None:
        """The session, or None (an expired idle session is evicted on the way)."""
        s = self._sessions.get(session_id)
        if s is not None and self._expired(s, self.clock()):
            self._evict(session_id, "ttl")
            return None
        return s

    def evict_expired(self) -> int:
        now = self.clock()
        expired = [sid for sid, s in self._sessions.items() if self._expired(s, now)]
        for sid in expired:
            self._evict(sid, "ttl")
        while self._evicted and now - next(iter(self._evicted.values())) > self.ttl_s:
            self._evicted.popitem(last=False)
        return len(expired)

    def _evict(self, session_id: str, reason: str) -> None:
        s = self._sessions.pop(session_id, None)
        if s is None:
            return
        self._bytes -= s.nbytes
        if self.on_drop is not None:
            self.on_drop(session_id)
        if reason == "budget":
            self._evicted[session_id] = self.clock()
            self._evicted.move_to_end(session_id)
            while len(self._evicted) > self.max_sessions:
                self._evicted.popitem(last=False)
        if self.on_evict is not None:
            self.on_evict(reason)

    def expires_in(self, s: SessionState) -> float:
        return max(0.0, self.ttl_s - (self.clock() - s.last_used))

    def _make_room(self, need: int, protect: set[str]) -> None:
        """Evict idle sessions, least recently used first, until ``need`` more bytes fit the budget.

        All or nothing: when the idle sessions cannot free enough, none is evicted and
        the caller gets 503 ``memory_budget``.
        """
        budget = self.max_cached_bytes
        if budget is None or self._bytes + self._reserved + need <= budget:
            return
        idle = sorted(
            (s for sid, s in self._sessions.items() if s.users == 0 and sid not in protect), key=lambda s: s.last_used
        )
        over, victims = self._bytes + self._reserved + need - budget, []
        for s in idle:
            if over <= 0:
                break
            victims.append(s.session_id)
            over -= s.nbytes
        if over > 0:
            raise Unavailable(
                f"the cached-history budget ({budget} bytes) is held by sessions in use; retry later",
                code="memory_budget",
                retry_after_s=self.retry_after_s,
            )
        for sid in victims:
            self._evict(sid, "budget")

    @contextlib.asynccontextmanager
    async def acquire(self, session_ids: Iterable[str], timeout_s: float) -> AsyncIterator[dict[str, SessionState]]:
        """Lock the sessions (creating missing ones) for one request.

        Locks are taken in sorted id order so that two multi-session requests cannot
        deadlock. A session created here that ends the request with no frame is
        removed again, so a failed first request leaves no session behind.
        """
        ids = sorted(set(session_ids))
        missing = [sid for sid in ids if self.get(sid) is None]
        if missing and len(self._sessions) + len(missing) > self.max_sessions:
            self.evict_expired()
            if len(self._sessions) + len(missing) > self.max_sessions:
                raise Unavailable(
                    f"the session limit ({self.max_sessions}) is reached; retry later or DELETE idle sessions",
                    code="too_many_sessions",
                    retry_after_s=self.retry_after_s,
                )
        if missing:
            self._make_room(len(missing) * self._frame_bytes, protect=set(ids))
        now = self.clock()
        for sid in missing:
            evicted = self._evicted.pop(sid, None) is not None
            self._sessions[sid] = SessionState(sid, created=now, last_used=now, history=History(evicted=evicted))
        sessions = {sid: self._sessions[sid] for sid in ids}
        for s in sessions.values():
            s.users += 1
        held: list[SessionState] = []
        try:
            try:
                async with asyncio.timeout(timeout_s):
                    for sid in ids:
                        await sessions[sid].lock.acquire()
                        held.append(sessions[sid])
            except TimeoutError:
                raise Timeout(f"session busy until the request deadline ({timeout_s:.3g} s left)", code="session_busy") from None
            for sid, s in sessions.items():
                current = self._sessions.get(sid)
                if current is None:  # deleted while this request waited: start it afresh (it holds no bytes now)
                    s.history, s.stamp, s.dirty = History(), None, False
                    self._sessions[sid] = s
                elif current is not s:
                    raise Timeout(f"session {sid!r} was replaced while this request waited; retry", code="session_busy")
            yield sessions
        finally:
            now = self.clock()
            for s in held:
                s.lock.release()
            for s in sessions.values():
                s.users -= 1
                s.last_used = now
                if s.history.frames_seen == 0 and s.users == 0 and self._sessions.get(s.session_id) is s:
                    del self._sessions[s.session_id]  # created for a request that failed (it holds no bytes)
                    if s.history.evicted:
                        self._evicted[s.session_id] = now  # still owed its ``evicted`` reason

    def _growth(self, sessions: dict[str, SessionState], updates: dict[str, History]) -> int:
        return sum(h.nbytes - sessions[sid].history.nbytes for sid, h in updates.items())

    def check_room(self, sessions: dict[str, SessionState], updates: dict[str, History]) -> None:
        """503 ``memory_budget`` unless ``updates`` fit the budget (evicting idle sessions if need be)."""
        delta = self._growth(sessions, updates)
        if delta > 0:
            self._make_room(delta, protect=set(sessions))

    @contextlib.contextmanager
    def reserve(self, sessions: dict[str, SessionState], updates: dict[str, History]) -> Iterator[None]:
        """Hold the bytes ``updates`` add while they are written elsewhere, then :meth:`commit` them with
        ``reserved=True``.

        The 503 ``memory_budget`` comes here, before any write: once a history is in the
        shared store, the commit that follows cannot be refused for room that other
        requests took meanwhile. The hold is released on the way out either way.
        """
        delta = max(0, self._growth(sessions, updates))
        if delta:
            self._make_room(delta, protect=set(sessions))
        self._reserved += delta
        try:
            yield
        finally:
            self._reserved -= delta

    def commit(
        self,
        sessions: dict[str, SessionState],
        updates: dict[str, History],
        stamps: dict[str, Stamp] | None = None,
        reserved: bool = False,
    ) -> None:
        """Swap in a request's new histories (once, after every frame succeeded), within the budget.

        Raises 503 ``memory_budget`` (and changes nothing) when the new total does not fit
        even after evicting every idle session that may go; never with ``reserved`` (the
        room was held by :meth:`reserve`). ``stamps``: which committed copy each new
        history is (default: the next version of the session's lineage, or a new one).
        """
        if not reserved:
            self.check_room(sessions, updates)
        for sid, history in updates.items():
            s = sessions[sid]
            stamp = (stamps or {}).get(sid) or (s.stamp.next() if s.stamp is not None else Stamp.mint())
            self.replace(s, history, stamp)
            if history.entries:
                self._frame_bytes = max(self._frame_bytes, history.entries[-1].nbytes)

    def replace(self, s: SessionState, history: History, stamp: Stamp | None) -> None:
        """Set a session's history (a commit, a copy loaded from the history store, or none: deleted elsewhere)."""
        self._bytes += history.nbytes - s.history.nbytes
        s.history, s.stamp = history, stamp

    def discard(self, s: SessionState) -> None:
        """Remove a session found deleted elsewhere (its lock held by the caller)."""
        if self._sessions.get(s.session_id) is s:
            del self._sessions[s.session_id]
            self._bytes -= s.nbytes
            if self.on_drop is not None:
                self.on_drop(s.session_id)

    async def delete(
        self, session_id: str, timeout_s: float, first: Callable[[SessionState], Awaitable[object]] | None = None
    ) -> int:
        """Remove a session (waiting for its in-flight request); returns the bytes freed.

        ``first`` runs with the session's lock held before it is removed (the shared
        store's half of a delete); when it raises, the session stays as it was.
        """
        s = self.get(session_id)
        if s is None:
            raise NotFound(f"no session {session_id!r}", "session_id", code="session_not_found")
        s.users += 1
        try:
            async with asyncio.timeout(timeout_s):
                async with s.lock:
                    if first is not None:
                        await first(s)
                    if self._sessions.get(session_id) is s:
                        del self._sessions[session_id]
                        self._bytes -= s.nbytes
                        if self.on_drop is not None:
                            self.on_drop(session_id)
        except TimeoutError:
            raise Timeout(f"session busy for more than {timeout_s:g} s", code="session_busy") from None
        finally:
            s.users -= 1
        return s.nbytes


__all__ = [
    "Admission",
    "History",
    "HistoryPolicy",
    "Replay",
    "SessionState",
    "SessionStore",
    "Stamp",
    "check_order",
    "select_history",
]
