"""``resworld drive --watch``: the scene a drive episode publishes, its hub, and the page drawing it.

The scene of each replanning step is checked against the simulator it came from,
recomputed here another way: the agents and the route put back into the world frame
with the ego's 4x4 pose, the reference path against the reference planner driving
the same state, the running scores against the closed-loop score of the episode's own
trajectory cut at that step. The hub drops a slow watcher's oldest scenes, counted,
and never waits. In Debian's chromium (Playwright, no browser download) the page of a
served episode (``--model-dir``: the drive serves the service and the scenes on one
origin) draws the scene and shows the published route completion, with no console error.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading
import time

import numpy as np
import pytest

from resworld_data.world import RenderConfig
from resworld_drive import scoring
from resworld_drive.cli import DriveConfig, observers, run_drive
from resworld_drive.episode import EpisodeConfig, PlanStep, run_episode
from resworld_drive.planners import ServiceTarget
from resworld_drive.reference import ReferencePlanner
from resworld_drive.scoring import EgoTrajectory, PENALTIES
from resworld_drive.watch import (
    AGENT_KINDS,
    SceneBuilder,
    SceneConfig,
    SceneEntry,
    SceneFrame,
    SceneHub,
    SceneRefused,
    SceneTap,
    WatchAddress,
    crop,
    to_planning,
    viewer_url,
)
from resworld_drive.world import EpisodeSpec, EpisodeWorld
from tests.drive.test_cli import SMALL_WORLD
from tests.service.test_viewer import VIEWPORT, browser  # noqa: F401  (fixture)

TOKEN_RENDER = RenderConfig(height=8, width=16)


class Keep:
    """A scene sink that keeps every (step, scene) and how it finished."""

    def __init__(self) -> None:
        self.steps: list[tuple[PlanStep, SceneFrame]] = []
        self.finished: list = []

    def write(self, step: PlanStep, scene: SceneFrame) -> None:
        self.steps.append((step, scene))

    def finish(self, result, scores) -> None:
        self.finished.append((result, scores))


@pytest.fixture(scope="module")
def driven():
    """The reference planner through 2 s of one small episode, every scene kept."""
    world = EpisodeWorld.build(EpisodeSpec(seed=(3, 0), route_length_m=150.0, timeout_s=2.0, world=SMALL_WORLD))
    keep = Keep()
    tap = SceneTap(SceneBuilder("ep.reference", world.episode_id, "reference", None), None, [keep])
    result = run_episode(world, ReferencePlanner(), EpisodeConfig(render=TOKEN_RENDER), observer=tap)
    return world, result, keep


def _planning(pose4: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """World xy (N, 2) to the planning frame with the 4x4 ego pose (ego x forward, y left -> (-y, x))."""
    h = np.column_stack([xy, np.zeros(len(xy)), np.ones(len(xy))])
    ego = (np.linalg.inv(pose4) @ h.T).T
    return np.column_stack([-ego[:, 1], ego[:, 0]])


def test_every_step_publishes_one_scene_in_the_planning_frame(driven):
    world, result, keep = driven
    assert len(keep.steps) == len(result.plan_times_s) == 4
    assert keep.finished and keep.finished[0][0] is result and keep.finished[0][1].end_reason == result.end_reason
    cfg = SceneConfig()
    (x0, x1), (y0, y1) = cfg.x_range_m, cfg.y_range_m
    for k, (step, scene) in enumerate(keep.steps):
        pose4 = step.state.ego_to_global()
        assert scene.step == k and scene.timestamp == step.inp.timestamp == 0.5 * k
        assert scene.pose == (step.state.x, step.state.y, step.state.heading)
        # the agents: where the simulator has them now, in the planning frame, yaw from planning +x
        boxes, speed = step.traffic.agents(step.t)
        expected = _planning(pose4, boxes[:, :2])
        near = ((expected[:, 0] > x0 + 15) & (expected[:, 0] < x1 - 15) & (expected[:, 1] > y0 + 15) & (expected[:, 1] < y1 - 15))
        assert near.sum() >= 1, "the small world has agents near the ego"
        for i in np.flatnonzero(near):
            j = np.flatnonzero(np.all(np.isclose(scene.agents[:, :2], expected[i], atol=1e-9), axis=1))
            assert len(j) == 1, f"agent {i} missing from the scene"
            yaw = np.angle(np.exp(1j * (boxes[i, 4] - step.state.heading + np.pi / 2)))
            assert np.isclose(scene.agents[j[0], 4], yaw) and scene.agents[j[0], 2] == boxes[i, 2]
            assert scene.agent_kind[j[0]] == step.traffic.kind[i] and scene.agent_speed[j[0]] == speed[i]
        # the route: points of the world's route, inside the crop
        for part in scene.route:
            assert part.shape[1] == 2 and len(part) >= 2
            assert np.all((part[:, 0] >= x0) & (part[:, 0] <= x1) & (part[:, 1] >= y0) & (part[:, 1] <= y1))
        route_planning = _planning(pose4, world.route.xy)
        for p in np.concatenate(scene.route):
            assert np.min(np.linalg.norm(route_planning - p, axis=1)) < 1e-9
        # the ego drives along a lane: a lane centre passes within half a lane width of its rear axle
        nearest = min(np.min(np.linalg.norm(c, axis=1)) for c in scene.lane_centres)
        assert nearest < world.scene.road_map.lane_width / 2
        assert len(scene.lane_lines) > len(scene.lane_centres) > 0
        # the reference planner drives this episode: its path from this state is the plan
        assert scene.reference.shape == (6, 2) and np.array_equal(scene.reference, scene.plan)
        # the driven path: every state so far, ending at the ego
        assert len(scene.driven) == len(step.states) and np.allclose(scene.driven[-1], 0.0)
        assert np.allclose(scene.driven, _planning(pose4, np.array([[s.x, s.y] for s in step.states])))


def test_the_running_scores_are_the_closed_loop_score_so_far(driven):
    world, result, keep = driven
    for step, scene in keep.steps[1:]:
        n = len(step.states)  # the trajectory up to now
        ego = EgoTrajectory(time_s=result.ego.time_s[:n], xy=result.ego.xy[:n], heading=result.ego.heading[:n],
                            speed=result.ego.speed[:n], length=result.ego.length, width=result.ego.width,
                            rear_axle_offset_m=result.ego.rear_axle_offset_m)
        agents = scoring.AgentTracks(boxes=result.agents.boxes[:n], valid=result.agents.valid[:n],
                                     speed=result.agents.speed[:n], kind=result.agents.kind)
        signals = scoring.Signals(stop_lines=result.signals.stop_lines, red=result.signals.red[:n])
        closed = scoring.score_closed_loop(ego, agents, result.map, signals, result.route_length_m)
        s = scene.scores
        assert s.route_completion == pytest.approx(closed.route_completion, abs=1e-12) and s.route_completion > 0
        assert s.progress_m == pytest.approx(closed.progress_m, abs=1e-9)
        assert s.infractions == closed.counts() and set(s.infractions) == set(PENALTIES)
        assert s.driving_score == pytest.approx(closed.driving_score, abs=1e-12)
        assert s.latency_ms == pytest.approx(1e3 * result.latencies_s[scene.step])
        assert s.budget_ms == 1000.0 and s.route_length_m == result.route_length_m
        assert s.pdm is not None and 0.0 <= s.pdm.pdms <= 1.0
    first = keep.steps[0][1].scores
    assert first.route_completion == 0.0 and first.step == 0


def test_the_scene_message_has_the_shapes_the_page_reads(driven):
    _, _, keep = driven
    msg = json.loads(json.dumps(keep.steps[-1][1].message(), allow_nan=False))
    assert msg["type"] == "scene" and msg["key"] == "ep.reference" and msg["session_id"] is None
    assert len(msg["reference"]) == 6 and all(len(p) == 2 for p in msg["reference"])
    assert msg["driven"][-1] == [0.0, 0.0]
    assert all(len(line) >= 2 and all(len(p) == 2 for p in line) for line in msg["lanes"]["lines"] + msg["route"])
    kinds = {a["kind"] for a in msg["agents"]}
    assert kinds <= set(AGENT_KINDS.values()) and "vehicle" in kinds
    for a in msg["agents"]:
        corners = np.array(a["corners"])
        assert corners.shape == (4, 2)
        # front-left, front-right, rear-right, rear-left: sides of the box's length and width
        assert np.linalg.norm(corners[0] - corners[3]) == pytest.approx(a["length"], abs=0.02)
        assert np.linalg.norm(corners[0] - corners[1]) == pytest.approx(a["width"], abs=0.02)
    assert set(msg["scores"]) >= {"route_completion", "infractions", "pdm", "latency_ms", "driving_score"}


def test_crop_and_frames():
    line = np.array([[0.0, 0.0], [0.0, 10.0], [0.0, 100.0], [0.0, 20.0], [0.0, 21.0]])
    parts = crop([line], (-1.0, 1.0), (-1.0, 50.0))
    assert [p.tolist() for p in parts] == [[[0.0, 0.0], [0.0, 10.0]], [[0.0, 20.0], [0.0, 21.0]]]
    # a point 10 m ahead of an ego heading +y in the world is 10 m forward (planning y), 0 right
    assert np.allclose(to_planning((5.0, 5.0, np.pi / 2), np.array([[5.0, 15.0], [4.0, 5.0]])), [[0.0, 10.0], [-1.0, 0.0]])
    assert WatchAddress.parse("8765") == WatchAddress("127.0.0.1", 8765)
    assert WatchAddress.parse("0.0.0.0:0") == WatchAddress("0.0.0.0", 0)
    for bad in ("x", "host:", ":80", "70000"):
        with pytest.raises(ValueError, match="--watch"):
            WatchAddress.parse(bad)
    assert viewer_url("http://h:1", "ep-1.model", "ep-1.model", None) == \
        "http://h:1/viewer?session_id=ep-1.model&scene=%2Fv1%2Fscenes%2Fep-1.model"
    assert viewer_url("http://svc:8000/", "ep-1.reference", None, "http://127.0.0.1:9", "k") == \
        "http://svc:8000/viewer?scene=ws%3A%2F%2F127.0.0.1%3A9%2Fv1%2Fscenes%2Fep-1.reference&token=k"


def test_the_hub_drops_a_slow_watchers_oldest_scenes_and_never_waits():
    hub = SceneHub(queue_messages=2, max_watchers=1)
    hub.announce(SceneEntry("ep.model", "ep", "model", "ep.model"))
    hub.announce(SceneEntry("ep.reference", "ep", "reference", None))
    assert hub.publish("ep.model", {"type": "scene", "n": 0}) == 0  # nobody watches: nothing queued

    async def watch() -> list:
        watcher, replay = hub.open("ep.model", asyncio.get_running_loop())
        assert [json.loads(t)["n"] for t in replay] == [0]
        assert hub.watching("ep.model") and not hub.watching("ep.reference")
        with pytest.raises(SceneRefused, match="limit"):
            hub.open("ep.reference", asyncio.get_running_loop())
        for n in range(1, 6):  # five scenes while the watcher reads none
            assert hub.publish("ep.model", {"type": "scene", "n": n}) == 1
        got = [await watcher.next() for _ in range(2)]
        hub.shutdown()  # the drive stopping: the stream ends
        assert await watcher.next() is None
        hub.close(watcher)
        return got

    got = asyncio.run(watch())
    assert [(json.loads(t)["n"], dropped) for t, dropped in got] == [(4, 3), (5, 3)]
    assert not hub.watching("ep.model")
    hello = hub.hello("ep.model")
    assert hello["known"] and [m["method"] for m in hello["methods"]] == ["model", "reference"]
    assert [(e["episode_id"], e["method"]) for e in hello["episodes"]] == [("ep", "model")]
    assert not hub.hello("ep.other")["known"]
    with pytest.raises(SceneRefused, match="key"):
        asyncio.run(_open(hub, "bad key/"))


async def _open(hub: SceneHub, key: str):
    return hub.open(key, asyncio.get_running_loop())


def test_an_unwatched_episode_builds_no_scene(driven):
    world, _, _ = driven
    hub = SceneHub()
    tap = SceneTap(SceneBuilder("ep.cv", world.episode_id, "constant_velocity", None), hub)
    built = []
    tap.builder.build = lambda step: built.append(step)  # noqa: E731  (must not be called)
    result = run_episode(world, ReferencePlanner(), EpisodeConfig(render=TOKEN_RENDER), observer=tap)
    assert built == [] and len(result.plan_times_s) == 4


# --------------------------------------------------------------------------- the page, in chromium


def _wait(predicate, what: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_the_page_draws_a_served_episode_with_its_scene(browser, export_tiny):  # noqa: F811
    tiny = export_tiny("warp")
    config = DriveConfig(scenes=1, seed=11, methods=("model", "reference"), timeout_s=1.5, route_length_m=150.0,
                         world=SMALL_WORLD, pdm_every=0)
    target = ServiceTarget(model_dir=tiny.model_dir, intra_op_threads=1)
    lines: list[str] = []
    kept: dict[str, Keep] = {}
    with contextlib.ExitStack() as stack:
        taps, connect = observers(config, target, WatchAddress("127.0.0.1", 0), None, stack, lines.append)
        taps.sink = lambda entry: kept.setdefault(entry.key, Keep())
        episode = config.specs()[0].episode_id
        key = f"{episode}.model"
        entry = SceneEntry(key, episode, "model", key)
        url = taps.url(entry)
        assert url.startswith("http://127.0.0.1:") and f"session_id={key}" in url
        page = browser.new_page(viewport=VIEWPORT)
        errors: list[str] = []
        page.on("console", lambda m: m.type == "error" and errors.append(m.text))
        page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
        page.goto(url)
        # the page watches the session and the scene before the episode drives
        page.wait_for_function("() => document.querySelector('[data-testid=\"status\"]').dataset.socket === 'open'")
        page.wait_for_function("() => window.resworldViewer.scene.socketState === 'open'")
        _wait(lambda: taps.hub.watching(key), "the scene watcher")

        run: dict = {}
        thread = threading.Thread(target=lambda: run.update(out=run_drive(config, target, connect=connect, observe=taps)))
        thread.start()
        thread.join(timeout=300)
        assert not thread.is_alive() and "out" in run
        assert lines and lines[0].startswith(f"watch: episode {episode} (model first): http://127.0.0.1:")

        scenes = [scene for _, scene in kept[key].steps]
        assert [s.timestamp for s in scenes] == [0.0, 0.5, 1.0]
        last = scenes[-1]
        page.wait_for_function("(t) => Number(document.querySelector('[data-testid=\"frame-timestamp\"]').dataset.timestamp) === t", arg=1.0)
        page.wait_for_function("() => document.querySelector('[data-testid=\"scene-state\"]').textContent.startsWith('ended')")
        shown = page.locator('[data-testid="scene-route-completion"]')
        assert float(shown.get_attribute("data-value")) == last.scores.route_completion
        assert f"{100 * last.scores.route_completion:.1f} %" in shown.text_content()
        assert page.locator('[data-testid="scene-scores"]').is_visible()
        methods = page.locator('[data-testid="scene-methods"] a')
        assert methods.all_text_contents() == ["model", "reference"]
        assert methods.nth(0).get_attribute("aria-current") == "page"
        assert "scene=%2Fv1%2Fscenes%2F" + f"{episode}.reference" in methods.nth(1).get_attribute("href")
        assert page.locator('[data-testid="scene-episodes"] a').all_text_contents() == [episode]
        legend = page.locator('[data-testid="legend"]').text_content()
        for name in ("route", "lane boundaries", "vehicle", "reference planner", "driven path"):
            assert name in legend, name
        assert page.locator('[data-testid="scene-summary"]').text_content().startswith("scene at 1.00 s")
        # the reference path is drawn: its yellow at its last waypoint's diamond
        x, y = last.reference[-1]
        colour = page.evaluate(
            """([x, y]) => {
                const v = window.resworldViewer, [px, py] = v.project(x, y);
                const d = document.querySelector('[data-testid="bev"]').getContext('2d').getImageData(Math.round(px) - 6, Math.round(py) - 6, 13, 13).data;
                let best = 0;
                for (let i = 0; i < d.length; i += 4) best = Math.max(best, Math.min(d[i], d[i + 1]) - d[i + 2]);
                return best;
            }""",
            [float(x), float(y)],
        )
        assert colour > 100, "no yellow (reference planner) mark at the reference's last waypoint"
        # turning the reference layer off takes it (and its legend entry) away
        page.locator('[data-testid="scene-layers"] input[data-layer="reference"]').uncheck()
        assert "reference planner" not in page.locator('[data-testid="legend"]').text_content()
        page.close()
    assert errors == [], errors
    summary = run["out"].summary
    assert summary["service"]["where"] == "in_process"


def test_a_baselines_page_is_served_by_the_drive_and_draws_the_scene_alone(browser):  # noqa: F811
    config = DriveConfig(scenes=1, seed=3, methods=("reference",), timeout_s=1.5, route_length_m=150.0,
                         world=SMALL_WORLD, pdm_every=0)
    kept: dict[str, Keep] = {}
    with contextlib.ExitStack() as stack:
        taps, connect = observers(config, None, WatchAddress("127.0.0.1", 0), None, stack, lambda line: None)
        taps.sink = lambda entry: kept.setdefault(entry.key, Keep())
        episode = config.specs()[0].episode_id
        key = f"{episode}.reference"
        url = taps.url(SceneEntry(key, episode, "reference", None))
        assert "session_id" not in url and "scene=%2Fv1%2Fscenes%2F" in url  # the drive's own page, no session
        page = browser.new_page(viewport=VIEWPORT)
        errors: list[str] = []
        page.on("console", lambda m: m.type == "error" and errors.append(m.text))
        page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
        page.goto(url)
        page.wait_for_function("() => window.resworldViewer.scene.socketState === 'open'")
        _wait(lambda: taps.hub.watching(key), "the scene watcher")
        run_drive(config, None, connect=connect, observe=taps)
        last = kept[key].steps[-1][1]
        page.wait_for_function("() => document.querySelector('[data-testid=\"scene-state\"]').textContent.startsWith('ended')")
        shown = page.locator('[data-testid="scene-route-completion"]').get_attribute("data-value")
        assert float(shown) == last.scores.route_completion
        # with no watched session the scene's plan is drawn as the plan: orange at its last waypoint
        x, y = last.plan[-1]
        orange = page.evaluate(
            """([x, y]) => {
                const [px, py] = window.resworldViewer.project(x, y);
                const d = document.querySelector('[data-testid="bev"]').getContext('2d').getImageData(Math.round(px) - 2, Math.round(py) - 2, 5, 5).data;
                let n = 0;
                for (let i = 0; i < d.length; i += 4) if (d[i] > 200 && d[i + 1] > 90 && d[i + 1] < 160 && d[i + 2] < 90) n += 1;
                return n;
            }""",
            [float(x), float(y)],
        )
        assert orange > 0, "the plan's last waypoint is not drawn"
        page.close()
    assert errors == [], errors


def test_a_watched_episode_runs_at_the_watch_speed_and_an_unwatched_one_never_waits():
    """``--watch-speed``: while a page watches, step t waits until (t - t0) / speed of wall time has passed."""
    from resworld_drive.watch import Pacer

    now = [100.0]
    waits: list[float] = []

    def sleep(s: float) -> None:
        waits.append(s)
        now[0] += s

    pacer = Pacer(2.0, clock=lambda: now[0], sleep=sleep)
    pacer.wait(3.0)  # the first watched step anchors
    now[0] += 0.1  # the step computed for 0.1 s
    pacer.wait(3.5)  # 0.5 s of episode at 2x = 0.25 s of wall time: 0.15 s left
    assert waits == pytest.approx([0.15])
    now[0] += 1.0  # slower than the pace: no wait
    pacer.wait(4.0)
    assert len(waits) == 1
    pacer.wait(None)  # unwatched: no wait, and the next watched step anchors afresh
    pacer.wait(9.0)
    assert len(waits) == 1
    with pytest.raises(ValueError, match="must be > 0"):
        Pacer(0.0)
