"""Admission before work: a bound on plan requests and body bytes in flight.

A request is admitted (or refused with 503 + Retry-After) from its headers alone,
before its body is read or decoded, so an overloaded server spends nothing on
work it would have to queue without bound. Everything here runs on the event
loop, so plain counters need no lock.
"""

from __future__ import annotations

import contextlib
from typing import Callable, Iterator

from service.errors import Unavailable


class InflightGate:
    """Counts admitted plan requests and their body bytes against two limits.

    Args:
        max_requests: requests (HTTP plan requests, websocket messages) at once.
        max_bytes: body bytes of those requests at once.
        retry_after_s: the Retry-After of a refusal.
        on_change: called with (requests, bytes) after every change (metrics gauges).
    """

    def __init__(
        self,
        max_requests: int,
        max_bytes: int,
        retry_after_s: int = 1,
        on_change: Callable[[int, int], None] | None = None,
    ):
        self.max_requests = max_requests
        self.max_bytes = max_bytes
        self.retry_after_s = retry_after_s
        self.on_change = on_change
        self.requests = 0
        self.bytes = 0

    def _refuse(self, what: str) -> Unavailable:
        return Unavailable(f"the server is at its limit of {what} in flight; retry later", code="overloaded", retry_after_s=self.retry_after_s)

    def _changed(self) -> None:
        if self.on_change is not None:
            self.on_change(self.requests, self.bytes)

    @contextlib.contextmanager
    def admit(self, declared_bytes: int = 0) -> Iterator["Ticket"]:
        """Hold one request slot (and ``declared_bytes``) until the block ends; 503 when full."""
        if self.requests >= self.max_requests:
            raise self._refuse(f"{self.max_requests} requests")
        if self.bytes + declared_bytes > self.max_bytes:
            raise self._refuse(f"{self.max_bytes} body bytes")
        ticket = Ticket(self, declared_bytes)
        self.requests += 1
        self.bytes += declared_bytes
        self._changed()
        try:
            yield ticket
        finally:
            self.requests -= 1
            self.bytes -= ticket.bytes
            self._changed()


class Ticket:
    """One admitted request; :meth:`grow` accounts bytes beyond what its headers declared."""

    def __init__(self, gate: InflightGate, nbytes: int):
        self.gate = gate
        self.bytes = nbytes

    def grow(self, total_bytes: int) -> None:
        """The body has ``total_bytes`` so far (chunked bodies declare no length); 503 past the limit."""
        extra = total_bytes - self.bytes
        if extra <= 0:
            return
        if self.gate.bytes + extra > self.gate.max_bytes:
            raise self.gate._refuse(f"{self.gate.max_bytes} body bytes")
        self.gate.bytes += extra
        self.bytes = total_bytes
        self.gate._changed()
