"""This replica's hot copies of session history, kept in step with the history store.

A :class:`Replication` is the connector between :class:`service.planner.PlanService`
and the store (``docs/deploy.md``, "State outside the process"); it owns the whole
protocol: bring a locked session up to date before planning (:meth:`Replication.sync`),
write a request's new history through before replying (:meth:`Replication.write`), put
back what the store lacks (:meth:`Replication.resync`, from the sweeper), the store's
halves of ``GET`` and ``DELETE``, and the store's health (degraded state, backoff).
:func:`connect` picks the implementation: :class:`Replication` itself is the in-process
store's (the hot copy is the only copy: every step is a no-op), :class:`SharedReplication`
a shared store's.

The conflict policy (:func:`verdict`) compares the hot copy's
:class:`service.sessions.Stamp` (lineage, version) with the store's :class:`service.store.Head`:

* the store's copy is adopted only when it is strictly newer: a newer lineage (the
  session was deleted and started again elsewhere), or the same lineage at a higher
  version (another replica committed since), or at the same version while this copy
  is dirty (its write may or may not have landed: the store's is the one others see);
* a store that lost the copy (restarted empty) or holds an older one (restored from a
  snapshot, a lagging replica) never overrides: this replica keeps its copy and
  repairs the store, writing the whole copy back under its own stamp, checked against
  what it read, so a write-back never rolls back a copy that advanced elsewhere
  meanwhile (the script refuses; the next read adopts that copy);
* a missing copy is told apart from a deleted one by the tombstone a ``DELETE`` leaves
  (for one session TTL): a tombstone naming this copy's lineage or a newer one means
  deleted elsewhere, and the hot copy is dropped.

The store being down never fails a plan: the replica serves from memory, marks the
session dirty, backs off (:class:`service.store.StoreHealth`) and says so
(``history.store`` = ``degraded``, ``/readyz`` detail, ``resworld_store_up``). Losing
a commit race to another replica is a 409 ``session_conflict``; a delete that cannot
reach the store is a 503 ``store_unavailable`` and changes nothing (the session would
live on elsewhere).
"""

from __future__ import annotations

import logging
import time
from typing import Awaitable, Literal, TypeVar

from service.errors import Conflict, Unavailable
from service.metrics import Metrics
from service.sessions import History, SessionState, SessionStore, Stamp
from service.store import Head, HistoryStore, Listed, StoreConflict, StoreError, StoreHealth, Stored

log = logging.getLogger("resworld.service")

T = TypeVar("T")
Source = Literal["memory", "store", "none"]
StoreLabel = Literal["local", "written", "degraded"]
Verdict = Literal["current", "adopt", "repair", "deleted"]


def verdict(copy: Stamp | None, dirty: bool, head: Head) -> Verdict:
    """What a replica does with its hot copy ``copy`` (``dirty``: maybe not in the store) given ``head``.

    ``current``: the store holds this copy; ``adopt``: load the store's, strictly newer;
    ``repair``: keep this copy and write it back (the store lost it or holds an older
    one); ``deleted``: a ``DELETE`` through another replica removed it.
    """
    stored = head.stamp
    if copy is None:
        return "current" if stored is None else "adopt"
    if stored is not None and stored.lineage > copy.lineage:
        return "adopt"
    if head.tombstone is not None and head.tombstone >= copy.lineage:
        return "deleted"
    if stored is None or stored.lineage < copy.lineage or stored.version < copy.version:
        return "repair"
    if stored.version > copy.version or dirty:
        return "adopt"
    return "current"


class Replication:
    """The in-process store's connector: the hot copy is all there is, so nothing is read or written.

    Args:
        store: where history lives outside this process (``service.store.open_store``).
        sessions: this replica's live sessions (the hot copies).
        metrics: the app's metrics (store up, errors, conflicts, operation times).
        retry_max_s: the longest backoff between tries while the store is down.
        retry_after_s: the Retry-After of a 503 ``store_unavailable``.
    """

    shared = False

    def __init__(self, store: HistoryStore, sessions: SessionStore, metrics: Metrics, retry_max_s: float, retry_after_s: int):
        self.store = store
        self.sessions = sessions
        self.metrics = metrics
        self.retry_after_s = retry_after_s
        self.health = StoreHealth(max_backoff_s=retry_max_s)
        self.metrics.store_up.set(1)

    def degraded(self) -> str | None:
        """Why the store is not used right now (``None``: it is, or there is no shared store)."""
        return None

    async def sync(self, s: SessionState) -> Source:
        """Bring a locked session's hot copy up to date; returns where its history is from.

        ``memory``: this replica's copy is current; ``store``: loaded now (this replica lacked
        the session, or another replica committed since); ``none``: no history anywhere.
        """
        return "memory" if s.history.frames_seen else "none"

    def expected_label(self) -> StoreLabel:
        """What a write made now is expected to report (:meth:`write` says what it did)."""
        return "local"

    async def write(self, s: SessionState, new: History) -> tuple[Stamp, StoreLabel]:
        """Write a session's new history through; (its stamp, the reply's ``store``).

        Raises 409 ``session_conflict`` when another replica committed the session first.
        """
        return _next(s), "local"

    def label(self, s: SessionState) -> StoreLabel:
        """The ``store`` of a session this request did not write (a request of replays only)."""
        return "local"

    async def resync(self) -> int:
        """Write back the sessions the store lacks (the sweeper); returns how many."""
        return 0

    async def newer(self, session_id: str, s: SessionState | None) -> Stored | None:
        """The store's copy when it is to be adopted over the hot copy ``s`` (or there is none); read only."""
        return None

    async def delete(self, session_id: str, lineage: str | None) -> bool:
        """The store's half of a DELETE (``lineage``: the hot copy's); True when the store had the session."""
        return False

    async def listed(self, limit: int) -> tuple[list[Listed], bool] | None:
        """The sessions of every replica, as the shared store lists them (at most ``limit``, and whether
        there are more); None without a shared store, or while it is unreachable."""
        return None

    async def close(self) -> None:
        await self.store.close()


def _next(s: SessionState) -> Stamp:
    """The stamp of a session's next commit: the next version of its lineage, or a new lineage."""
    return Stamp.mint() if s.stamp is None else s.stamp.next()


class SharedReplication(Replication):
    """A shared store's connector (Redis/Valkey): the protocol and conflict policy of the module docstring."""

    shared = True

    def __init__(self, store: HistoryStore, sessions: SessionStore, metrics: Metrics, retry_max_s: float, retry_after_s: int):
        super().__init__(store, sessions, metrics, retry_max_s=retry_max_s, retry_after_s=retry_after_s)
        self.epoch: str | None = None  # the store's epoch when the sweeper last asked

    def degraded(self) -> str | None:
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

    async def _settle(self, s: SessionState) -> Verdict:
        """Apply the conflict policy to a locked session: adopt the store's copy, drop a deleted one, or
        repair the store (the whole hot copy written back under its own stamp, against what was read).

        A repair that loses to a writer that came between the read and the write leaves the
        session dirty: its next read adopts that writer's copy. Raises :class:`StoreError`.
        """
        head = await self._timed("read", self.store.head(s.session_id))
        v = verdict(s.stamp, s.dirty, head)
        if v == "adopt":
            stored = await self._timed("read", self.store.load(s.session_id))
            if stored is not None:
                self.sessions.replace(s, stored.history, stored.stamp)
                s.dirty = False
                return v
            if s.stamp is None:  # gone between the two reads, and nothing here either: the session starts afresh
                return "current"
            head, v = Head(None, head.tombstone), "repair"  # gone between the two reads: this copy is the one to keep
        if v == "deleted":
            self.sessions.replace(s, History(), None)
            s.dirty = False
        elif v == "repair":
            assert s.stamp is not None, "only a committed copy is written back"
            if not s.dirty:
                log.warning("history store lacks session %r at %s (it holds %s): writing it back", s.session_id, s.stamp, head.stamp)
            s.dirty = True
            try:
                await self._timed("write", self.store.commit(s.session_id, head.stamp, History(), s.history, s.stamp))
            except StoreConflict:
                self.metrics.store_conflicts.inc()
                return v
            s.dirty = False
        return v

    # ------------------------------------------------------------------ the request path

    async def sync(self, s: SessionState) -> Source:
        if self.health.may_try():
            try:
                v = await self._settle(s)
                self._ok()
                if v == "adopt":
                    return "store"
            except StoreError as exc:
                self._failed("read", exc)
        return "memory" if s.history.frames_seen else "none"

    def expected_label(self) -> StoreLabel:
        return "written" if self.health.may_try() else "degraded"

    async def write(self, s: SessionState, new: History) -> tuple[Stamp, StoreLabel]:
        stamp = _next(s)
        if not self.health.may_try():
            s.dirty = True
            return stamp, "degraded"
        try:
            if s.dirty:
                await self._write_back(s, new, stamp)
            else:
                try:
                    await self._timed("write", self.store.commit(s.session_id, s.stamp, s.history, new, stamp))
                except StoreConflict:
                    # the store moved since the copy was read; or it lost or rolled back the copy while
                    # this request ran (or while a backoff skipped the read): then write all of it back
                    await self._write_back(s, new, stamp)
        except StoreConflict as exc:
            self.metrics.store_conflicts.inc()
            raise Conflict(
                f"another replica committed a frame of session {s.session_id!r} first (it is at {_describe(exc.current)}); "
                "re-send the frame: the same frame is then answered as a replay",
                "session_id",
                code="session_conflict",
            ) from None
        except StoreError as exc:
            self._failed("write", exc)
            s.dirty = True
            return stamp, "degraded"
        self._ok()
        s.dirty = False
        return stamp, "written"

    async def _write_back(self, s: SessionState, new: History, stamp: Stamp) -> None:
        """Write all of ``new`` against what the store holds now, unless the policy says the store's copy
        wins (it advanced or was deleted elsewhere): then :class:`StoreConflict`, and the next read settles it."""
        head = await self._timed("read", self.store.head(s.session_id))
        if verdict(s.stamp, s.dirty, head) in ("adopt", "deleted", "current"):
            raise StoreConflict(s.session_id, s.stamp, head.stamp)
        await self._timed("write", self.store.commit(s.session_id, head.stamp, History(), new, stamp))

    def label(self, s: SessionState) -> StoreLabel:
        return "degraded" if s.dirty else "written"

    # ------------------------------------------------------------------ the sweeper

    async def resync(self) -> int:
        """Settle by the conflict policy the dirty sessions (committed while the store was down), and
        every session once the store's epoch changed (it restarted empty): write back those the
        store lacks or holds older, adopt those that advanced elsewhere, drop those deleted
        elsewhere; returns how many were written back. One round trip when there is nothing to do.
        """
        if not self.health.may_try():
            return 0
        try:
            epoch = await self._timed("ping", self.store.epoch())
        except StoreError as exc:
            self._failed("ping", exc)
            return 0
        self._ok()
        restarted = self.epoch is not None and epoch != self.epoch
        if restarted:
            log.warning("history store restarted empty (epoch %s, was %s): writing this replica's sessions back", epoch, self.epoch)
        todo = [s for s in self.sessions.sessions() if s.dirty or (restarted and s.stamp is not None)]
        written = 0
        for s in todo:
            if s.lock.locked():
                continue  # a request holds it: that request's commit writes it back
            async with s.lock:
                if self.sessions.get(s.session_id) is not s or s.stamp is None:
                    continue
                try:
                    v = await self._settle(s)
                except StoreError as exc:
                    self._failed("write", exc)
                    return written  # the epoch stays the old one: the next sweep goes over every session again
                if v == "deleted":
                    self.sessions.discard(s)
                elif v == "repair" and not s.dirty:
                    written += 1
        self.epoch = epoch
        return written

    # ------------------------------------------------------------------ reads and deletes from any replica

    async def newer(self, session_id: str, s: SessionState | None) -> Stored | None:
        if not self.health.may_try():
            return None
        try:  # the hot copy itself is brought up to date (or repaired) by the session's next frame
            head = await self._timed("read", self.store.head(session_id))
            if verdict(None if s is None else s.stamp, s is not None and s.dirty, head) == "adopt":
                return await self._timed("read", self.store.load(session_id))
        except StoreError as exc:
            self._failed("read", exc)
        return None

    async def listed(self, limit: int) -> tuple[list[Listed], bool] | None:
        if not self.health.may_try():
            return None
        try:
            listed = await self._timed("read", self.store.sessions(limit))
        except StoreError as exc:
            self._failed("read", exc)
            return None
        self._ok()
        return listed

    async def delete(self, session_id: str, lineage: str | None) -> bool:
        try:
            found = await self._timed("write", self.store.delete(session_id, lineage))
        except StoreError as exc:
            self._failed("write", exc)
            raise Unavailable(
                f"the history store is unreachable, so session {session_id!r} cannot be deleted everywhere; "
                "nothing was deleted, retry later",
                code="store_unavailable",
                retry_after_s=self.retry_after_s,
            ) from None
        self._ok()
        return found


def _describe(stamp: Stamp | None) -> str:
    return "no copy" if stamp is None else f"version {stamp.version}"


def connect(store: HistoryStore, sessions: SessionStore, metrics: Metrics, retry_max_s: float, retry_after_s: int) -> Replication:
    """The connector for ``store``: :class:`SharedReplication` for a shared one, else the no-op :class:`Replication`."""
    cls = SharedReplication if store.shared else Replication
    return cls(store, sessions, metrics, retry_max_s=retry_max_s, retry_after_s=retry_after_s)
