"""Per-session temporal history: what is cached, which frames a plan uses, when to reset.

A session's state is an immutable :class:`History` value; a request computes the
next value for every frame it carries and the store swaps it in only when the
whole request succeeded, so a refused or failed request leaves no trace.

History selection (``docs/api.md``, "History"): for a frame at time ``t`` slot ``j``
(1 .. T-1) wants the cached frame nearest ``t - j * spacing`` within ``tolerance``;
if there is none the current frame stands in (the released code does this at a
scene start). Frames older than ``(T - 1) * spacing + tolerance`` before the newest
frame can never be chosen again and are dropped, which bounds memory by time.
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import hashlib
import math
import time
from dataclasses import dataclass, field
from typing import AsyncIterator, Callable, Iterable, Sequence

import numpy as np

from service.engine import CachedFrame, FrameInput
from service.errors import Conflict, NotFound, Timeout, Unavailable


@dataclass(frozen=True)
class HistoryPolicy:
    """How history frames are chosen and when history is dropped.

    Args:
        num_frames: T = k + 1 (manifest).
        spacing_s: time between the frames the model was trained on (manifest).
        tolerance_s: how far a chosen frame may sit from its target time.
        gap_s: a larger step between consecutive frames resets history.
        jump_m, max_speed_mps: a displacement larger than ``jump_m`` whose implied
            speed is above ``max_speed_mps`` is a pose jump and resets history.
    """

    num_frames: int
    spacing_s: float
    tolerance_s: float
    gap_s: float = 2.0
    jump_m: float = 10.0
    max_speed_mps: float = 70.0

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
            f"duplicate timestamp {timestamp!r}: the session already has a frame at this time", field, code="duplicate_timestamp"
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


@dataclass(frozen=True, eq=False)
class History:
    """A session's cached frames (oldest first) and counters. Immutable: updates return a new one."""

    entries: tuple[CachedFrame, ...] = ()
    frames_seen: int = 0
    resets: int = 0

    @property
    def last_timestamp(self) -> float | None:
        return self.entries[-1].timestamp if self.entries else None

    @property
    def nbytes(self) -> int:
        return sum(e.nbytes for e in self.entries)

    def check_order(self, timestamp: float, reset: bool, field: str) -> None:
        """409 unless ``timestamp`` is newer than the newest frame (a client reset may restart time)."""
        check_order(timestamp, self.last_timestamp, reset, field)

    def admit(self, frame: FrameInput, reset: bool, policy: HistoryPolicy) -> Admission:
        """Decide reset and choose history for ``frame`` (order already checked)."""
        reason = None
        if reset:
            reason = "client_reset"
        elif self.frames_seen == 0:
            reason = "session_start"
        elif self.entries:
            last = self.entries[-1]
            dt = frame.timestamp - last.timestamp
            dist = float(np.linalg.norm(frame.ego_to_global[:3, 3] - last.ego_to_global[:3, 3]))
            if dt > policy.gap_s:
                reason = "gap"
            elif dist > policy.jump_m and dist > policy.max_speed_mps * dt:
                reason = "pose_jump"
        base = () if reason else self.entries
        targets, history = select_history(base, frame.timestamp, policy)
        return Admission(reason is not None, reason, targets, history, base)

    def with_frame(self, admission: Admission, cached: CachedFrame, policy: HistoryPolicy) -> "History":
        """The next state: the new frame appended, frames no future plan can use dropped."""
        horizon = cached.timestamp - policy.horizon_s - 1e-9
        kept = tuple(e for e in admission.base if e.timestamp >= horizon)
        return History(
            entries=kept + (cached,),
            frames_seen=self.frames_seen + 1,
            resets=self.resets + int(admission.reset),
        )

    def digest(self) -> str:
        """sha256 over everything the state holds (tests compare it before and after)."""
        h = hashlib.sha256(f"{self.frames_seen}:{self.resets}:{len(self.entries)}".encode())
        for e in self.entries:
            h.update(np.float64(e.timestamp).tobytes())
            for a in e.arrays():
                h.update(b"-" if a is None else (str(a.dtype) + str(a.shape)).encode() + np.ascontiguousarray(a).tobytes())
        return h.hexdigest()


@dataclass(eq=False)
class SessionState:
    """One session: its history, its lock (requests for it run one at a time), its clock."""

    session_id: str
    created: float
    last_used: float
    history: History = field(default_factory=History)
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    users: int = 0  # requests holding or waiting for the lock; a session in use is never evicted

    @property
    def nbytes(self) -> int:
        return self.history.nbytes


class SessionStore:
    """The live sessions of one app: TTL eviction, a cap, per-session locks.

    Args:
        max_sessions: live sessions; a new one beyond this (after evicting expired
            ones) gets 503.
        ttl_s: idle time after which a session is evicted.
        clock: monotonic seconds (injectable for tests).
        on_evict: called with the reason (``ttl``) per evicted session.
    """

    def __init__(
        self,
        max_sessions: int,
        ttl_s: float,
        clock: Callable[[], float] = time.monotonic,
        on_evict: Callable[[str], None] | None = None,
    ):
        self.max_sessions = max_sessions
        self.ttl_s = ttl_s
        self.clock = clock
        self.on_evict = on_evict
        self._sessions: dict[str, SessionState] = {}

    def __len__(self) -> int:
        return len(self._sessions)

    def __contains__(self, session_id: str) -> bool:
        return session_id in self._sessions

    def ids(self) -> list[str]:
        return sorted(self._sessions)

    @property
    def cached_bytes(self) -> int:
        return sum(s.nbytes for s in self._sessions.values())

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
        return len(expired)

    def _evict(self, session_id: str, reason: str) -> None:
        self._sessions.pop(session_id, None)
        if self.on_evict is not None:
            self.on_evict(reason)

    def expires_in(self, s: SessionState) -> float:
        return max(0.0, self.ttl_s - (self.clock() - s.last_used))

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
                )
        now = self.clock()
        for sid in missing:
            self._sessions[sid] = SessionState(sid, created=now, last_used=now)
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
                raise Timeout(f"session busy for more than {timeout_s:g} s", code="session_busy") from None
            for sid, s in sessions.items():
                current = self._sessions.get(sid)
                if current is None:  # deleted or evicted while this request waited: start it afresh
                    s.history = History()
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
                    del self._sessions[s.session_id]  # created for a request that failed

    async def delete(self, session_id: str, timeout_s: float) -> int:
        """Remove a session (waiting for its in-flight request); returns the bytes freed."""
        s = self.get(session_id)
        if s is None:
            raise NotFound(f"no session {session_id!r}", "session_id", code="session_not_found")
        s.users += 1
        try:
            async with asyncio.timeout(timeout_s):
                async with s.lock:
                    if self._sessions.get(session_id) is s:
                        del self._sessions[session_id]
        except TimeoutError:
            raise Timeout(f"session busy for more than {timeout_s:g} s", code="session_busy") from None
        finally:
            s.users -= 1
        return s.nbytes


def apply_updates(sessions: dict[str, SessionState], updates: dict[str, History]) -> None:
    """Commit a request's new histories (called once, after every frame succeeded)."""
    for sid, history in updates.items():
        sessions[sid].history = history


__all__ = [
    "Admission",
    "History",
    "HistoryPolicy",
    "SessionState",
    "SessionStore",
    "apply_updates",
    "check_order",
    "select_history",
]
