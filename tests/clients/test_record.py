"""``resworld record`` against a real ``resworld serve`` (tiny export), read back with the ``mcap`` reader.

The recorder runs as the real command in a subprocess; the tests wait (bounded) for the
line it prints once its watch is open, then stream a synthetic scene to the session and
decode every channel with the schemas the file carries (protobuf descriptors for the
Foxglove ones, a JSON Schema for ``/timing``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import jsonschema
import numpy as np
from foxglove import messages as fg
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from clients import record
from clients.record import EgoOdometry, SessionClock, ego_xy
from clients.sdk import FrameResult, ResWorldClient, frame_from_world
from resworld.geometry import relative_pose
from resworld_fleet.process import free_port
from tests.clients.conftest import API_KEY, ROOT
from tests.conftest import pose

CONNECT_TIMEOUT_S = 30.0
FOXGLOVE = {
    "/tf": "foxglove.FrameTransforms",
    "/plan": "foxglove.SceneUpdate",
    "/bev": "foxglove.Grid",
    "/events": "foxglove.Log",
}


# --------------------------------------------------------------------------- helpers


class Recorder:
    """``resworld record`` in a subprocess; ``__init__`` returns once it says it records (its watch is open).

    The recorder prints that line after the server's hello, which the server sends once
    the watcher is registered; stdout is read on a thread so every wait is bounded.
    """

    def __init__(self, server, session_id: str, out: Path, *extra: str):
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
        self.stderr = open(out.with_suffix(".stderr"), "w+")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "resworld_cli", "record", "--url", server.url, "--session-id", session_id,
             "--out", str(out), "--api-key", API_KEY, *extra],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=self.stderr, text=True,
        )
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()
        self.stdout: list[str] = []
        deadline = time.monotonic() + CONNECT_TIMEOUT_S
        while not any(line.startswith("recording session") for line in self.stdout):
            try:
                line = self.lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                self.proc.kill()
                raise AssertionError(f"the recorder did not connect within {CONNECT_TIMEOUT_S:g} s: {self.finish()}") from None
            if line is None:
                raise AssertionError(f"the recorder exited before connecting: {self.finish()}")
            self.stdout.append(line)

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line)
        self.lines.put(None)

    def finish(self, timeout_s: float = 60.0) -> tuple[int, str, str]:
        """Wait for the recorder to exit: (exit code, all its stdout, its stderr)."""
        code = self.proc.wait(timeout_s)
        self.reader.join(timeout_s)
        while not self.lines.empty():
            line = self.lines.get()
            if line is not None:
                self.stdout.append(line)
        self.stderr.seek(0)
        err = self.stderr.read()
        self.stderr.close()
        return code, "".join(self.stdout), err


def _stream(server, session_id: str, frames) -> list[FrameResult]:
    with ResWorldClient(server.url, api_key=API_KEY) as client, client.stream(session_id) as stream:
        return [stream.send(f) for f in frames]


def _decoder(schema):
    """``bytes -> message`` for a protobuf schema, from the FileDescriptorSet the file carries."""
    files = list(descriptor_pb2.FileDescriptorSet.FromString(schema.data).file)
    pool = descriptor_pool.DescriptorPool()
    added: set[str] = set()
    while files:  # dependencies first
        ready = [f for f in files if set(f.dependency) <= added]
        assert ready, f"{schema.name}: unresolvable descriptor dependencies"
        for f in ready:
            pool.Add(f)
            added.add(f.name)
            files.remove(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name)).FromString


def _read(path: Path):
    """(summary, {topic: [(log_time, publish_time, decoded message)]}, {topic: schema})."""
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        decoders: dict[int, object] = {}
        by_topic: dict[str, list] = {c.topic: [] for c in summary.channels.values()}
        schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema.encoding == "protobuf":
                decode = decoders.setdefault(schema.id, _decoder(schema))
                body = decode(message.data)
            else:
                body = json.loads(message.data)
            by_topic[channel.topic].append((message.log_time, message.publish_time, body))
    return summary, by_topic, schemas


def _planar(x: float, y: float, yaw: float) -> np.ndarray:
    return pose(x, y, yaw)


def _tf_pose(tf_message) -> np.ndarray:
    (world,) = [t for t in tf_message.transforms if (t.parent_frame_id, t.child_frame_id) == ("world", "ego")]
    yaw = 2.0 * math.atan2(world.rotation.z, world.rotation.w)
    return _planar(world.translation.x, world.translation.y, yaw)


def _xy_yaw(t: np.ndarray) -> np.ndarray:
    return np.array([t[0, 3], t[1, 3], math.atan2(t[1, 0], t[0, 0])])


# --------------------------------------------------------------------------- a recording


def test_record_writes_every_frame_on_foxglove_channels(server, world_frames, model_info, tmp_path):
    out = tmp_path / "rec-1.mcap"
    started_ns = time.time_ns()
    recorder = Recorder(server, "rec-1", out, "--frames", "6")
    frames = [frame_from_world(world_frames[i]) for i in range(4)]
    # a client reset back to t = 0: the log times must still increase
    frames += [frame_from_world(world_frames[4], timestamp=0.0, reset=True), frame_from_world(world_frames[5], timestamp=world_frames[1].timestamp)]
    replies = _stream(server, "rec-1", frames)
    code, stdout, stderr = recorder.finish()
    assert code == 0, stderr
    assert "6 frames" in stdout and "no global ego pose" in stdout

    summary, topics, schemas = _read(out)
    assert summary is not None and summary.chunk_indexes and summary.statistics is not None
    assert summary.statistics.message_count == sum(len(m) for m in topics.values())
    cameras = [f"/camera/{name}" for name in model_info.cameras]
    assert sorted(t for t in topics if t.startswith("/camera/")) == sorted(cameras)
    assert {t: schemas[t].name for t in FOXGLOVE} == FOXGLOVE
    assert {schemas[t].name for t in cameras} == {"foxglove.CompressedImage"}
    assert schemas["/timing"].encoding == "jsonschema" and summary.channels[next(
        c for c, ch in summary.channels.items() if ch.topic == "/timing")].message_encoding == "json"

    per_frame = [*cameras, "/tf", "/plan", "/bev", "/timing"]
    counts = summary.statistics.channel_message_counts
    by_id = {ch.topic: cid for cid, ch in summary.channels.items()}
    assert {t: counts[by_id[t]] for t in per_frame} == {t: 6 for t in per_frame}
    for topic in per_frame:
        log_times = [m[0] for m in topics[topic]]
        assert all(b > a for a, b in zip(log_times, log_times[1:])), f"{topic}: {log_times}"
        assert all(started_ns <= m[1] <= time.time_ns() for m in topics[topic]), "publish time is the receive time"
    assert [m[0] for m in topics["/timing"][:4]] == [round(f.timestamp * 1e9) for f in world_frames[:4]]

    # the camera images are the thumbnails as sent
    for topic in cameras:
        image = topics[topic][0][2]
        assert image.format == "jpeg" and image.data[:3] == b"\xff\xd8\xff"

    # /plan: the final trajectory's points are the reply's final waypoints, every mode is named
    for (_, _, update), reply in zip(topics["/plan"], replies):
        entities = {e.id: e for e in update.entities}
        assert {"final", "prior", "history", "cached"} <= set(entities) and len([e for e in entities if e.startswith("mode/")]) == 2
        final = entities["final"]
        assert final.frame_id == "planning" and {kv.key: kv.value for kv in final.metadata}["command"] == reply.command
        points = np.array([[p.x, p.y] for p in final.lines[0].points])
        np.testing.assert_allclose(points, reply.final_waypoints, rtol=1e-6, atol=1e-6)
        prior = np.array([[p.x, p.y] for p in entities["prior"].lines[0].points])
        np.testing.assert_allclose(prior, reply.prior_waypoints, rtol=1e-6, atol=1e-6)
        colours = {(e.lines[0].color.r, e.lines[0].color.g, e.lines[0].color.b) for e in update.entities if e.lines}
        assert len(colours) >= 3

    # /tf: world -> ego is odometry from the cached positions: relative poses of the frames before the reset are the world's
    poses = [_tf_pose(m[2]) for m in topics["/tf"]]
    truth = [world_frames[i].ego_to_global for i in range(4)]
    for a, b in [(1, 2), (1, 3), (2, 3)]:
        np.testing.assert_allclose(_xy_yaw(np.linalg.inv(poses[a]) @ poses[b]), _xy_yaw(relative_pose(truth[a], truth[b])), atol=1e-6)
    planning = [t for t in topics["/tf"][0][2].transforms if t.child_frame_id == "planning"][0]
    assert planning.parent_frame_id == "ego" and math.isclose(planning.rotation.z, -math.sqrt(0.5))

    # /bev: the heatmap as a grid, the norms and the bytes as sent
    grid = topics["/bev"][0][2]
    assert grid.frame_id == "planning" and grid.column_count == 32 and len(grid.data) == grid.row_stride * 32
    assert [f.name for f in grid.fields] == ["norm", "intensity"]

    # /timing validates against its own JSON Schema; /events logs both resets
    schema = json.loads(schemas["/timing"].data)
    for _, _, info in topics["/timing"]:
        jsonschema.validate(info, schema)
    assert [i["history"]["reset_reason"] for _, _, i in topics["/timing"]] == ["session_start", None, None, None, "client_reset", None]
    assert [i["timing"]["total_ms"] for _, _, i in topics["/timing"]] == [r.timing.total_ms for r in replies]
    events = [m[2].message for m in topics["/events"]]
    assert any("session_start" in e for e in events) and any("client_reset" in e for e in events)


def test_sigterm_finishes_the_file(server, world_frames, tmp_path):
    out = tmp_path / "rec-2.mcap"
    recorder = Recorder(server, "rec-2", out)
    _stream(server, "rec-2", [frame_from_world(world_frames[i]) for i in range(2)])
    recorder.proc.send_signal(signal.SIGTERM)
    code, stdout, stderr = recorder.finish(30.0)
    assert code == 0, stderr
    assert "stopped by a signal" in stdout
    summary, topics, _ = _read(out)
    assert summary is not None and summary.statistics is not None and summary.chunk_indexes
    written = {len(topics[t]) for t in ("/tf", "/plan", "/timing")}
    assert len(written) == 1 and written <= {0, 1, 2}


# --------------------------------------------------------------------------- errors


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    record.add_arguments(parser)
    return record.run(parser.parse_args(argv))


def test_a_refused_session_names_it_and_fails(server, tmp_path, capsys):
    out = tmp_path / "bad.mcap"
    code = _run(["--url", server.url, "--session-id", "no such session", "--out", str(out), "--api-key", API_KEY])
    err = capsys.readouterr().err
    assert code != 0 and "'no such session'" in err and "bad_session_id" in err
    assert not out.exists()


def test_argument_and_connection_errors(server, tmp_path, capsys):
    assert _run(["--url", server.url, "--session-id", "a", "--out", str(tmp_path / "a.mcap"), "--frames", "0"]) == 2
    assert "--frames must be at least 1" in capsys.readouterr().err
    missing = tmp_path / "nowhere" / "a.mcap"
    assert _run(["--url", server.url, "--session-id", "a", "--out", str(missing)]) == 2
    assert "does not exist" in capsys.readouterr().err
    port = free_port()
    assert _run(["--url", f"http://127.0.0.1:{port}", "--session-id", "a", "--out", str(tmp_path / "a.mcap")]) == 1
    assert f"cannot reach the server at http://127.0.0.1:{port}" in capsys.readouterr().err
    assert _run(["--url", server.url, "--session-id", "a", "--out", str(tmp_path / "a.mcap")]) == 1
    assert "unauthorized" in capsys.readouterr().err  # no --api-key


# --------------------------------------------------------------------------- clock and odometry


def test_session_clock_is_strictly_increasing_through_a_reset():
    clock = SessionClock()
    times = [clock.log_time(t) for t in (0.0, 0.5, 1.0, 0.0, 0.5)]
    assert times == [0, 500_000_000, 1_000_000_000, 1_100_000_000, 1_600_000_000]
    assert SessionClock().log_time(-2.0) == 0


def test_odometry_is_exact_on_an_arc_and_restarts_at_a_reset():
    speed, yaw_rate, yaw0 = 8.0, 0.3, 0.7

    def world(t: float) -> np.ndarray:
        r, yaw = speed / yaw_rate, yaw0 + yaw_rate * t
        return pose(10 + r * (math.sin(yaw) - math.sin(yaw0)), -5 - r * (math.cos(yaw) - math.cos(yaw0)), yaw)

    times = [i / 12 for i in range(8)]
    odometry, estimates = EgoOdometry(), []
    for k, t in enumerate(times):
        cached = []
        for s in times[max(0, k - 3): k + 1]:  # the session keeps the last four frames
            x, y = relative_pose(world(t), world(s))[:2, 3]
            cached.append((s, (float(x), float(y))))
        p, how = odometry.update(t, cached, reset=False)
        estimates.append(_planar(p.x, p.y, p.yaw))
        assert how == ("anchor" if k == 0 else "arc" if k == 1 else "aligned")
    for a, b in [(0, 1), (0, 7), (3, 6)]:
        np.testing.assert_allclose(
            _xy_yaw(np.linalg.inv(estimates[a]) @ estimates[b]), _xy_yaw(relative_pose(world(times[a]), world(times[b]))), atol=1e-9
        )
    last = odometry.last
    p, how = odometry.update(0.0, [(0.0, (0.0, 0.0))], reset=True)
    assert how == "anchor" and (p.x, p.y, p.yaw) == (last.x, last.y, last.yaw)
    assert ego_xy([1.0, 2.0]) == (2.0, -1.0)  # planning x right, y forward -> ego x forward, y left


def test_bev_grid_puts_each_cell_where_the_planning_frame_has_it():
    from service.watch import heatmap_payload

    norm = np.zeros((30, 60), np.float32)  # rows: ego y over -15..15, columns: ego x over -30..30
    norm[25, 50] = 3.0  # ego (x, y) = (20.5, 10.5): planning (-10.5, 20.5)
    message = record.bev_message(heatmap_payload(norm, (-30.0, 30.0), (-15.0, 15.0)), record.to_stamp(0))
    grid = _decoder(fg.Grid.get_schema())(message.encode())
    assert grid.column_count == 30 and grid.frame_id == "planning"
    data = np.frombuffer(grid.data, dtype=[("norm", "<f4"), ("intensity", "u1")]).reshape(-1, grid.column_count)
    r, c = np.unravel_index(np.argmax(data["norm"]), data.shape)
    x = grid.pose.position.x + (c + 0.5) * grid.cell_size.x
    y = grid.pose.position.y + (r + 0.5) * grid.cell_size.y  # a Grid's rows run along +y
    assert (x, y) == (-10.5, 20.5) and data["intensity"][r, c] == 255
    assert math.isclose(float(data["norm"][r, c]), 3.0, rel_tol=1e-6)
