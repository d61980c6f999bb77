"""The viewer page's own behaviour in a real browser (Debian's chromium, Playwright, a real server).

The plan table shows the API's waypoints; the status says ``not found``, ``live``
only while frames arrive, and ``stale``/``reconnecting`` once the server is gone;
pause keeps the shown frame while new ones are kept, and the scrubber shows an
earlier kept frame; at phone width the page is one column no wider than the screen;
a too-long session id is told its limit. ``tests/service/test_viewer.py`` covers the
drawing, resets and a server restart.
"""

from __future__ import annotations


import pytest

from clients import ResWorldClient
from clients.sdk import frame_from_world
from resworld_fleet.process import ServerProcess
from service.schemas import COMMANDS, SESSION_ID_MAX_LENGTH
from tests.service.conftest import SERVER_SETTINGS
from tests.service.test_viewer import RESTART_NOISE, VIEWPORT, browser, scene_frames  # noqa: F401  (fixtures)

PHONE = {"width": 390, "height": 844}
SESSION = "page-view"


@pytest.fixture(scope="module")
def server(warp_model):
    """One server for the module; the last test stops it."""
    process = ServerProcess(warp_model.model_dir, SERVER_SETTINGS)
    with process:
        yield process


class Console:
    """Console and page errors, less chromium's lines for what the page expects to fail."""

    def __init__(self, page):
        self.errors: list[tuple[str, str]] = []
        self.server_gone = False
        page.on("console", lambda m: m.type == "error" and self.errors.append((m.text, m.location.get("url", ""))))
        page.on("pageerror", lambda e: self.errors.append((f"page error: {e}", "")))

    def unexpected(self) -> list[str]:
        return [
            text
            for text, url in self.errors
            if not (self.server_gone and not text.startswith("page error") and any(n in text for n in RESTART_NOISE))
        ]


def _testid(page, testid: str):
    return page.locator(f'[data-testid="{testid}"]')


def _state(page) -> str:
    return _testid(page, "status").get_attribute("data-state")


def _wait_js(page, expression: str, arg=None, timeout_ms: float = 30_000) -> None:
    page.wait_for_function(expression, arg=arg, timeout=timeout_ms)


def _wait_state(page, *states: str, timeout_ms: float = 30_000) -> None:
    _wait_js(page, "(s) => s.includes(document.querySelector('[data-testid=\"status\"]').dataset.state)", list(states), timeout_ms)


def _wait_watching(page) -> None:
    _wait_js(page, "() => document.querySelector('[data-testid=\"status\"]').dataset.socket === 'open'")


def _wait_received(page, n: int) -> None:
    _wait_js(page, "(n) => window.resworldViewer.state.received >= n", n)


def _shown_timestamp(page) -> float:
    return float(_testid(page, "frame-timestamp").get_attribute("data-timestamp"))


def _plan(url: str, frames, session: str, start: int, stop: int) -> list:
    with ResWorldClient(url) as client:
        return [client.plan(frame_from_world(f, session_id=session)) for f in frames[start:stop]]


def _no_sideways_scroll(page) -> dict:
    return page.evaluate("() => ({scroll: document.documentElement.scrollWidth, viewport: window.innerWidth})")


def test_phone_width_long_ids_and_the_session_list(browser, server, scene_frames):  # noqa: F811
    page = browser.new_page(viewport=PHONE)
    console = Console(page)
    long_id = "fleet-car-" + "x" * (SESSION_ID_MAX_LENGTH - 10)
    _plan(server.url, scene_frames, "short-one", 0, 1)
    page.goto(f"{server.url}/viewer?session_id={long_id}")
    _wait_watching(page)
    (reply,) = _plan(server.url, scene_frames, long_id, 0, 1)
    _wait_js(page, "(t) => Number(document.querySelector('[data-testid=\"frame-timestamp\"]').dataset.timestamp) === t", reply.timestamp)

    # one column, nothing wider than the screen
    width = _no_sideways_scroll(page)
    assert width["scroll"] <= PHONE["width"], width
    boxes = page.evaluate(
        """() => ['bev', 'plan-table', 'sessions'].map((id) => {
            const r = document.querySelector(`[data-testid="${id}"]`).getBoundingClientRect();
            return [r.left, r.right, r.top];
        })"""
    )
    assert all(right <= PHONE["width"] for _, right, _ in boxes), boxes
    assert boxes[0][2] < boxes[1][2] < boxes[2][2], "not stacked in one column"

    # the long id is cut with an ellipsis; the whole id is its title
    cell = _testid(page, "session-id")
    assert cell.get_attribute("title") == long_id
    cut = cell.evaluate("(e) => ({overflow: getComputedStyle(e).textOverflow, clipped: e.scrollWidth > e.clientWidth})")
    assert cut == {"overflow": "ellipsis", "clipped": True}, cut

    # the session list filters
    _wait_js(page, "() => document.querySelectorAll('[data-testid=\"sessions\"] a').length >= 2")
    _testid(page, "session-filter").fill("short")
    _wait_js(page, "() => document.querySelectorAll('[data-testid=\"sessions\"] a').length === 1")
    assert _testid(page, "sessions").locator("a").inner_text().startswith("short-one")
    assert _testid(page, "sessions").evaluate("(e) => getComputedStyle(e).overflowY") == "auto"

    # a session id over the limit is told the limit, and no watch is opened for it
    sockets: list[str] = []
    page.on("websocket", lambda ws: sockets.append(ws.url))
    page.goto(f"{server.url}/viewer?session_id={'y' * 200}")
    _wait_state(page, "error")
    assert _testid(page, "status").inner_text() == f"session id too long (at most {SESSION_ID_MAX_LENGTH} characters)"
    assert sockets == []
    assert _no_sideways_scroll(page)["scroll"] <= PHONE["width"]
    assert console.unexpected() == []
    page.close()


def test_plan_table_status_pause_scrub_and_a_stopped_server(browser, server, scene_frames):  # noqa: F811
    page = browser.new_page(viewport=VIEWPORT)
    console = Console(page)

    # a session nobody planned: not found (the watch stays open for its first frame)
    page.goto(f"{server.url}/viewer?session_id=nobody-here")
    _wait_state(page, "not-found")
    assert _testid(page, "status").inner_text().startswith("not found")
    assert _testid(page, "status").get_attribute("aria-live") == "polite"

    page.goto(f"{server.url}/viewer?session_id={SESSION}")
    _wait_watching(page)
    replies = _plan(server.url, scene_frames, SESSION, 0, 5)
    _wait_received(page, 5)
    _wait_state(page, "live")
    assert _testid(page, "status").inner_text() == "live"
    last = replies[-1]
    assert _shown_timestamp(page) == last.timestamp
    assert _testid(page, "frame-timestamp").inner_text() == f"{last.timestamp:.2f} s"

    # the plan table: one row per waypoint of the commanded mode, t, x, y to 2 decimals
    with ResWorldClient(server.url) as client:
        times = client.model().waypoint_times_s
    rows = page.evaluate(
        """() => Array.from(document.querySelectorAll('[data-testid="plan-table"] tbody tr'))
                 .map((tr) => Array.from(tr.cells).map((td) => td.textContent))"""
    )
    assert len(rows) == len(last.final_waypoints) == len(times)
    for row, (x, y), t in zip(rows, last.final_waypoints, times):
        assert len(row) == 5
        assert float(row[0]) == pytest.approx(t, abs=0.005)
        assert float(row[1]) == pytest.approx(x, abs=0.0051)
        assert float(row[2]) == pytest.approx(y, abs=0.0051)
    summary = _testid(page, "plan-summary").inner_text()
    assert summary.startswith(f"{last.command}: ") and f"in {times[-1]:.2f} s" in summary
    legend = _testid(page, "legend").inner_text()
    for name in COMMANDS:
        if name != last.command:
            assert f"other mode: {name}" in legend
    for part in ("final", "prior", "history", "cached", "ego"):
        assert part in legend
    assert float(_testid(page, "heat-min").inner_text()) <= float(_testid(page, "heat-max").inner_text())
    # the first frame of the session is a reset, marked on the timeline
    assert "session_start" in _testid(page, "timeline").get_attribute("aria-label")

    # paused, the shown frame stays while new frames are received and kept
    _testid(page, "pause").click()
    assert _testid(page, "pause").get_attribute("aria-pressed") == "true"
    more = _plan(server.url, scene_frames, SESSION, 5, 8)
    _wait_received(page, 8)
    assert _shown_timestamp(page) == last.timestamp
    assert page.evaluate("() => window.resworldViewer.state.kept.length") == 8
    assert "3 newer" in _testid(page, "frame-position").inner_text()

    # the scrubber shows an earlier kept frame; step forward the next one; resume the newest
    _testid(page, "scrub").fill("1")
    assert _shown_timestamp(page) == replies[1].timestamp
    assert _testid(page, "frame-timestamp").inner_text() == f"{replies[1].timestamp:.2f} s"
    _testid(page, "step-forward").click()
    assert _shown_timestamp(page) == replies[2].timestamp
    _testid(page, "step-back").click()
    _testid(page, "step-back").click()
    assert _shown_timestamp(page) == replies[0].timestamp
    _testid(page, "pause").click()
    assert _shown_timestamp(page) == more[-1].timestamp
    assert console.unexpected() == []

    # the server stops: stale or reconnecting, never live again, and the data dimmed
    page.evaluate(
        """() => {
            window.seenStates = [];
            const el = document.querySelector('[data-testid="status"]');
            new MutationObserver(() => window.seenStates.push(el.dataset.state)).observe(el, {attributes: true, childList: true});
        }"""
    )
    console.server_gone = True
    server.__exit__(None, None, None)
    _wait_state(page, "reconnecting")
    _wait_js(page, "() => document.querySelector('[data-testid=\"status\"]').textContent.includes('stale')")
    seen = page.evaluate("() => window.seenStates")
    # "live" at most until the socket noticed (frames came a moment ago), never after
    assert "live" not in seen[seen.index("reconnecting"):], seen
    assert _state(page) in ("stale", "reconnecting")
    assert page.evaluate("() => document.body.dataset.stale") == "true"
    assert console.unexpected() == []
    page.close()
