"""This replica's hot copies of session history, kept in step with the history store.

:class:`Replication` is what :class:`service.planner.PlanService` asks about the store
(``docs/deploy.md``, "State outside the process"): bring a locked session up to the
store's version before planning (:meth:`Replication.sync`), write a request's new
history through before replying (:meth:`Replication.write`), put back what was
committed while the store was down (:meth:`Replication.resync`, from the sweeper), and
read or delete a session that another replica may hold.

The store being down never fails a plan: the replica serves from memory, marks the
session dirty, backs off (:class:`service.store.StoreHealth`) and says so
(``history.store`` = ``degraded``, ``/readyz`` detail, ``resworld_store_up``). Losing
a commit race to another replica is a 409 ``session_conflict``; a delete that cannot
reach the store is a 503 ``store_unavailable`` (the session would live on elsewhere).
"""

from __future__ import annotations

import logging
import time
from typing import Awaitable, Literal, TypeVar

from service.errors import Conflict, Unavailable
from service.metrics import Metrics
from service.sessions import History, SessionState, SessionStore
from service.store import HistoryStore, StoreConflict, StoreError, StoreHealth, Stored

log = logging.getLogger("resworld.service")

T = TypeVar("T")
Source = Literal["memory", "store", "none"]
StoreLabel = Literal["local", "written", "degraded"]


class Replication:
    """The hot copies in ``sessions`` and the history store ``store`` behind them.

    Args:
        store: where history lives outside this process (``service.store.open_store``).
        sessions: this replica's live sessions (the hot copies).
        metrics: the app's metrics (store up, errors, conflicts, operation times).
        retry_max_s: the longest backoff between tries while the store is down.
        retry_after_s: the Retry-After of a 503 ``store_unavailable``.
    """

    def __init__(self, store: HistoryStore, sessions: SessionStore, metrics: Metrics, retry_max_s: float, retry_after_s: int):
        self.store = store
        self.sessions = sessions
        self.metrics = metrics
        self.retry_after_s = retry_after_s
        self.health = StoreHealth(max_backoff_s=retry_max_s)
        self.metrics.store_up.set(1)

    @property
    def shared(self) -> bool:
        """Other replicas see this store's commits."""
        return self.store.shared

    def degraded(self) -> str | None:
        """Why the store is not used right now (``None``: it is, or there is no shared store)."""
        return None if self.health.up else f"history store unreachable ({self.health.detail})"

    # ------------------------------------------------------------------ health

    def _failed(self, op: str, exc: Exception) -> None:
        if self.health.up:
            log.warning("history store %s failed, serving from memory: %s", op, exc)
        self.health.failed(exc)
        self.metrics.store_errors.labels(op).inc()
        self.metrics.store_up.set(0)

    def _ok(self) -> None:
        if not self.health.up:
            log.info("history store reachable again")
        self.health.succeeded()
        self.metrics.store_up.set(1)

    async def _timed(self, op: str, call: Awaitable[T]) -> T:
        start = time.perf_counter()
        try:
            return await call
        finally:
            self.metrics.store_seconds.labels(op).observe(time.perf_counter() - start)

    # ------------------------------------------------------------------ the request path

    async def sync(self, s: SessionState) -> Source:
        """Bring a locked session's hot copy up to the store's; returns where its history is from.

        ``memory``: this replica's copy is current; ``store``: loaded now (this replica lacked
        the session, or another replica committed since); ``none``: no history anywhere.
        With the store unreachable, the hot copy is used as it is.
        """
        if self.shared and self.health.may_try():
            try:
                version = await self._timed("read", self.store.version(s.session_id))
                newer = version is not None and version != s.version and not (s.dirty and version < s.version)
                if newer:
                    stored = await self._timed("read", self.store.load(s.session_id))
                    if stored is not None:
                        self.sessions.replace(s, stored.history, stored.version)
                        s.dirty = False
                        self._ok()
                        return "store"
                elif version is None and s.version > 0 and not s.dirty:
                    # deleted through another replica, or expired in the store: this copy is stale
                    self.sessions.replace(s, History(), 0)
                self._ok()
            except StoreError as exc:
                self._failed("read", exc)
        return "memory" if s.history.frames_seen else "none"

    def expected_label(self) -> StoreLabel:
        """What a write made now is expected to report (:meth:`write` says what it did)."""
        if not self.shared:
            return "local"
        return "written" if self.health.may_try() else "degraded"

    async def write(self, s: SessionState, new: History) -> tuple[int, StoreLabel]:
        """Write a session's new history through to the store; (its new version, the reply's ``store``).

        Raises 409 ``session_conflict`` when another replica committed the session first.
        """
        if not self.health.may_try():
            s.dirty = True
            return s.version + 1, "degraded"
        try:
            # a dirty session's copy is not in the store: put all of it back, unconditionally
            expected, old = (None, History()) if s.dirty else (s.version, s.history)
            version = await self._timed("write", self.store.commit(s.session_id, expected, old, new))
        except StoreConflict as exc:
            self.metrics.store_conflicts.inc()
            raise Conflict(
                f"another replica committed a frame of session {s.session_id!r} first (version {exc.current}); "
                "re-send the frame: the same frame is then answered as a replay",
                "session_id",
                code="session_conflict",
            ) from None
        except StoreError as exc:
            self._failed("write", exc)
            s.dirty = True
            return s.version + 1, "degraded"
        self._ok()
        s.dirty = False
        return version, "written" if self.shared else "local"

    def label(self, s: SessionState) -> StoreLabel:
        """The ``store`` of a session this request did not write (a request of replays only)."""
        if not self.shared:
            return "local"
        return "degraded" if s.dirty else "written"

    # ------------------------------------------------------------------ the sweeper

    async def resync(self) -> int:
        """Write back the sessions committed while the store was down; returns how many."""
        if not self.shared or not self.health.may_try():
            return 0
        dirty = [s for s in self.sessions.sessions() if s.dirty]
        if not dirty and self.health.up:
            return 0
        try:
            await self._timed("read", self.store.ping())
        except StoreError as exc:
            self._failed("ping", exc)
            return 0
        self._ok()
        written = 0
        for s in dirty:
            if s.lock.locked():
                continue  # a request holds it: that request's commit writes it back
            async with s.lock:
                if not s.dirty or self.sessions.get(s.session_id) is not s:
                    continue
                try:
                    s.version = await self._timed("write", self.store.commit(s.session_id, None, History(), s.history))
                except (StoreError, StoreConflict) as exc:
                    self._failed("write", exc)
                    break
                s.dirty = False
                written += 1
        return written

    # ------------------------------------------------------------------ reads and deletes from any replica

    async def newer(self, session_id: str, s: SessionState | None) -> Stored | None:
        """The store's copy when it is newer than the hot copy ``s`` (or there is none); read only."""
        if not self.shared or not self.health.may_try():
            return None
        try:  # the hot copy itself is brought up to date by the session's next frame
            version = await self._timed("read", self.store.version(session_id))
            if version is not None and (s is None or (version > s.version and not s.dirty)):
                return await self._timed("read", self.store.load(session_id))
        except StoreError as exc:
            self._failed("read", exc)
        return None

    async def delete(self, session_id: str) -> bool:
        """Drop the session from a shared store; True when it had it. 503 ``store_unavailable`` when unreachable."""
        if not self.shared:
            return False
        try:
            return await self._timed("write", self.store.delete(session_id))
        except StoreError as exc:
            self._failed("write", exc)
            raise Unavailable(
                f"the history store is unreachable, so session {session_id!r} cannot be deleted everywhere; retry later",
                code="store_unavailable",
                retry_after_s=self.retry_after_s,
            ) from None

    async def close(self) -> None:
        await self.store.close()
