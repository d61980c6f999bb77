"""``resworld serve``: serve an exported model over HTTP and websocket (uvicorn)."""

from __future__ import annotations

import argparse
import logging
import sys

from pydantic import ValidationError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model-dir", required=True, help="exported model directory (manifest.json + three ONNX graphs)")
    parser.add_argument("--host", default=None, help="bind address (default 127.0.0.1 or RESWORLD_HOST)")
    parser.add_argument("--port", type=int, default=None, help="port (default 8000 or RESWORLD_PORT)")
    parser.add_argument("--log-level", default=None, help="debug|info|warning|error (default info or RESWORLD_LOG_LEVEL)")
    parser.epilog = "Every other setting comes from RESWORLD_* environment variables (docs/api.md, Settings)."


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from resworld_runtime.manifest import Manifest, ManifestError
    from service.app import create_app
    from service.settings import Settings

    overrides = {k: v for k, v in {"model_dir": args.model_dir, "host": args.host, "port": args.port, "log_level": args.log_level}.items() if v is not None}
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        print(f"resworld serve: bad settings:\n{exc}", file=sys.stderr)
        return 2
    try:  # fail before binding the port when the model directory is unusable
        Manifest.load(settings.model_dir, verify=settings.verify_hashes)
    except ManifestError as exc:
        print(f"resworld serve: {exc}", file=sys.stderr)
        return 2
    configure_logging(settings.log_level)
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        ws_max_size=settings.max_body_bytes,
        timeout_graceful_shutdown=10,
    )
    return 0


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
