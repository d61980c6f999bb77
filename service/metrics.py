"""Prometheus metrics of one app, on a registry of its own (never the global default).

Scraped at ``GET /metrics``. Names (all prefixed ``resworld_``):

==================================  =========  ==========================================
requests_total{endpoint,status}      counter    HTTP requests and websocket messages
failures_total{reason}               counter    failed requests by error code
frames_total                         counter    frames planned
history_resets_total{reason}         counter    session_start, gap, pose_jump, client_reset
queue_seconds                        histogram  per frame: wait for the engine
stage_seconds{stage}                 histogram  per batch: image, bev, head; per frame: decode
request_latency_seconds{endpoint}    histogram  end to end per request / websocket message
batch_size                           histogram  frames per onnxruntime batch
active_sessions                      gauge      live sessions
cached_bytes                         gauge      memory held by cached stage outputs
cached_bytes_budget                  gauge      max_cached_bytes: the budget cached_bytes stays under
replays_total                        counter    re-sent frames answered from the replay window
inflight_requests                    gauge      plan requests admitted and not yet answered
inflight_bytes                       gauge      bytes of their bodies
store_up                             gauge      1 while the history store answers
store_errors_total{op}               counter    failed store reads, writes, pings
store_conflicts_total                counter    commits lost to another replica (409 session_conflict)
store_seconds{op}                    histogram  store operation time
queue_depth                          gauge      frames waiting for the engine
session_evictions_total{reason}      counter    ttl, budget
ready                                gauge      1 once loaded and warmed up
watchers                             gauge      open watch connections (WS /v1/sessions/{id}/watch)
watch_dropped_frames_total           counter    frames a slow watcher lost (oldest first); the session never waits
==================================  =========  ==========================================
"""

from __future__ import annotations

from typing import Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
STAGE_BUCKETS = (0.0001, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)


class Metrics:
    """Every metric of the service, registered on ``self.registry``."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self, max_batch_size: int = 8):
        r = self.registry = CollectorRegistry()
        self.requests = Counter("resworld_requests_total", "Requests by endpoint and status", ["endpoint", "status"], registry=r)
        self.failures = Counter("resworld_failures_total", "Failed requests by reason (error code)", ["reason"], registry=r)
        self.frames = Counter("resworld_frames_total", "Frames planned", registry=r)
        self.resets = Counter("resworld_history_resets_total", "History resets by reason", ["reason"], registry=r)
        self.queue = Histogram("resworld_queue_seconds", "Per frame: wait for the engine", buckets=STAGE_BUCKETS, registry=r)
        self.stage = Histogram(
            "resworld_stage_seconds", "Stage time: per batch (image, bev, head), per frame (decode)", ["stage"], buckets=STAGE_BUCKETS, registry=r
        )
        self.latency = Histogram(
            "resworld_request_latency_seconds", "End-to-end latency per request", ["endpoint"], buckets=LATENCY_BUCKETS, registry=r
        )
        sizes = sorted({1, 2, 4, 8, 16, 32, 64, max_batch_size})
        self.batch_size = Histogram("resworld_batch_size", "Frames per onnxruntime batch", buckets=[s for s in sizes if s <= max_batch_size], registry=r)
        self.active_sessions = Gauge("resworld_active_sessions", "Live sessions", registry=r)
        self.cached_bytes = Gauge("resworld_cached_bytes", "Bytes held by cached stage outputs", registry=r)
        self.cached_bytes_budget = Gauge("resworld_cached_bytes_budget", "max_cached_bytes: budget of cached_bytes", registry=r)
        self.replays = Counter("resworld_replays_total", "Re-sent frames answered from the replay window", registry=r)
        self.inflight_requests = Gauge("resworld_inflight_requests", "Plan requests admitted and not yet answered", registry=r)
        self.inflight_bytes = Gauge("resworld_inflight_bytes", "Bytes of the admitted plan bodies", registry=r)
        self.store_up = Gauge("resworld_store_up", "1 while the history store answers (always 1 for the in-process store)", registry=r)
        self.store_errors = Counter("resworld_store_errors_total", "Failed history-store operations", ["op"], registry=r)
        self.store_conflicts = Counter(
            "resworld_store_conflicts_total", "Commits refused because another replica committed the session first", registry=r
        )
        self.store_seconds = Histogram(
            "resworld_store_seconds", "History-store operation time (read, write, ping)", ["op"], buckets=STAGE_BUCKETS, registry=r
        )
        self.queue_depth = Gauge("resworld_queue_depth", "Frames waiting for the engine", registry=r)
        self.evictions = Counter("resworld_session_evictions_total", "Evicted sessions by reason", ["reason"], registry=r)
        self.ready = Gauge("resworld_ready", "1 once the model is loaded and warmed up", registry=r)
        self.watchers = Gauge("resworld_watchers", "Open watch connections", registry=r)
        self.watch_dropped = Counter(
            "resworld_watch_dropped_frames_total", "Frames slow watchers lost (oldest first)", registry=r
        )

    def bind(self, sessions: Callable[[], int], cached_bytes: Callable[[], int], queue_depth: Callable[[], int]) -> None:
        """Gauges read at scrape time from the live objects."""
        self.active_sessions.set_function(sessions)
        self.cached_bytes.set_function(cached_bytes)
        self.queue_depth.set_function(queue_depth)

    def observe_batch(self, size: int, image_s: float, bev_s: float, head_s: float) -> None:
        self.batch_size.observe(size)
        self.stage.labels("image").observe(image_s)
        self.stage.labels("bev").observe(bev_s)
        self.stage.labels("head").observe(head_s)

    def render(self) -> bytes:
        return generate_latest(self.registry)
