"""``resworld serve``: serve an exported model over HTTP and websocket (uvicorn).

Every setting comes from ``RESWORLD_*`` environment variables (``service/settings.py``);
the flags here, when given, override the four that people set by hand most often. A
container therefore configures the service with ``ENV`` alone (the Dockerfile runs a
bare ``resworld serve``).
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

if TYPE_CHECKING:
    from service.settings import Settings


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model-dir", default=None,
                        help="exported model directory (manifest.json + three ONNX graphs); default RESWORLD_MODEL_DIR")
    parser.add_argument("--host", default=None, help="bind address (default 127.0.0.1 or RESWORLD_HOST)")
    parser.add_argument("--port", type=int, default=None, help="port (default 8000 or RESWORLD_PORT)")
    parser.add_argument("--log-level", default=None, help="debug|info|warning|error (default info or RESWORLD_LOG_LEVEL)")
    parser.epilog = ("A flag left out is read from its RESWORLD_* environment variable (RESWORLD_MODEL_DIR, RESWORLD_PORT, ...), "
                     "as is every other setting (docs/api.md, Settings); a flag given wins.")


class SettingsError(ValueError):
    """The flags and ``RESWORLD_*`` variables do not make a valid ``Settings``."""


def settings_from_args(args: argparse.Namespace) -> "Settings":
    """``Settings`` from the environment, with the flags that were given on top.

    A flag left out keeps what ``RESWORLD_*`` (or the default) says; a flag given wins.
    """
    from service.settings import Settings

    flags = {"model_dir": args.model_dir, "host": args.host, "port": args.port, "log_level": args.log_level}
    overrides = {k: v for k, v in flags.items() if v is not None}
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        if any(e["type"] == "missing" and e["loc"] == ("model_dir",) for e in exc.errors()):
            raise SettingsError("no model: pass --model-dir DIR or set RESWORLD_MODEL_DIR") from None
        raise SettingsError(f"bad settings:\n{exc}") from None


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from resworld_runtime.manifest import Manifest, ManifestError
    from service.app import create_app

    try:
        settings = settings_from_args(args)
    except SettingsError as exc:
        print(f"resworld serve: {exc}", file=sys.stderr)
        return 2
    try:  # fail before binding the port when the model directory is unusable
        Manifest.load(settings.model_dir, verify=settings.verify_hashes)
    except ManifestError as exc:
        print(f"resworld serve: {exc}", file=sys.stderr)
        return 2
    configure_logging(settings.log_level)
    uvicorn.run(create_app(settings), **uvicorn_options(settings))
    return 0


def uvicorn_options(settings: "Settings") -> dict[str, Any]:
    """``uvicorn.run`` keywords for ``settings``: uvicorn's own bounds where it has them,
    and the HTTP protocol of :mod:`service.connections` for those it lacks (the header
    deadline, the head size however it arrives, connection caps, Content-Length with
    Transfer-Encoding)."""
    from service.connections import protocol_class

    return {
        "host": settings.host,
        "port": settings.port,
        "log_level": settings.log_level,
        # uvicorn's own loggers go through the root handler configure_logging sets up
        # (one format, the request id where the line is logged inside a request)
        "log_config": None,
        "http": protocol_class(settings),
        "ws_max_size": settings.max_body_bytes,
        # no permessage-deflate on the websockets: a stream message is JPEG or raw pixels, which deflate cannot
        # shrink, yet negotiating it (websockets clients, the SDK's, offer it) costs ~3 ms a tiny frame in zlib:
        # the client compressing, the service inflating before the route sees the message and deflating each reply
        "ws_per_message_deflate": False,
        # h11 bounds an incomplete head itself; the protocol bounds a complete one
        "h11_max_incomplete_event_size": settings.max_header_bytes,
        "timeout_keep_alive": settings.keep_alive_timeout_s,
        "timeout_graceful_shutdown": settings.drain_s,
    }


def configure_logging(level: str) -> None:
    """Root logging with the request id on every line."""
    from service.app import RequestIdFilter

    logging.basicConfig(
        level=level.upper(),
        format="%(asctime)s %(levelname)s %(name)s [%(request_id)s] %(message)s",
        force=True,
    )
    for handler in logging.getLogger().handlers:
        handler.addFilter(RequestIdFilter())
