"""``resworld drive --record DIR``: each episode and method as an MCAP file, read back with the ``mcap`` reader.

One short episode (1.5 s: three planner calls) of the served ``model`` (the seeded
random-init tiny export, in process) and of the ``reference`` baseline. Each file
holds the Foxglove schemas, one channel per camera for the served method, and one
message per planner call on ``/tf``, ``/plan``, ``/scene``, ``/timing`` and
``/scores``, log times increasing; ``world -> ego`` is the simulator's pose, the
images are the request's own bytes, the plan is the one driven.
"""

from __future__ import annotations

import contextlib
import json

import numpy as np
import pytest
from mcap.reader import make_reader

from resworld_drive import cli
from resworld_drive.cli import DriveConfig, observers, run_drive
from resworld_drive.planners import ServiceTarget
from tests.clients.test_record import _decoder
from tests.drive.test_cli import SMALL_WORLD

CONFIG = DriveConfig(scenes=1, seed=11, methods=("model", "reference"), timeout_s=1.5, route_length_m=150.0,
                     world=SMALL_WORLD, pdm_every=0)
PER_CALL = ("/tf", "/plan", "/scene", "/timing", "/scores")


@pytest.fixture(scope="module")
def recorded(export_tiny, tmp_path_factory):
    tiny = export_tiny("warp")
    out = tmp_path_factory.mktemp("record")
    target = ServiceTarget(model_dir=tiny.model_dir, intra_op_threads=1)
    with contextlib.ExitStack() as stack:
        taps, connect = observers(CONFIG, target, None, out / "episodes", stack)
        run = run_drive(CONFIG, target, connect=connect, observe=taps)
    return tiny, out / "episodes", run


def _read(path):
    """(summary, metadata, [(topic, message, decoded body)]): protobuf with the descriptors the file carries."""
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        fh.seek(0)
        decoders: dict[int, object] = {}
        messages = []
        for schema, channel, message in make_reader(fh).iter_messages(log_time_order=False):
            if schema.encoding == "protobuf":
                body = decoders.setdefault(schema.id, _decoder(schema))(message.data)
            else:
                body = json.loads(message.data)
            messages.append((channel.topic, message, body))
    return summary, metadata, messages


def test_one_file_per_episode_and_method_with_every_channel(recorded):
    tiny, directory, run = recorded
    records = {r.method: r for r in run.records}
    episode = run.summary["episode_ids"][0]
    assert sorted(p.name for p in directory.iterdir()) == [f"{episode}.model.mcap", f"{episode}.reference.mcap"]
    for method, record in records.items():
        calls = len(record.result.latencies_s)
        assert calls == 3
        summary, metadata, messages = _read(directory / f"{episode}.{method}.mcap")
        topics = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
        cameras = {f"/camera/{name}" for name in tiny.cameras} if method == "model" else set()
        assert topics == {
            **{c: "foxglove.CompressedImage" for c in cameras},
            "/tf": "foxglove.FrameTransforms", "/plan": "foxglove.SceneUpdate", "/scene": "foxglove.SceneUpdate",
            "/timing": "resworld.DriveStepInfo", "/scores": "resworld.RunningScores", "/events": "foxglove.Log",
        }
        counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
        for topic in (*PER_CALL, *cameras):
            assert counts[topic] == calls, (method, topic)
        # log times: monotone per channel, and the planner inputs' timestamps
        by_topic: dict[str, list[int]] = {}
        for topic, m, _ in messages:
            by_topic.setdefault(topic, []).append(m.log_time)
        for topic, times in by_topic.items():
            assert times == sorted(times) and len(set(times)) == len(times), topic
        assert by_topic["/tf"] == [round(t * 1e9) for t in record.result.plan_times_s]
        meta = metadata["recording"]
        assert meta["method"] == method and meta["episode_id"] == episode and meta["end_reason"] == record.result.end_reason
        assert meta["session_id"] == (f"{episode}.model" if method == "model" else "")
        assert int(meta["frames"]) == calls


def test_the_ego_transform_is_the_simulators_pose(recorded):
    _, directory, run = recorded
    for record in run.records:
        _, _, messages = _read(directory / f"{record.episode_id}.{record.method}.mcap")
        tfs = [body for topic, _, body in messages if topic == "/tf"]
        ego = record.result.ego
        rear = ego.reference_xy()  # the rear axle: the ego frame's origin
        steps = np.round(record.result.plan_times_s / 0.1).astype(int)
        for tf, k in zip(tfs, steps):
            world_ego, ego_planning = tf.transforms
            assert (world_ego.parent_frame_id, world_ego.child_frame_id) == ("world", "ego")
            assert (ego_planning.parent_frame_id, ego_planning.child_frame_id) == ("ego", "planning")
            assert world_ego.translation.x == pytest.approx(rear[k, 0], abs=1e-9)
            assert world_ego.translation.y == pytest.approx(rear[k, 1], abs=1e-9)
            q = world_ego.rotation
            assert 2 * np.arctan2(q.z, q.w) == pytest.approx(np.angle(np.exp(1j * ego.heading[k])), abs=1e-9)


def test_images_plans_scene_and_scores_are_what_was_driven(recorded):
    _, directory, run = recorded
    for record in run.records:
        _, _, messages = _read(directory / f"{record.episode_id}.{record.method}.mcap")
        images = [body for topic, _, body in messages if topic.startswith("/camera/")]
        if record.method == "model":
            assert images and all(i.format == "png" and i.data.startswith(b"\x89PNG") for i in images)
        plans = [body for topic, _, body in messages if topic == "/plan"]
        for update, driven in zip(plans, record.result.plans):
            final = next(e for e in update.entities if e.id == "final")
            xy = np.array([[p.x, p.y] for p in final.lines[0].points])
            assert np.allclose(xy, driven) and final.frame_id == "planning"
            assert ({e.id for e in update.entities} == {"final", "prior"}) == (record.method == "model")
        scenes = [body for topic, _, body in messages if topic == "/scene"]
        for update in scenes:
            ids = {e.id for e in update.entities}
            assert ids == {"lanes", "route", "reference", "driven", "agents/vehicle", "agents/pedestrian", "agents/static"}
            assert sum(len(e.cubes) for e in update.entities if e.id.startswith("agents/")) > 0
            assert all(e.frame_id == "planning" for e in update.entities)
        scores = [body for topic, _, body in messages if topic == "/scores"]
        assert [s["step"] for s in scores] == [0, 1, 2]
        assert all(0.0 <= s["route_completion"] <= 1.0 for s in scores) and scores[-1]["route_completion"] > 0
        timing = [body for topic, _, body in messages if topic == "/timing"]
        assert [t["planner_latency_ms"] for t in timing] == pytest.approx(1e3 * record.result.latencies_s)
        assert all((t["timing"] is not None) == (record.method == "model") for t in timing)


def test_a_record_path_that_is_a_file_is_refused(tmp_path, capsys):
    file = tmp_path / "file"
    file.write_text("")
    code = cli.main(["--scenes", "1", "--seed", "1", "--methods", "constant_velocity", "--json", str(tmp_path / "d.json"),
                     "--record", str(file)])
    assert code == 2 and "not a directory" in capsys.readouterr().err
    code = cli.main(["--scenes", "1", "--seed", "1", "--methods", "constant_velocity", "--json", str(tmp_path / "d.json"),
                     "--watch", "nowhere"])
    assert code == 2 and "--watch must be [HOST:]PORT" in capsys.readouterr().err
    code = cli.main(["--scenes", "1", "--seed", "1", "--methods", "constant_velocity", "--json", str(tmp_path / "d.json"),
                     "--watch", "0", "--watch-speed", "-1"])
    assert code == 2 and "--watch-speed -1.0: must be a finite number >= 0" in capsys.readouterr().err
