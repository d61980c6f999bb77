"""Wire models: both encodings, and errors that name the field."""

from __future__ import annotations

import base64
import dataclasses
import json
import math
import typing
from collections.abc import Iterator
from typing import Annotated, Any, Literal

import msgpack
import numpy as np
import pytest
from pydantic import BaseModel, Field, ValidationError

from service.errors import field_path
from service.schemas import ErrorResponse, FrameResult, PlanRequest, RangeChecked, StreamFrame, command_index
from service.validation import from_validation_error

EYE4 = np.eye(4).tolist()
K = [[100.0, 0.0, 64.0], [0.0, 100.0, 32.0], [0.0, 0.0, 1.0]]


def camera(**extra):
    cam = {"image": base64.b64encode(b"\x89PNG fake").decode(), "intrinsics": K, "cam_to_ego": EYE4}
    cam.update(extra)
    return cam


def frame(**extra):
    f = {"session_id": "car-1", "timestamp": 1.5, "command": "left", "ego_to_global": EYE4, "cameras": {"CAM_FRONT": camera()}}
    f.update(extra)
    return f


def parse_error(body: dict) -> tuple[str, str]:
    with pytest.raises(ValidationError) as info:
        PlanRequest.model_validate_json(json.dumps(body))
    err = from_validation_error(info.value)
    return err.code, err.field


def test_json_and_msgpack_carry_the_same_request():
    req = PlanRequest.model_validate_json(json.dumps({"frames": [frame()], "all_modes": True}))
    assert req.frames[0].cameras["CAM_FRONT"].image == b"\x89PNG fake"
    assert req.frames[0].command_index == 1 and req.all_modes
    packed = msgpack.packb(req.model_dump(), use_bin_type=True)
    again = PlanRequest.model_validate(msgpack.unpackb(packed, raw=False))
    assert again == req
    # JSON serialisation round-trips the bytes through base64 too
    assert PlanRequest.model_validate_json(req.model_dump_json()) == req


def test_url_safe_base64_is_accepted():
    raw = bytes(range(250, 256)) * 3
    body = {"frames": [frame(cameras={"CAM_FRONT": camera(image=base64.urlsafe_b64encode(raw).decode())})]}
    assert PlanRequest.model_validate_json(json.dumps(body)).frames[0].cameras["CAM_FRONT"].image == raw


@pytest.mark.parametrize("value,index", [("right", 0), ("left", 1), ("straight", 2), (0, 0), (2, 2)])
def test_commands(value, index):
    assert command_index(value) == index
    assert PlanRequest.model_validate_json(json.dumps({"frames": [frame(command=value)]})).frames[0].command_index == index


@pytest.mark.parametrize("value", ["up", 3, -1, True, "1", None])
def test_unknown_command_names_the_field(value):
    assert parse_error({"frames": [frame(command=value)]}) == ("unknown_command", "frames[0].command")


@pytest.mark.parametrize(
    "body,code,field",
    [
        ({"frames": [frame(session_id="bad id!")]}, "bad_session_id", "frames[0].session_id"),
        ({"frames": [frame(session_id="x" * 129)]}, "bad_session_id", "frames[0].session_id"),
        ({"frames": [frame(session_id="ok\n")]}, "bad_session_id", "frames[0].session_id"),
        ({"frames": [frame(cameras={"CAM_FRONT": camera(image="@@@")})]}, "bad_image", "frames[0].cameras.CAM_FRONT.image"),
        ({"frames": [frame(cameras={"CAM_FRONT": camera(image=None)})]}, "invalid_field", "frames[0].cameras.CAM_FRONT"),
        ({"frames": [frame(cameras={"CAM_FRONT": camera(intrinsics=K[:2])})]}, "bad_intrinsics", "frames[0].cameras.CAM_FRONT.intrinsics"),
        ({"frames": [frame(cameras={"CAM_FRONT": camera(cam_to_ego=[[1, 0, 0]] * 4)})]}, "bad_pose", "frames[0].cameras.CAM_FRONT.cam_to_ego[0]"),
        ({"frames": [frame(ego_to_global=EYE4[:3])]}, "bad_pose", "frames[0].ego_to_global"),
        ({"frames": [frame(ego_status=[0.0] * 8)]}, "bad_ego_status", "frames[0].ego_status"),
        ({"frames": [frame(timestamp="soon")]}, "bad_timestamp", "frames[0].timestamp"),
        ({"frames": [frame(colour="red")]}, "unknown_field", "frames[0].colour"),
        ({"frames": [{k: v for k, v in frame().items() if k != "timestamp"}]}, "missing_field", "frames[0].timestamp"),
        ({"frames": []}, "invalid_field", "frames"),
        ({"frames": [frame(), frame(cameras={"CAM_FRONT": camera(post_tran=[0, 0])})]}, "bad_augmentation", "frames[1].cameras.CAM_FRONT.post_tran"),
    ],
)
def test_schema_errors_name_the_field(body, code, field):
    assert parse_error(body) == (code, field)


def test_non_finite_values_are_refused():
    pose = [row[:] for row in EYE4]
    pose[0][3] = math.inf
    with pytest.raises(ValidationError) as info:
        PlanRequest.model_validate({"frames": [frame(ego_to_global=pose)]})
    err = from_validation_error(info.value)
    assert (err.code, err.field) == ("bad_pose", "frames[0].ego_to_global[0][3]")
    text = json.dumps({"frames": [frame(ego_to_global=EYE4)]}).replace('"timestamp": 1.5', '"timestamp": NaN')
    with pytest.raises(ValidationError) as info:
        PlanRequest.model_validate_json(text)
    assert from_validation_error(info.value).field == "frames[0].timestamp"


def test_image_xor_pixels():
    pixels = {"shape": [2, 2, 3], "data": base64.b64encode(bytes(12)).decode()}
    req = PlanRequest.model_validate_json(json.dumps({"frames": [frame(cameras={"CAM_FRONT": camera(image=None, pixels=pixels)})]}))
    assert req.frames[0].cameras["CAM_FRONT"].pixels.data == bytes(12)
    code, field = parse_error({"frames": [frame(cameras={"CAM_FRONT": camera(pixels=pixels)})]})
    assert field == "frames[0].cameras.CAM_FRONT"


def test_stream_frame_session_is_optional():
    body = frame()
    del body["session_id"]
    assert StreamFrame.model_validate_json(json.dumps(body)).session_id is None


def test_field_path():
    assert field_path(("frames", 0, "cameras", "CAM_FRONT", "image")) == "frames[0].cameras.CAM_FRONT.image"
    assert field_path(()) == ""


def test_reply_models_have_json_schemas():
    for model in (FrameResult, ErrorResponse, PlanRequest, StreamFrame):
        assert model.model_json_schema()["title"] == model.__name__


# --------------------------------------------------------------------------- every number has a range


def _range_of(metadata: list) -> bool:
    """Whether ``metadata`` (of an ``Annotated`` or a field) bounds a number: ge/gt/le/lt, or a
    :class:`RangeChecked` whose every bound is one ``service.validation`` holds."""
    import annotated_types
    from pydantic.fields import FieldInfo

    from service import validation
    from service.schemas import RangeChecked

    known = {f.name for f in dataclasses.fields(validation.PhysicalRanges)} | {f.name for f in dataclasses.fields(validation.InputSpec)}
    bounded = False
    for item in metadata:
        if isinstance(item, FieldInfo):
            bounded |= _range_of(item.metadata)
        elif isinstance(item, (annotated_types.Ge, annotated_types.Gt, annotated_types.Le, annotated_types.Lt, annotated_types.Interval)):
            bounded = True
        elif isinstance(item, RangeChecked):
            unknown = [b for b in item.bounds if b not in known and not callable(getattr(validation, b, None))]
            assert item.bounds and not unknown, f"RangeChecked names bounds service.validation does not hold: {unknown}"
            bounded = True
    return bounded


def numbers_without_range(tp: Any, where: str = "", covered: bool = False) -> Iterator[str]:
    """The numeric fields under ``tp`` (a request model, recursively) that have no range constraint."""
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        base, *metadata = typing.get_args(tp)
        yield from numbers_without_range(base, where, covered or _range_of(metadata))
    elif isinstance(tp, type) and issubclass(tp, BaseModel):
        for name, info in tp.model_fields.items():
            yield from numbers_without_range(info.annotation, f"{tp.__name__}.{name}", _range_of(info.metadata))
    elif tp in (int, float):
        if not covered:
            yield where
    elif origin is Literal or tp in (bool, str, bytes, type(None)):
        return  # no number, or a finite set of them
    else:
        args = typing.get_args(tp)
        assert args, f"{where}: the walk does not know the type {tp!r}"
        for arg in args:  # list[...], dict[...], X | None
            yield from numbers_without_range(arg, where, covered)


@pytest.mark.parametrize("model", [PlanRequest, StreamFrame], ids=lambda m: m.__name__)
def test_every_number_a_client_sends_has_a_range(model):
    assert list(numbers_without_range(model)) == []


def test_the_range_walk_finds_an_unbounded_number():
    class Loose(BaseModel):
        bounded: Annotated[float, Field(ge=0.0, le=1.0)]
        listed: list[Annotated[int, Field(gt=0)]]
        free: dict[str, list[float]] | None = None

    assert list(numbers_without_range(Loose)) == ["Loose.free"]
    with pytest.raises(AssertionError, match="does not hold"):
        list(numbers_without_range(Annotated[float, RangeChecked(("no_such_bound",))]))


# --------------------------------------------------------------------------- strict integers, strict base64


@pytest.mark.parametrize("value", [0.0, 1.0, 2.0])
def test_a_float_command_is_refused_in_both_encodings(value):
    body = {"frames": [frame(command=value)]}
    for parse in (lambda: PlanRequest.model_validate_json(json.dumps(body)), lambda: PlanRequest.model_validate(body)):
        with pytest.raises(ValidationError) as err:
            parse()
        problem = from_validation_error(err.value)
        assert (problem.code, problem.field) == ("unknown_command", "frames[0].command")


def test_base64_must_be_padded_and_complete():
    data = b"\x89PNG fake data"  # 14 bytes: base64 ends in "="
    text = base64.b64encode(data).decode()
    assert text.endswith("=")
    ok = PlanRequest.model_validate_json(json.dumps({"frames": [frame(cameras={"CAM_FRONT": camera(image=text)})]}))
    assert ok.frames[0].cameras["CAM_FRONT"].image == data
    for bad in (text.rstrip("="), text[:-2], text[:5] + "\n" + text[6:], text + "====", "é" * 4):
        body = json.dumps({"frames": [frame(cameras={"CAM_FRONT": camera(image=bad)})]})
        with pytest.raises(ValidationError) as err:
            PlanRequest.model_validate_json(body)
        problem = from_validation_error(err.value)
        assert (problem.code, problem.field) == ("bad_image", "frames[0].cameras.CAM_FRONT.image"), bad
    # msgpack carries bin: bytes pass as they are
    assert PlanRequest.model_validate({"frames": [frame(cameras={"CAM_FRONT": camera(image=data)})]}).frames[0].cameras["CAM_FRONT"].image == data
