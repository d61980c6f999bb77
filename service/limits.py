"""Admission before work: a bound on plan requests and body bytes in flight.

A request is admitted (or refused with 503 + Retry-After) from its headers alone,
before its body is read or decoded, so an overloaded server spends nothing on
work it would have to queue without bound. While its body is still arriving, an
admitted request also counts against its client address's share of the slots
(``max_receiving_per_client``): one address that opens requests and never finishes
their bodies holds that share, never every slot. Everything here runs on the event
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
        max_receiving_per_client: admitted requests of one client address whose bodies
            are still arriving (0: no share).
    """

    def __init__(
        self,
        max_requests: int,
        max_bytes: int,
        retry_after_s: int = 1,
        on_change: Callable[[int, int], None] | None = None,
        max_receiving_per_client: int = 0,
    ):
        self.max_requests = max_requests
        self.max_bytes = max_bytes
        self.retry_after_s = retry_after_s
        self.on_change = on_change
        self.max_receiving_per_client = max_receiving_per_client
        self.requests = 0
        self.bytes = 0
        self.receiving: dict[str, int] = {}

    def _refuse(self, what: str) -> Unavailable:
        return Unavailable(f"the server is at its limit of {what} in flight; retry later", code="overloaded", retry_after_s=self.retry_after_s)

    def _changed(self) -> None:
        if self.on_change is not None:
            self.on_change(self.requests, self.bytes)

    @contextlib.contextmanager
    def admit(self, declared_bytes: int = 0, client: str | None = None) -> Iterator["Ticket"]:
        """Hold one request slot (and ``declared_bytes``) until the block ends; 503 when full.

        With ``client`` (its address) the request also counts against that address's
        share until :meth:`Ticket.received`; 503 when the address holds its share.
        """
        share = self.max_receiving_per_client
        if client is not None and share and self.receiving.get(client, 0) >= share:
            raise Unavailable(
                f"this client has {share} requests whose bodies are still arriving; finish those or retry later",
                code="overloaded",
                retry_after_s=self.retry_after_s,
            )
        if self.requests >= self.max_requests:
            raise self._refuse(f"{self.max_requests} requests")
        if self.bytes + declared_bytes > self.max_bytes:
            raise self._refuse(f"{self.max_bytes} body bytes")
        ticket = Ticket(self, declared_bytes, client)
        if client is not None:
            self.receiving[client] = self.receiving.get(client, 0) + 1
        self.requests += 1
        self.bytes += declared_bytes
        self._changed()
        try:
            yield ticket
        finally:
            ticket.received()
            self.requests -= 1
            self.bytes -= ticket.bytes
            self._changed()


class Ticket:
    """One admitted request; :meth:`grow` accounts bytes beyond what its headers declared,
    :meth:`received` ends its count against its client's share."""

    def __init__(self, gate: InflightGate, nbytes: int, client: str | None = None):
        self.gate = gate
        self.bytes = nbytes
        self.client = client

    def received(self) -> None:
        """The whole body is in: the request no longer counts against its client's share."""
        if self.client is None:
            return
        left = self.gate.receiving[self.client] - 1
        if left:
            self.gate.receiving[self.client] = left
        else:
            del self.gate.receiving[self.client]
        self.client = None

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
