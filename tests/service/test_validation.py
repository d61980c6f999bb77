"""Frame checks that need the manifest or geometry (no model needed)."""

from __future__ import annotations

import base64
import io
import json

import numpy as np
import pytest
from PIL import Image

from resworld.geometry import can_bus_row
from service.errors import InvalidInput, PayloadTooLarge
from service.schemas import PlanFrame
from service.validation import InputSpec, PhysicalRanges, check_intrinsics, frame_digest, prepare_frame

CAMS = ("CAM_A", "CAM_B")
HW = (8, 12)
SPEC = InputSpec(CAMS, HW, 10_000)
K = [[10.0, 0.0, 6.0], [0.0, 10.0, 4.0], [0.0, 0.0, 1.0]]


def png(h=HW[0], w=HW[1], value=7) -> str:
    buf = io.BytesIO()
    Image.fromarray(np.full((h, w, 3), value, np.uint8)).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def frame(**changes) -> dict:
    f = {
        "session_id": "s",
        "timestamp": 0.0,
        "command": 2,
        "ego_to_global": np.eye(4).tolist(),
        "cameras": {c: {"image": png(value=i), "intrinsics": K, "cam_to_ego": np.eye(4).tolist()} for i, c in enumerate(CAMS)},
    }
    f.update(changes)
    return f


def prepare(f: dict):
    return prepare_frame(PlanFrame.model_validate_json(json.dumps(f)), SPEC, "frames[0]")


def test_good_frame_in_manifest_order():
    f = frame()
    f["cameras"] = dict(reversed(list(f["cameras"].items())))  # order in the request does not matter
    prepared = prepare(f)
    out, ms = prepared.frame, prepared.decode_ms
    assert out.images.shape == (2, *HW, 3) and ms >= 0
    assert out.images[0, 0, 0, 0] == 0 and out.images[1, 0, 0, 0] == 1  # CAM_A first, as the manifest says
    np.testing.assert_array_equal(out.post_rot, np.repeat(np.eye(3)[None], 2, 0))
    np.testing.assert_array_equal(out.post_tran, np.zeros((2, 3)))
    np.testing.assert_array_equal(out.can_bus_row, can_bus_row(np.eye(4)))


def cam_change(name: str, **changes) -> dict:
    f = frame()
    f["cameras"][name].update(changes)
    return f


def rotated_pose(deg: float = 0.0, scale: float = 1.0) -> list:
    p = np.eye(4)
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    p[:2, :2] = [[c * scale, -s], [s, c]]
    return p.tolist()


@pytest.mark.parametrize(
    "f,code,field",
    [
        ({**frame(), "cameras": {"CAM_A": frame()["cameras"]["CAM_A"]}}, "missing_camera", "frames[0].cameras.CAM_B"),
        ({**frame(), "cameras": {**frame()["cameras"], "CAM_Z": frame()["cameras"]["CAM_A"]}}, "unknown_camera", "frames[0].cameras.CAM_Z"),
        (frame(ego_to_global=rotated_pose(scale=1.1)), "bad_pose", "frames[0].ego_to_global"),
        (frame(ego_to_global=(np.eye(4) * 2).tolist()), "bad_pose", "frames[0].ego_to_global"),
        (frame(ego_to_global=np.diag([1.0, 1.0, -1.0, 1.0]).tolist()), "bad_pose", "frames[0].ego_to_global"),
        (cam_change("CAM_B", cam_to_ego=rotated_pose(scale=0.5)), "bad_pose", "frames[0].cameras.CAM_B.cam_to_ego"),
        (cam_change("CAM_A", intrinsics=[[-10.0, 0, 6], [0, 10, 4], [0, 0, 1]]), "bad_intrinsics", "frames[0].cameras.CAM_A.intrinsics"),
        (cam_change("CAM_A", intrinsics=[[10.0, 0, 6], [0, 0, 4], [0, 0, 1]]), "bad_intrinsics", "frames[0].cameras.CAM_A.intrinsics"),
        (cam_change("CAM_A", intrinsics=[[10.0, 0, 6], [0, 10, 4], [0, 0, 2]]), "bad_intrinsics", "frames[0].cameras.CAM_A.intrinsics"),
        (cam_change("CAM_A", intrinsics=[[10.0, 1, 6], [0, 10, 4], [0, 0, 1]]), "bad_intrinsics", "frames[0].cameras.CAM_A.intrinsics"),
        (cam_change("CAM_A", post_rot=np.zeros((3, 3)).tolist()), "bad_augmentation", "frames[0].cameras.CAM_A.post_rot"),
        (cam_change("CAM_B", image=png(h=9)), "wrong_image_size", "frames[0].cameras.CAM_B.image"),
        (cam_change("CAM_B", image=base64.b64encode(b"not an image").decode()), "bad_image", "frames[0].cameras.CAM_B.image"),
    ],
)
def test_bad_frames(f, code, field):
    with pytest.raises(InvalidInput) as info:
        prepare(f)
    assert (info.value.code, info.value.field, info.value.status) == (code, field, 422)


def test_too_many_pixels():
    with pytest.raises(PayloadTooLarge) as info:
        prepare(cam_change("CAM_A", image=png(h=1000, w=100)))
    assert (info.value.code, info.value.field, info.value.status) == ("too_many_pixels", "frames[0].cameras.CAM_A.image", 413)


def test_raw_pixels():
    data = np.arange(HW[0] * HW[1] * 3, dtype=np.uint8).tobytes()
    out = prepare(cam_change("CAM_A", image=None, pixels={"shape": [*HW, 3], "data": base64.b64encode(data).decode()})).frame
    assert out.images[0].tobytes() == data


def test_intrinsics_helper():
    check_intrinsics(np.array(K), "k")
    with pytest.raises(InvalidInput):
        check_intrinsics(np.full((3, 3), np.nan), "k")


HUGE = 1e300  # finite, so the schema's finiteness check lets it through


def translated(x: float) -> list:
    p = np.eye(4)
    p[0, 3] = x
    return p.tolist()


@pytest.mark.parametrize(
    "f,code,field",
    [
        (cam_change("CAM_A", intrinsics=[[HUGE, 0, 6], [0, 10, 4], [0, 0, 1]]), "bad_intrinsics", "frames[0].cameras.CAM_A.intrinsics"),
        (cam_change("CAM_A", intrinsics=[[10, 0, HUGE], [0, 10, 4], [0, 0, 1]]), "bad_intrinsics", "frames[0].cameras.CAM_A.intrinsics"),
        (cam_change("CAM_B", post_rot=(np.eye(3) * HUGE).tolist()), "bad_augmentation", "frames[0].cameras.CAM_B.post_rot"),
        (cam_change("CAM_B", post_tran=[HUGE, 0.0, 0.0]), "bad_augmentation", "frames[0].cameras.CAM_B.post_tran"),
        (cam_change("CAM_A", cam_to_ego=translated(HUGE)), "bad_pose", "frames[0].cameras.CAM_A.cam_to_ego"),
        (cam_change("CAM_A", cam_to_ego=translated(150.0)), "bad_pose", "frames[0].cameras.CAM_A.cam_to_ego"),
        (frame(ego_to_global=translated(HUGE)), "bad_pose", "frames[0].ego_to_global"),
        (frame(ego_status=[HUGE] * 9), "bad_ego_status", "frames[0].ego_status"),
        (frame(ego_status=[0.0] * 6 + [120.0, 0.0, 0.0]), "bad_ego_status", "frames[0].ego_status"),
        (frame(ego_status=[0.0] * 3 + [0.0, 0.0, 20.0] + [0.0] * 3), "bad_ego_status", "frames[0].ego_status"),
        (frame(timestamp=HUGE), "bad_timestamp", "frames[0].timestamp"),
    ],
)
def test_finite_but_implausible_numbers_are_refused(f, code, field):
    with pytest.raises(InvalidInput) as info:
        prepare(f)
    assert (info.value.code, info.value.field, info.value.status) == (code, field, 422)
    assert "within" in info.value.message


def test_ranges_are_configurable_and_inclusive():
    f = cam_change("CAM_A", cam_to_ego=translated(150.0))
    spec = InputSpec(CAMS, HW, 10_000, ranges=PhysicalRanges(max_abs_camera_offset_m=150.0))
    prepare_frame(PlanFrame.model_validate_json(json.dumps(f)), spec, "frames[0]")  # exactly at the bound: fine


def test_digest_is_the_content_of_the_frame():
    def digest(f: dict) -> str:
        return frame_digest(PlanFrame.model_validate_json(json.dumps(f)))

    base = digest(frame())
    assert digest(frame()) == base == prepare(frame()).digest
    assert digest({**frame(), "session_id": "other"}) == base  # addressing is not content
    changed = [
        frame(timestamp=0.5),
        frame(command=1),
        frame(reset=True),
        frame(ego_status=[0.0] * 9),
        cam_change("CAM_B", image=png(value=9)),
        cam_change("CAM_A", intrinsics=[[11.0, 0.0, 6.0], [0.0, 10.0, 4.0], [0.0, 0.0, 1.0]]),
        cam_change("CAM_A", post_tran=[0.0, 0.0, 0.0]),  # explicit zero differs from absent
    ]
    assert len({digest(f) for f in changed} | {base}) == len(changed) + 1


def logged(pose: np.ndarray) -> dict:
    from resworld.geometry import quaternion_wxyz

    return {"translation": pose[:3, 3].tolist(), "rotation": quaternion_wxyz(pose[:3, :3]).tolist()}


def yawed(degrees: float, x: float = 0.0) -> np.ndarray:
    a = np.radians(degrees)
    p = np.eye(4)
    p[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    p[0, 3] = x
    return p


@pytest.mark.parametrize(
    "record,field,what",
    [
        (logged(yawed(0.0, x=1e38)), "frames[0].can_bus_pose.translation", "within"),
        (logged(yawed(0.0, x=-1e300)), "frames[0].can_bus_pose.translation", "within"),
        (logged(yawed(0.0, x=5.01)), "frames[0].can_bus_pose.translation", "m from ego_to_global"),
        (logged(yawed(5.1)), "frames[0].can_bus_pose.rotation", "degrees from ego_to_global"),
        (logged(yawed(180.0)), "frames[0].can_bus_pose.rotation", "degrees from ego_to_global"),
    ],
)
def test_can_bus_pose_in_range_and_near_the_pose(record, field, what):
    with pytest.raises(InvalidInput) as info:
        prepare(frame(can_bus_pose=record))
    assert (info.value.code, info.value.field) == ("bad_pose", field)
    assert what in info.value.message


def test_can_bus_pose_within_the_tolerance_is_accepted():
    for record in (logged(yawed(0.0, x=5.0)), logged(yawed(4.9)), logged(yawed(-4.9, x=-3.0))):
        prepare(frame(can_bus_pose=record))
    # the logged sign of the quaternion is kept: -q is the same rotation
    record = logged(yawed(2.0))
    record["rotation"] = [-v for v in record["rotation"]]
    prepare(frame(can_bus_pose=record))


@pytest.mark.parametrize(
    "intrinsics,post_rot,post_tran",
    [
        ([[1e-300, 0, 6], [0, 10, 4], [0, 0, 1]], None, None),  # positive, yet no lens
        ([[0.5, 0, 6], [0, 10, 4], [0, 0, 1]], None, None),  # under 0.05 x the longer side (12 px)
        ([[700.0, 0, 6], [0, 10, 4], [0, 0, 1]], None, None),  # over 50 x 12 px on the input image
        ([[10.0, 0, 6], [0, 10, 4], [0, 0, 1]], None, [30.0, 0.0, 0.0]),  # principal point 3 widths right of the image
        ([[10.0, 0, 6], [0, 10, -9], [0, 0, 1]], None, None),  # principal point above the image by more than its height
    ],
)
def test_intrinsics_are_checked_on_the_input_image(intrinsics, post_rot, post_tran):
    changes = {"intrinsics": intrinsics}
    if post_rot is not None:
        changes["post_rot"] = post_rot
    if post_tran is not None:
        changes["post_tran"] = post_tran
    with pytest.raises(InvalidInput) as info:
        prepare(cam_change("CAM_A", **changes))
    assert (info.value.code, info.value.field) == ("bad_intrinsics", "frames[0].cameras.CAM_A.intrinsics")


def test_intrinsics_of_a_larger_original_are_fine_once_resized():
    # 1000 px on the original, resized by 0.01: 10 px on the 12 x 8 input image
    resized = [[0.01, 0, 0], [0, 0.01, 0], [0, 0, 1]]
    prepare(cam_change("CAM_A", intrinsics=[[1000.0, 0, 600], [0, 1000.0, 400], [0, 0, 1]], post_rot=resized))


@pytest.mark.parametrize("det", [1e-9, 9.9e-5, 1.01e4])
def test_post_rot_determinant_has_bounds(det):
    s = det**0.5
    f = cam_change("CAM_A", post_rot=[[s, 0, 0], [0, s, 0], [0, 0, 1]])  # checked before the intrinsics it scales
    with pytest.raises(InvalidInput) as info:
        prepare(f)
    assert (info.value.code, info.value.field) == ("bad_augmentation", "frames[0].cameras.CAM_A.post_rot")
    assert "det(post_rot)" in info.value.message
