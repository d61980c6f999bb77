"""The viewer page in a real browser: Debian's chromium driven by Playwright, a real server.

The page follows a session streamed from the synthetic world and must show every
frame's reply, draw the final trajectory where its waypoints project, survive a
session reset and a server restart on the same port, and log no errors. No browser
is downloaded: the tests fail (not skip) without ``/usr/bin/chromium``
(``make system-deps`` installs it).

``VIEWER_SCREENSHOT=docs/img/viewer.png`` also writes the README's screenshot.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import pytest

from clients import ResWorldClient
from clients.sdk import frame_from_world
from resworld_data.world import RenderConfig, Scene
from resworld_fleet.process import ServerProcess
from tests.service.conftest import SERVER_SETTINGS

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
VIEWPORT = {"width": 1280, "height": 800}
SESSION = "car-view"
# what chromium itself logs while the server is away: the page's reconnect attempts
RESTART_NOISE = ("ERR_CONNECTION_REFUSED", "WebSocket connection to")


@pytest.fixture(scope="module")
def browser():
    assert CHROMIUM.is_file(), f"{CHROMIUM} is missing: install Debian's chromium (make system-deps)"
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        yield b
        b.close()


@pytest.fixture(scope="module")
def scene_frames():
    scene = Scene.generate(seed=4, duration_s=4.0)
    return list(scene.frames(render=RenderConfig(height=96, width=256)))


class Console:
    """Console errors and page errors, each tagged with the phase the test was in."""

    def __init__(self, page):
        self.phase = "start"
        self.errors: list[tuple[str, str, str]] = []
        page.on("console", lambda m: m.type == "error" and self.errors.append((self.phase, m.text, m.location.get("url", ""))))
        page.on("pageerror", lambda e: self.errors.append((self.phase, f"page error: {e}", "")))

    def unexpected(self) -> list[tuple[str, str]]:
        return [
            (phase, text)
            for phase, text, url in self.errors
            if not (phase == "restart" and not text.startswith("page error") and any(n in text for n in RESTART_NOISE))
        ]


def _shown(page, testid: str) -> str:
    return page.locator(f'[data-testid="{testid}"]').inner_text()


def _final_waypoints(page) -> list:
    # the JSON sits in a collapsed <details> (the plan table shows the numbers): its text, not innerText
    return json.loads(page.locator('[data-testid="final-waypoints"]').text_content())


def _wait_timestamp(page, timestamp: float, timeout_ms: float = 30_000) -> None:
    # the cell shows "12.50 s"; data-timestamp holds the frame's timestamp exactly
    page.wait_for_function(
        "(t) => Number(document.querySelector('[data-testid=\"frame-timestamp\"]').dataset.timestamp) === t",
        arg=timestamp,
        timeout=timeout_ms,
    )


def _wait_state(page, state: str, timeout_ms: float = 30_000) -> None:
    page.wait_for_function(
        "(s) => document.querySelector('[data-testid=\"status\"]').dataset.state === s", arg=state, timeout=timeout_ms
    )


def _wait_watching(page, timeout_ms: float = 30_000) -> None:
    """The watch socket is open ("live" needs frames arriving)."""
    page.wait_for_function(
        "() => document.querySelector('[data-testid=\"status\"]').dataset.socket === 'open'", timeout=timeout_ms
    )


def _trajectory_pixels(page, waypoints: list[list[float]]) -> dict:
    """Canvas pixels along the drawn polyline (origin, then each waypoint), plus a control pixel off it."""
    return page.evaluate(
        """(wps) => {
            const v = window.resworldViewer;
            const canvas = document.querySelector('canvas[data-testid="bev"]');
            const ctx = canvas.getContext('2d');
            const px = (x, y) => { const [u, w] = v.project(x, y); return Array.from(ctx.getImageData(Math.floor(u), Math.floor(w), 1, 1).data.slice(0, 3)); };
            const inside = (x, y) => { const [u, w] = v.project(x, y); return u >= 0 && w >= 0 && u < canvas.width && w < canvas.height; };
            const pts = [[0, 0], ...wps];
            const samples = [];
            for (let i = 1; i < pts.length; i++) {
                for (const f of [0.25, 0.5, 0.75, 1.0]) {
                    const x = pts[i - 1][0] + f * (pts[i][0] - pts[i - 1][0]);
                    const y = pts[i - 1][1] + f * (pts[i][1] - pts[i - 1][1]);
                    samples.push({x, y, inside: inside(x, y), rgb: px(x, y)});
                }
            }
            return {samples, control: px(v.view.xMin + 0.5, v.view.yMin + 1.0), final: v.colors.final, background: v.colors.background};
        }""",
        waypoints,
    )


def _stream(url: str, frames, start: int, stop: int, **kwargs) -> list:
    with ResWorldClient(url) as client:
        return [client.plan(frame_from_world(f, session_id=SESSION, **kwargs)) for f in frames[start:stop]]


def test_viewer_follows_a_session_through_reset_and_restart(browser, warp_model, scene_frames, tmp_path):
    page = browser.new_page(viewport=VIEWPORT)
    console = Console(page)
    sockets: list[str] = []
    page.on("websocket", lambda ws: sockets.append(ws.url))
    first = ServerProcess(warp_model.model_dir, SERVER_SETTINGS)
    with first:
        page.goto(f"{first.url}/viewer?session_id={SESSION}")
        _wait_watching(page)
        # the watch stream carries the session key where routers that hash a query parameter look
        assert sockets and all(parse_qs(urlsplit(url).query)["session_id"] == [SESSION] for url in sockets), sockets
        replies = _stream(first.url, scene_frames, 0, 6)
        last = replies[-1]
        _wait_timestamp(page, last.timestamp)
        _wait_state(page, "live")

        # what the page shows is the API's reply for that frame
        assert _shown(page, "session-id") == SESSION
        assert _shown(page, "command") == last.command
        assert _final_waypoints(page) == last.final_waypoints
        assert float(_shown(page, "total-ms")) == pytest.approx(last.timing.total_ms, abs=0.006)
        assert page.locator('[data-testid="cameras"] img').count() == len(warp_model.cameras)

        # the final trajectory is drawn where its waypoints project; off it, the background
        drawn = _trajectory_pixels(page, last.final_waypoints)
        inside = [s for s in drawn["samples"] if s["inside"]]
        assert len(inside) >= len(drawn["samples"]) // 2, "the trajectory leaves the panel"
        for s in inside:
            assert max(abs(a - b) for a, b in zip(s["rgb"], drawn["final"])) <= 12, s
            assert s["rgb"] != drawn["background"]
        assert drawn["control"] == drawn["background"]

        shot = tmp_path / "viewer.png"
        page.screenshot(path=str(shot))
        assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        if os.environ.get("VIEWER_SCREENSHOT"):
            page.screenshot(path=os.environ["VIEWER_SCREENSHOT"])

        # a client reset restarts the session's clock; the page says why
        (reset,) = _stream(first.url, scene_frames, 0, 1, reset=True)
        _wait_timestamp(page, reset.timestamp)
        assert _shown(page, "reset-reason") == "client_reset"
        assert _final_waypoints(page) == reset.final_waypoints
        assert console.unexpected() == []

        console.phase = "restart"
    _wait_state(page, "reconnecting")
    with ServerProcess(warp_model.model_dir, SERVER_SETTINGS, port=first.port) as second:
        _wait_watching(page, timeout_ms=60_000)
        console.phase = "after"
        replies = _stream(second.url, scene_frames, 6, 9)
        _wait_timestamp(page, replies[-1].timestamp)
        assert _final_waypoints(page) == replies[-1].final_waypoints
        assert _shown(page, "reset-reason") == "none"
        first_after = replies[0]
        assert first_after.history.reset and first_after.history.reset_reason == "session_start"
    assert console.unexpected() == []
    page.close()


def test_viewer_lists_live_sessions_and_links_to_them(browser, warp_model, scene_frames):
    page = browser.new_page(viewport=VIEWPORT)
    console = Console(page)
    with ServerProcess(warp_model.model_dir, {**SERVER_SETTINGS, "RESWORLD_API_KEY": "s3cret"}) as server:
        with ResWorldClient(server.url, api_key="s3cret") as client:
            client.plan(frame_from_world(scene_frames[0], session_id="listed-1"))
        page.goto(f"{server.url}/viewer?token=s3cret")
        link = page.locator('[data-testid="sessions"] a', has_text="listed-1")
        link.wait_for(timeout=30_000)
        assert _shown(page, "sessions-scope") == "This replica's sessions."  # no shared store: the list says whose
        link.click()
        page.wait_for_url("**session_id=listed-1**", timeout=30_000)
        _wait_watching(page)
        assert "session_id=listed-1" in page.url and "token=s3cret" in page.url
        with ResWorldClient(server.url, api_key="s3cret") as client:
            reply = client.plan(frame_from_world(scene_frames[1], session_id="listed-1"))
        _wait_timestamp(page, reply.timestamp)
        assert _final_waypoints(page) == reply.final_waypoints

        # a wrong token is refused for good: an error, no reconnect loop
        page.goto(f"{server.url}/viewer?session_id=listed-1&token=wrong")
        _wait_state(page, "error")
        assert "unauthorized" in _shown(page, "status")
    # the refused page's fetch of /v1/sessions is a 401 that chromium logs; nothing else may appear
    assert [e for e in console.unexpected() if "401" not in e[1]] == []
    page.close()
