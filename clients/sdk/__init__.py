"""Python SDK of the ResWorld service: sync/async HTTP clients, websocket streams, frame builders.

Payloads are the service's own pydantic models (``service.schemas``), re-exported
here; nothing is redefined. Needs httpx, websockets, msgpack, pydantic, numpy and
Pillow (simplejpeg if installed); never torch. See ``docs/clients.md``.
"""

from service.schemas import (
    COMMANDS,
    CameraInput,
    DeletedSession,
    FrameResult,
    HealthStatus,
    ModelInfo,
    PlanFrame,
    PlanRequest,
    PlanResponse,
    RawPixels,
    ReadyStatus,
    SessionInfo,
    StreamFrame,
    Timing,
)

from .client import DEFAULT_URL, AsyncResWorldClient, ResWorldClient
from .frames import (
    IMAGE_FORMATS,
    camera_input,
    encode_image,
    frame_from_arrays,
    frame_from_world,
    make_frame,
    read_image_file,
    to_plan_frame,
    to_stream_frame,
)
from .stream import NO_RECONNECT, AsyncSessionStream, ReconnectPolicy, SessionStream, decode_reply, encode_message, websocket_url
from .wire import ENCODINGS, NO_RETRY, APIError, ResWorldError, RetryPolicy, encode, parse_retry_after

__all__ = [
    "APIError",
    "AsyncResWorldClient",
    "AsyncSessionStream",
    "COMMANDS",
    "CameraInput",
    "DEFAULT_URL",
    "DeletedSession",
    "ENCODINGS",
    "FrameResult",
    "HealthStatus",
    "IMAGE_FORMATS",
    "ModelInfo",
    "NO_RECONNECT",
    "NO_RETRY",
    "PlanFrame",
    "PlanRequest",
    "PlanResponse",
    "RawPixels",
    "ReconnectPolicy",
    "ReadyStatus",
    "ResWorldClient",
    "ResWorldError",
    "RetryPolicy",
    "SessionInfo",
    "SessionStream",
    "StreamFrame",
    "Timing",
    "camera_input",
    "decode_reply",
    "encode",
    "encode_image",
    "encode_message",
    "frame_from_arrays",
    "frame_from_world",
    "make_frame",
    "parse_retry_after",
    "read_image_file",
    "to_plan_frame",
    "to_stream_frame",
    "websocket_url",
]
