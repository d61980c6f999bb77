"""The drive methods one by one: baselines by their definitions, served ones against a real server.

* constant velocity holds the ego status speed straight ahead;
* the ego-MLP's CAN-bus matrix is the service's (``service.sessions.select_history``
  picking rows, ``resworld.geometry.can_bus_matrix`` stacking them);
* a served method sends the frame the SDK builds (PNG, the simulated ego status, or
  zeros for ``model_no_ego``), restarts its session on the first frame, drives the
  final or the prior trajectory of the reply, and in process plans what a real
  ``resworld serve`` plans, to the bit.
"""

from __future__ import annotations

import types

import numpy as np
import pytest

from clients.sdk import APIError
from resworld.geometry import can_bus_matrix, can_bus_row
from resworld_drive.planners import (
    METHODS,
    CanBusHistory,
    ConstantVelocityPlanner,
    EgoMLPPlanner,
    PlannerFactory,
    ServiceConnection,
    ServicePlanner,
    ServiceTarget,
    parse_methods,
    session_id_for,
)
from resworld_drive.types import Planner, PlannerInput
from resworld_fleet.process import ServerProcess
from service.sessions import HistoryPolicy, select_history


def planner_input(frame, step: int, timestamp: float, episode_id: str = "ep-0") -> PlannerInput:
    return PlannerInput(
        episode_id=episode_id,
        step=step,
        timestamp=timestamp,
        camera_names=tuple(frame.camera_names),
        images=frame.images,
        intrinsics=frame.intrinsics,
        cam_to_ego=frame.cam_to_ego,
        post_rot=frame.post_rot,
        post_tran=frame.post_tran,
        ego_to_global=frame.ego_to_global,
        ego_status=frame.ego_status,
        command=int(frame.command),
    )


def bare_input(ego_status: np.ndarray, pose: np.ndarray, timestamp: float, command: int = 2) -> PlannerInput:
    """A camera-less input (the baselines never look at images)."""
    empty = np.zeros((0,))
    return PlannerInput("ep", 0, timestamp, (), np.zeros((0, 1, 1, 3), np.uint8), empty, empty, empty, empty, pose, ego_status, command)


def yaw_pose(x: float, y: float, yaw: float) -> np.ndarray:
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    pose[:2, 3] = (x, y)
    return pose


def test_constant_velocity_holds_the_speed_straight_ahead():
    status = np.array([1.0, 0.3, 0, 0, 0, 0.2, 7.5, 0, 0])
    plan = ConstantVelocityPlanner().plan(bare_input(status, yaw_pose(3.0, -2.0, 1.2), 4.0))
    np.testing.assert_allclose(plan[:, 0], 0.0)
    np.testing.assert_allclose(plan[:, 1], 7.5 * np.array([0.5, 1.0, 1.5, 2.0, 2.5, 3.0]))
    stopped = ConstantVelocityPlanner().plan(bare_input(np.zeros(9), np.eye(4), 0.0))
    np.testing.assert_array_equal(stopped, np.zeros((6, 2)))


class RecordingMLP:
    """Stands in for EgoMLP to see the CAN-bus matrix it is given."""

    def __init__(self):
        self.seen: list[tuple[np.ndarray, int]] = []

    def plan(self, can_bus: np.ndarray, command: int) -> np.ndarray:
        self.seen.append((can_bus.copy(), command))
        return np.cumsum(np.full((6, 2), 0.5), axis=0)


def test_ego_mlp_gets_the_can_bus_matrix_the_service_would_build():
    rng = np.random.default_rng(3)
    history = CanBusHistory(num_frames=3, spacing_s=0.5, tolerance_s=0.15)
    policy = HistoryPolicy(num_frames=3, spacing_s=0.5, tolerance_s=0.15)
    mlp = RecordingMLP()
    planner = EgoMLPPlanner(mlp, history)
    planner.start("ep")
    # replanning every 0.5 s, then an irregular stretch where some slots have no frame in tolerance
    times = [0.0, 0.5, 1.0, 1.5, 1.8, 2.45, 3.3]
    cached, expected = [], []
    for k, ts in enumerate(times):
        pose = yaw_pose(2.0 * ts, 0.3 * ts, 0.05 * ts + (3.1 if k == 6 else 0.0))
        status = rng.normal(size=9)
        row = can_bus_row(pose, status)
        _, chosen = select_history(cached, ts, policy)
        expected.append(can_bus_matrix(np.stack([row] + [c.can_bus_row if c else row for c in chosen])))
        planner.plan(bare_input(status, pose, ts, command=k % 3))
        cached.append(types.SimpleNamespace(timestamp=ts, can_bus_row=row))
    assert len(mlp.seen) == len(times)
    for (got, command), want, k in zip(mlp.seen, expected, range(len(times))):
        assert got.shape == (3, 18) and got.dtype == np.float32
        np.testing.assert_array_equal(got, want)
        assert command == k % 3
    # the first frame has no history: the current frame stands in, so no motion between rows
    first = mlp.seen[0][0]
    np.testing.assert_array_equal(first[1], first[2])
    assert np.all(first[:, 0:3] == 0.0) and np.all(first[:, 17] == 0.0)
    # the frame after the 0.85 s gap (t = 3.3 s) finds nothing near 2.8 s and stands in for that slot
    last = mlp.seen[-1][0]
    assert np.all(last[0, 0:3] == 0.0) and not np.all(last[1, 0:3] == 0.0)


def test_method_names_are_checked():
    assert parse_methods("reference, constant_velocity") == ("reference", "constant_velocity")
    with pytest.raises(ValueError, match="unknown 'modle'"):
        parse_methods("model,modle")
    with pytest.raises(ValueError, match="twice"):
        parse_methods("model,model")
    with pytest.raises(ValueError, match="at least one"):
        parse_methods(" , ")
    with pytest.raises(ValueError, match="needs the service"):
        PlannerFactory().make("model")
    assert isinstance(PlannerFactory().make("constant_velocity"), Planner)
    assert set(METHODS) == {"model", "prior", "model_no_ego", "constant_velocity", "ego_mlp", "reference"}


def test_service_target_needs_exactly_one_place(tmp_path):
    with pytest.raises(ValueError, match="exactly one"):
        ServiceTarget()
    with pytest.raises(ValueError, match="exactly one"):
        ServiceTarget(url="http://x", model_dir=tmp_path)
    with pytest.raises(ValueError, match="model_dir: no manifest.json"):
        ServiceTarget(model_dir=tmp_path)
    with pytest.raises(ValueError, match="image_format"):
        ServiceTarget(url="http://x", image_format="bmp")


@pytest.fixture(scope="module")
def drive_frames(export_tiny):
    """Four 2 Hz frames of a small synthetic scene at the tiny model's input size."""
    from resworld_data.world import RenderConfig, Scene, WorldConfig

    manifest = export_tiny("warp").manifest
    small = WorldConfig(grid_size=(3, 3), num_vehicles=8, num_parked=4, num_pedestrians=4, warmup_s=2.0)
    scene = Scene.generate(0, config=small, duration_s=2.0)
    render = RenderConfig(height=manifest.image_height, width=manifest.image_width)
    return [scene.frame(i, "keyframe", render) for i in range(4)]


def drive(planner: ServicePlanner, frames, episode_id: str) -> list[np.ndarray]:
    planner.start(episode_id)
    plans = [planner.plan(planner_input(f, i, 0.5 * i, episode_id)) for i, f in enumerate(frames)]
    planner.finish()
    return plans


def test_served_methods_plan_the_same_in_process_and_through_a_server(export_tiny, drive_frames):
    model_dir = export_tiny("warp").model_dir
    runs = {}
    with ServerProcess(model_dir, {"RESWORLD_INTRA_OP_THREADS": "1"}) as server:
        for where, target in (("served", ServiceTarget(url=server.url)), ("in_process", ServiceTarget(model_dir=model_dir, intra_op_threads=1))):
            with ServiceConnection(target) as conn:
                factory = PlannerFactory(connection=conn)
                planners = {m: factory.make(m) for m in ("model", "prior", "model_no_ego")}
                runs[where] = {m: drive(p, drive_frames, "ep-7") for m, p in planners.items()}
                with pytest.raises(APIError) as gone:  # finish() deleted the episode's session
                    conn.client.get_session(session_id_for("ep-7", "model"))
                assert gone.value.status == 404
                # a re-run of the same episode restarts the session instead of being refused
                runs[where + "_again"] = {"model": drive(factory.make("model"), drive_frames, "ep-7")}
    for m in ("model", "prior", "model_no_ego"):
        for a, b in zip(runs["served"][m], runs["in_process"][m]):
            np.testing.assert_array_equal(a, b)
    for a, b in zip(runs["served"]["model"], runs["served_again"]["model"]):
        np.testing.assert_array_equal(a, b)
    # three different things are driven: final, prior, and final without ego status
    assert not np.array_equal(runs["served"]["model"][-1], runs["served"]["prior"][-1])
    assert not np.array_equal(runs["served"]["model"][-1], runs["served"]["model_no_ego"][-1])


def test_served_frames_are_the_sdk_frames(export_tiny, drive_frames):
    from clients.sdk import frame_from_world

    target = ServiceTarget(model_dir=export_tiny("warp").model_dir, intra_op_threads=1)
    with ServiceConnection(target) as conn:
        factory = PlannerFactory(connection=conn)
        model, no_ego = factory.make("model"), factory.make("model_no_ego")
        for p in (model, no_ego):
            p.start("ep-1")
        f = drive_frames[1]
        sent = model.frame(planner_input(f, 0, 0.0, "ep-1"))
        # raw pixels by default: the rendered pixels, nothing encoded
        sdk = frame_from_world(f, session_id=session_id_for("ep-1", "model"), image_format="raw", timestamp=0.0, reset=True)
        assert sent == sdk and all(c.pixels is not None and c.image is None for c in sent.cameras.values())
        blind = no_ego.frame(planner_input(f, 0, 0.0, "ep-1"))
        assert blind.ego_status == [0.0] * 9 and blind.session_id == "ep-1.model_no_ego"
        assert blind.cameras == sent.cameras
