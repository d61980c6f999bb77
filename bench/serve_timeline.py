"""``python -m bench.serve_timeline --out FILE -- <resworld serve args>``: where one request's time goes, stage by stage.

Runs ``resworld serve`` with ``time.perf_counter`` marks around the stages of the
request path and appends one JSON line per answered plan request or stream message to
``FILE``: the session, the transport, the model's time (image + bev + head, as the reply
reports it) and the milliseconds between consecutive marks (:data:`STAGES`). The marks
wrap the service's own functions from outside (the route's body read, parse and reply
encoding, ``PlanService._decode`` and ``_commit``, ``Engine.submit`` and
``run_batch``, the websocket send, the first byte of a request or message in uvicorn's
HTTP and websocket protocols, and an HTTP reply's last one), so the service runs its
shipped code; the wrappers add a few microseconds per mark.

One request at a time only: the marks of a request are kept until its reply is out, and
a second request in flight would mix its marks in. ``resworld bench overhead`` streams
frames into it one at a time and joins each line with the client's latency.
"""

from __future__ import annotations

import argparse
import functools
import inspect
import json
import sys
import time
from pathlib import Path
from typing import Any

RUN = "batch assembly and outputs (run - model)"
# (mark before, mark after, stage): a stage is the time between two marks; a transport uses the stages whose marks it sets
STAGES: tuple[tuple[str, str, str], ...] = (
    ("first_byte", "app", "head (parse, task start)"),
    ("first_byte", "received", "message arrival (frames, unmasking)"),
    ("app", "route", "middleware, routing and auth"),
    ("route", "body", "body arrival"),
    ("body", "parsed", "parse"),
    ("received", "parsed", "parse"),
    ("parsed", "decoded", "checks and decode"),
    ("decoded", "submit", "session, order and admission"),
    ("submit", "run_start", "hand-over to the engine"),
    ("run_start", "run_end", RUN),
    ("run_end", "resumed", "hand-over back"),
    ("resumed", "commit", "finiteness check and new history"),
    ("commit", "committed", "commit"),
    ("committed", "encode", "reply models and bookkeeping"),
    ("encode", "encoded", "encoding"),
    ("encoded", "sent", "sending"),
)
MARKS = {"http": ("first_byte", "app", "route", "body", "parsed", "decoded", "submit", "run_start", "run_end", "resumed", "commit",
                  "committed", "encode", "encoded", "sent"),
         "websocket": ("first_byte", "received", "parsed", "decoded", "submit", "run_start", "run_end", "resumed", "commit", "committed",
                       "encode", "encoded", "sent")}


class Timeline:
    """The marks of the request in flight, written out as one line when its reply has gone."""

    def __init__(self, out: Path):
        self.out = out
        self.marks: dict[str, float] = {}
        self.info: dict[str, Any] = {}

    def mark(self, name: str) -> None:
        self.marks.setdefault(name, time.perf_counter())

    def finish(self, transport: str) -> None:
        """The reply's last byte is written: one line if every mark of ``transport`` was set, then a clean slate."""
        self.mark("sent")
        marks, info = self.marks, self.info
        self.marks, self.info = {}, {}
        if not all(m in marks for m in MARKS[transport]) or "model_ms" not in info:
            return  # not a plan request (a probe, /metrics) or one that failed
        stages = {stage: (marks[b] - marks[a]) * 1e3 for a, b, stage in STAGES if a in marks and b in marks}
        stages[RUN] -= info["model_ms"]  # the engine's own work around the three graphs
        span = (marks["sent"] - marks[MARKS[transport][0]]) * 1e3
        row = {"transport": transport, **info, "span_ms": span, "stages": stages}
        with self.out.open("a") as f:
            f.write(json.dumps(row) + "\n")

    def around(self, owner: Any, name: str, before: str | None, after: str | None) -> None:
        """Mark ``before`` when ``owner.name`` is called and ``after`` when it returns (async or not)."""
        inner = getattr(owner, name)
        if inspect.iscoroutinefunction(inner):
            @functools.wraps(inner)
            async def wrapped(*args: Any, **kwargs: Any) -> Any:
                if before:
                    self.mark(before)
                try:
                    return await inner(*args, **kwargs)
                finally:
                    if after:
                        self.mark(after)
        else:
            @functools.wraps(inner)
            def wrapped(*args: Any, **kwargs: Any) -> Any:
                if before:
                    self.mark(before)
                try:
                    return inner(*args, **kwargs)
                finally:
                    if after:
                        self.mark(after)
        setattr(owner, name, wrapped)


def instrument(timeline: Timeline) -> None:
    """Put the marks around the service's stages (before the app is built)."""
    import service.connections as connections
    import service.engine as engine
    import service.planner as planner
    import service.routes.plan as plan
    import service.routes.stream as stream
    import starlette.websockets as websockets

    timeline.around(plan, "read_body", "route", "body")
    timeline.around(plan, "parse_off_loop", None, "parsed")
    timeline.around(stream, "parse_off_loop", "received", "parsed")
    timeline.around(planner.PlanService, "_decode", None, "decoded")
    timeline.around(engine.Engine, "submit", "submit", "resumed")
    timeline.around(plan, "encode", "encode", "encoded")
    timeline.around(stream, "encode_message", "encode", "encoded")

    run_batch = engine.Engine.run_batch

    def timed_run_batch(self: Any, jobs: Any) -> Any:
        timeline.mark("run_start")
        outputs = run_batch(self, jobs)
        timeline.mark("run_end")
        out = outputs[0]
        timeline.info["model_ms"] = out.image_ms + out.bev_ms + out.head_ms
        return outputs

    engine.Engine.run_batch = timed_run_batch

    commit = planner.PlanService._commit

    async def timed_commit(self: Any, planned: dict, *args: Any, **kwargs: Any) -> Any:
        timeline.mark("commit")
        ((sid, done),) = planned.items()  # one request at a time, one frame
        timeline.info["session"], timeline.info["timestamp"] = sid, done[0].prepared.frame.timestamp
        try:
            return await commit(self, planned, *args, **kwargs)
        finally:
            timeline.mark("committed")

    planner.PlanService._commit = timed_commit

    send_bytes = websockets.WebSocket.send_bytes

    async def timed_send_bytes(self: Any, data: bytes) -> None:
        await send_bytes(self, data)
        timeline.finish("websocket")

    websockets.WebSocket.send_bytes = timed_send_bytes

    protocol_class = connections.protocol_class

    def timed_protocol_class(settings: Any) -> type:
        return _marking_first_byte(protocol_class(settings), timeline)

    connections.protocol_class = timed_protocol_class


def _marking_first_byte(base: type, timeline: Timeline) -> type:
    """``base`` (a uvicorn protocol) that marks the first byte of a request or message: the first bytes received
    while no request is in flight."""

    class Timed(base):  # type: ignore[misc, valid-type]
        def data_received(self, data: bytes) -> None:
            if not timeline.marks:
                timeline.mark("first_byte")
            super().data_received(data)

    return Timed


def timed_ws_protocol(timeline: Timeline) -> type:
    """uvicorn's websocket protocol (the one ``ws="auto"`` picks), marking a message's first byte."""
    from uvicorn.config import WS_PROTOCOLS
    from uvicorn.importer import import_from_string

    return _marking_first_byte(import_from_string(WS_PROTOCOLS["auto"]), timeline)


def _app_with_reply_mark(app: Any, timeline: Timeline) -> Any:
    """``app`` whose HTTP replies close the timeline when their last byte is handed to the protocol."""

    async def wrapped(scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            return await app(scope, receive, send)
        timeline.mark("app")

        async def send_marked(message: dict) -> None:
            await send(message)
            if message["type"] == "http.response.body" and not message.get("more_body", False):
                timeline.finish("http")

        await app(scope, receive, send_marked)

    return wrapped


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.serve_timeline")
    parser.add_argument("--out", type=Path, required=True, help="JSON lines, one per answered request (appended)")
    args, rest = parser.parse_known_args(argv)
    if rest and rest[0] == "--":
        rest = rest[1:]
    timeline = Timeline(args.out)
    instrument(timeline)

    import uvicorn

    from service import cli as serve_cli
    from service.app import create_app

    serve = argparse.ArgumentParser(prog="resworld serve")
    serve_cli.add_arguments(serve)
    settings = serve_cli.settings_from_args(serve.parse_args(rest))
    serve_cli.configure_logging(settings.log_level)
    options = {**serve_cli.uvicorn_options(settings), "ws": timed_ws_protocol(timeline)}
    uvicorn.run(_app_with_reply_mark(create_app(settings), timeline), **options)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
