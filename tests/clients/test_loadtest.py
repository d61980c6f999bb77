"""The load tester: its pure statistics on synthetic latencies, then short runs against the real server.

No test asserts a wall-clock time; the runs only check that the numbers are sane
(throughput > 0, p50 <= p99, no errors, server breakdown present) and that the caps hold.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from clients.loadtest import (
    Budget,
    LoadConfig,
    RequestRecord,
    RssSample,
    SERVER_FIELDS,
    WindowStats,
    check_target,
    classify,
    count_outcomes,
    is_stable,
    latency_summary,
    linear_slope,
    open_loop_schedule,
    parse_metrics_rss,
    parse_proc_rss,
    percentile,
    prepare_scenes,
    rss_slope_mib_per_min,
    run,
    spread,
    summarize,
    window_series,
)
from clients.loadtest import report
from tests.clients.conftest import API_KEY


# --------------------------------------------------------------------------- pure statistics


def _records(latencies_s, errors=(), t0=100.0, server_ms=10.0) -> list[RequestRecord]:
    out = []
    t = t0
    for i, lat in enumerate(latencies_s):
        timing = {name: server_ms for name in SERVER_FIELDS} | {"batch_size": 1 + i % 2}
        out.append(RequestRecord(session=i % 2, sent=t, done=t + lat, server=timing, stand_ins=i % 3))
        t += lat
    for kind in errors:
        out.append(RequestRecord(session=0, sent=t, done=t + 0.001, error=kind))
    return out


def _window(thr: float, p50: float | None) -> WindowStats:
    return WindowStats(start_s=0.0, duration_s=1.0, count=1, ok=1, errors={}, throughput_fps=thr, latency_ms={"p50": p50})


def test_percentile_is_linear_interpolation():
    values = [1.0, 2.0, 3.0, 4.0]
    assert percentile(values, 50) == 2.5
    assert percentile(values, 100) == 4.0 and percentile(values, 0) == 1.0
    assert percentile(values, 90) == pytest.approx(3.7)
    assert percentile([], 50) is None
    rng = np.random.default_rng(0)
    sample = rng.lognormal(size=1000)
    assert percentile(sample, 99) == pytest.approx(float(np.percentile(sample, 99)))


def test_latency_summary_in_ms_and_ordered():
    lat = np.random.default_rng(1).exponential(0.05, 500)
    s = latency_summary(lat)
    assert set(s) == {"p50", "p90", "p95", "p99", "max", "mean"}
    assert s["p50"] <= s["p90"] <= s["p95"] <= s["p99"] <= s["max"]
    assert s["max"] == pytest.approx(1e3 * lat.max()) and s["mean"] == pytest.approx(1e3 * lat.mean())
    assert latency_summary([])["p50"] is None


def test_summarize_counts_errors_by_kind_and_server_breakdown():
    recs = _records([0.1, 0.2, 0.3, 0.4], errors=["503:queue_full", "503:queue_full", "ReadTimeout"])
    w = summarize(recs, start_s=2.0, duration_s=2.0, dropped=3, history_slots=2)
    assert w.count == 7 and w.ok == 4
    assert w.errors == {"503:queue_full": 2, "ReadTimeout": 1}
    assert w.throughput_fps == pytest.approx(2.0)  # successes per second
    assert w.latency_ms["p50"] == pytest.approx(250.0) and w.latency_ms["max"] == pytest.approx(400.0)
    assert set(w.server_ms) == set(SERVER_FIELDS) and w.server_ms["total_ms"]["mean"] == pytest.approx(10.0)
    assert w.overhead_ms == pytest.approx(250.0 - 10.0)
    assert w.batch_size_mean == pytest.approx(1.5) and w.dropped == 3
    assert w.stand_in_rate == pytest.approx((0 + 1 + 2 + 0) / 8)
    assert w.schedule_delay_ms is None
    empty = summarize([], 0.0, 1.0)
    assert empty.ok == 0 and empty.throughput_fps == 0 and empty.latency_ms["p50"] is None and empty.server_ms == {}


def test_stability_rule_on_synthetic_windows():
    assert not is_stable([_window(10, 50), _window(10, 50)])  # fewer than 3 windows
    assert is_stable([_window(10, 50), _window(10.5, 52), _window(9.8, 49)])
    assert is_stable([_window(1, 500), _window(10, 50), _window(10.9, 54), _window(10, 50)])  # only the last 3 count
    assert not is_stable([_window(10, 50), _window(12, 50), _window(10, 50)])  # throughput spread 20%
    assert not is_stable([_window(10, 50), _window(10, 58), _window(10, 50)])  # p50 spread 16%
    assert not is_stable([_window(10, 50), _window(10, None), _window(10, 50)])  # a window without replies
    assert not is_stable([_window(0, 50)] * 3)
    assert is_stable([_window(10, 50), _window(11.9, 50), _window(10, 50)], threshold=0.2)
    assert is_stable([_window(10, 50), _window(11, 50)], n=2, threshold=0.1)
    assert spread([10, 11]) == pytest.approx(0.1) and math.isinf(spread([1, None]))


def test_stability_on_noisy_latency_streams():
    rng = np.random.default_rng(3)

    def windows(scale_per_window):
        out = []
        for scale in scale_per_window:
            lat = rng.normal(0.1 * scale, 0.002, 200)
            out.append(summarize(_records(lat), 0.0, float(lat.sum())))
        return out

    assert is_stable(windows([1.0, 1.0, 1.0]))
    assert not is_stable(windows([1.0, 1.3, 1.0]))  # a slow window breaks it
    assert is_stable(windows([2.0, 1.3, 1.0, 1.0, 1.0]))  # ... until it is out of the last three


def test_check_target_refuses_non_loopback():
    for url in ("http://127.0.0.1:8000", "http://localhost:1", "http://[::1]:8000", "http://127.8.9.1"):
        check_target(url)
    for url in ("http://10.0.0.1:8000", "http://example.com", "http://0.0.0.0:8000"):
        with pytest.raises(ValueError, match="allow-remote"):
            check_target(url)
    check_target("http://10.0.0.1:8000", allow_remote=True)
    with pytest.raises(ValueError):
        check_target("ftp://127.0.0.1")


def test_load_config_validation_and_levels():
    assert LoadConfig(concurrency=(1, 2, 4)).levels() == [(1, None), (2, None), (4, None)]
    rate = LoadConfig(concurrency=(3,), request_rates=(2.0, 5.0))
    assert rate.mode == "request_rate" and rate.levels() == [(3, 2.0), (3, 5.0)]
    assert LoadConfig(frame_rate_hz=2).stream_rate == "keyframe" and LoadConfig(frame_rate_hz=12).stream_rate == "12hz"
    assert LoadConfig(api_key="secret").public()["api_key"] == "***"
    for bad in ({"concurrency": (0,)}, {"arrival": "burst"}, {"frame_rate_hz": 2, "request_rates": (1.0,)}, {"transport": "grpc"},
                {"open_loop_rates": (0.0,)}, {"open_loop_rates": (4.0,), "request_rates": (1.0,)}, {"server_pid": 0}):
        with pytest.raises(ValueError):
            LoadConfig(**bad)
    open_loop = LoadConfig(concurrency=(2,), open_loop_rates=(8.0, 16.0))
    assert open_loop.mode == "open_loop" and open_loop.continuous and open_loop.levels() == [(2, 8.0), (2, 16.0)]
    assert LoadConfig(soak=True).continuous and not LoadConfig().continuous


def test_stability_is_a_percent():
    """--stability 10 means 10 %, as documented; the bound names the field and its unit."""
    assert LoadConfig(stability_pct=10.0).stability_pct == 10.0 and LoadConfig(stability_pct=0.5).stability_pct == 0.5
    for bad in (0.0, 100.0, 150.0, -1.0):
        with pytest.raises(ValueError, match=r"stability_pct is a percent"):
            LoadConfig(stability_pct=bad)


def test_cli_stability_percent_reaches_the_config(monkeypatch):
    import argparse

    from clients.loadtest import cli as lt_cli

    seen = {}

    def fake_run(cfg, progress):
        seen["cfg"] = cfg
        raise ValueError("stop here")

    monkeypatch.setattr("clients.loadtest.runner.run", fake_run)
    parser = argparse.ArgumentParser()
    lt_cli.add_arguments(parser)
    args = parser.parse_args(["--stability", "25", "--soak", "--server-pid", "123", "--open-loop", "4,8", "--quiet"])
    assert lt_cli.run(args) == 2
    cfg = seen["cfg"]
    assert cfg.stability_pct == 25.0 and cfg.soak and cfg.server_pid == 123 and cfg.open_loop_rates == (4.0, 8.0)
    seen.clear()
    assert lt_cli.run(parser.parse_args(["--stability", "150", "--quiet"])) == 2
    assert "cfg" not in seen  # refused by the config, before any run


# --------------------------------------------------------------------------- soak and open loop, pure


def test_open_loop_schedule_constant_and_poisson():
    const = open_loop_schedule(4.0, 2.0, "constant", np.random.default_rng(0))
    np.testing.assert_allclose(const, [0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 1.75])
    poisson = open_loop_schedule(50.0, 200.0, "poisson", np.random.default_rng(1))
    assert np.all(np.diff(poisson) > 0) and poisson[0] > 0 and poisson[-1] < 200.0
    assert len(poisson) == pytest.approx(50 * 200, rel=0.05)  # the mean rate holds
    gaps = np.diff(poisson)
    assert gaps.std() / gaps.mean() == pytest.approx(1.0, rel=0.05)  # exponential gaps: cv = 1
    again = open_loop_schedule(50.0, 200.0, "poisson", np.random.default_rng(1))
    np.testing.assert_array_equal(poisson, again)  # seeded: the same schedule
    with pytest.raises(ValueError):
        open_loop_schedule(0.0, 1.0, "constant", np.random.default_rng(0))
    with pytest.raises(ValueError):
        open_loop_schedule(1.0, 1.0, "burst", np.random.default_rng(0))


def test_outcomes_are_classified_and_counted():
    deadline = 1.0
    records = [
        RequestRecord(0, 0.0, 0.2, status=200),
        RequestRecord(0, 0.0, 0.4, status=200),
        RequestRecord(1, 0.0, 1.5, status=200),  # a reply past the deadline is a timeout
        RequestRecord(2, 0.0, 0.01, error="503:queue_full", status=503, retry_after_s=1.0),
        RequestRecord(3, 0.0, 0.01, error="503:queue_full", status=503),  # no Retry-After: other
        RequestRecord(4, 0.0, 0.01, error="409:out_of_order", status=409),
        RequestRecord(5, 0.0, 1.0, error="ReadTimeout"),
        RequestRecord(6, 0.0, 0.01, error="ConnectError"),
    ]
    kinds = [classify(r, deadline) for r in records]
    assert kinds == ["ok", "ok", "timeout", "overloaded", "other", "other", "timeout", "other"]
    c = count_outcomes(records, deadline)
    assert (c.sent, c.ok, c.overloaded, c.timeout, c.other) == (8, 2, 1, 2, 3)
    assert c.by_status == {"200": 3, "409": 1, "503": 2, "ConnectError": 1, "ReadTimeout": 1}
    assert c.accepted_p99_ms == pytest.approx(200 + 0.99 * 200)  # over the two accepted only
    assert count_outcomes([], deadline).accepted_p99_ms is None


def test_slope_fit_and_rss_slope():
    assert linear_slope([0, 1, 2, 3], [1, 3, 5, 7]) == pytest.approx(2.0)
    assert linear_slope([0, 1, 2, 3], [5, 5, 5, 5]) == pytest.approx(0.0)
    assert linear_slope([1.0], [2.0]) is None and linear_slope([2, 2], [1, 3]) is None
    rng = np.random.default_rng(0)
    t = np.arange(0, 600, 5.0)  # 10 minutes every 5 s, growing 3 MiB/min plus noise
    rss = (200 + 3.0 * t / 60 + rng.normal(0, 0.5, t.size)) * 2**20
    samples = [RssSample(float(a), int(b)) for a, b in zip(t, rss)]
    assert rss_slope_mib_per_min(samples) == pytest.approx(3.0, abs=0.05)
    assert rss_slope_mib_per_min(samples[:1]) is None


def test_window_series_is_the_timeline():
    windows = [summarize(_records([0.01 * (k + 1)] * 5, t0=10.0 * k), 10.0 * k, 10.0) for k in range(3)]
    series = window_series(windows)
    assert [w["start_s"] for w in series] == [0.0, 10.0, 20.0]
    assert [w["p50_ms"] for w in series] == pytest.approx([10.0, 20.0, 30.0])
    assert all(w["p99_ms"] >= w["p50_ms"] for w in series) and series[0]["throughput_fps"] == 0.5


def test_rss_parsers():
    status = "Name:\tuvicorn\nVmPeak:\t  900 kB\nVmRSS:\t  123456 kB\nThreads:\t4\n"
    assert parse_proc_rss(status) == 123456 * 1024 and parse_proc_rss("Name: x\n") is None
    metrics = "# HELP process_resident_memory_bytes Resident memory size in bytes.\n" \
              "# TYPE process_resident_memory_bytes gauge\nprocess_resident_memory_bytes 2.5165824e+08\n"
    assert parse_metrics_rss(metrics) == 251658240
    assert parse_metrics_rss("resworld_frames_total 3.0\n") is None


def test_budget_caps_requests_and_time():
    b = Budget(max_requests=2, deadline=float("inf"))
    assert b.take() and b.take() and not b.take() and b.reason == "max_requests"
    late = Budget(max_requests=10, deadline=0.0)
    assert not late.take() and late.reason == "max_duration"


# --------------------------------------------------------------------------- against the real service


@pytest.fixture(scope="module")
def scenes(server, model_info):
    from resworld_data.world import WorldConfig

    small = WorldConfig(grid_size=(3, 3), num_vehicles=14, num_parked=8, num_pedestrians=12, warmup_s=3.0)
    cfg = LoadConfig(url=server.url, scene_frames=12)
    return prepare_scenes(cfg, model_info, 2, world=small)


def _short(server, **kw) -> LoadConfig:
    base = dict(url=server.url, api_key=API_KEY, warmup_s=0.5, window_s=0.8, max_windows=3, max_duration_s=60.0, scene_frames=12)
    base.update(kw)
    return LoadConfig(**base)


def _assert_sane(level) -> None:
    s = level.summary
    assert s is not None and level.windows and len(level.windows) <= 3
    assert s.ok > 0 and s.throughput_fps > 0
    assert s.errors == {}
    lat = s.latency_ms
    assert 0 < lat["p50"] <= lat["p90"] <= lat["p95"] <= lat["p99"] <= lat["max"]
    assert set(s.server_ms) == set(SERVER_FIELDS)
    assert 0 < s.server_ms["total_ms"]["mean"] and s.batch_size_mean >= 1
    assert level.stop_reason in ("stable", "max_windows")


def test_closed_loop_sweep_over_http(server, scenes):
    lines: list[str] = []
    result = run(_short(server, concurrency=(1, 2)), progress=lines.append, scenes=scenes)
    assert [lv.name for lv in result.levels] == ["concurrency=1", "concurrency=2"]
    for level in result.levels:
        _assert_sane(level)
        assert level.warmup is not None  # warm-up replies are kept apart
    assert result.stop_reason == "completed" and result.model["hash"]
    assert any("window 1/3" in line for line in lines)

    text = report.table(result)
    assert "concurrency=1" in text and "frames/s" in text and "p99" in text
    data = json.loads(report.to_json(result))
    assert data["config"]["api_key"] == "***" and len(data["levels"]) == 2
    assert data["levels"][0]["summary"]["server_ms"]["image_ms"]["mean"] > 0
    rows = report.to_csv(result).splitlines()
    assert len(rows) == 3 and rows[0].startswith("level,sessions")


def test_fixed_rate_over_websocket_msgpack(server, scenes):
    cfg = _short(server, concurrency=(2,), frame_rate_hz=4.0, transport="ws", encoding="msgpack", image_format="png", scene_rate="12hz")
    (level,) = run(cfg, progress=None, scenes=scenes).levels
    _assert_sane(level)
    s = level.summary
    assert s.schedule_delay_ms is not None
    period_ms = 1000.0 / cfg.frame_rate_hz
    # a camera drops a slot only once a reply lands a whole period after the next slot's due
    # time, i.e. two periods after its own: replies back sooner than that leave nothing dropped
    if s.latency_ms["max"] + s.schedule_delay_ms["max"] < 2 * period_ms - 1.0:
        assert s.dropped == 0
    # a camera never sends faster than its rate: per session at most one frame per slot of
    # the measured time, plus the one in flight at each edge (an unpaced loop would far exceed it)
    assert s.ok <= level.sessions * (cfg.frame_rate_hz * s.duration_s + 2)


def test_request_rate_constant_arrivals(server, scenes):
    cfg = _short(server, concurrency=(2,), request_rates=(3.0,), arrival="constant", window_count=2, max_window_s=5.0)
    (level,) = run(cfg, progress=None, scenes=scenes).levels
    _assert_sane(level)
    assert level.request_rate == 3.0 and level.summary.schedule_delay_ms["p50"] is not None


def test_soak_runs_the_whole_time_with_a_timeline_and_rss(server, scenes):
    cfg = _short(server, concurrency=(2,), soak=True, max_duration_s=3.0, warmup_s=0.3, window_s=0.6, max_windows=1,
                 server_pid=server.pid, rss_interval_s=0.5)
    result = run(cfg, progress=None, scenes=scenes)
    (level,) = result.levels
    # neither max_windows (1) nor the stability rule ended it: only its time did
    assert level.stop_reason == "duration" and len(level.windows) >= 2 and not level.stable
    assert len(level.series) == len(level.windows) and all(w["p99_ms"] >= w["p50_ms"] > 0 for w in level.series)
    assert level.summary.ok == sum(w.ok for w in level.windows)  # summarised over every window
    assert len(level.rss) >= 2 and all(r.rss_bytes > 10 * 2**20 for r in level.rss)
    assert level.rss_slope_mib_per_min is not None and math.isfinite(level.rss_slope_mib_per_min)
    text = report.table(result)
    assert "timeline" in text and "server RSS" in text and "MiB/min" in text
    assert json.loads(report.to_json(result))["levels"][0]["rss"][0]["rss_bytes"] > 0


def test_open_loop_counts_outcomes(server, scenes):
    cfg = _short(server, concurrency=(1,), open_loop_rates=(6.0,), arrival="constant", max_duration_s=2.5, warmup_s=0.2,
                 window_s=0.5, timeout_s=10.0)
    result = run(cfg, progress=None, scenes=scenes)
    (level,) = result.levels
    o = level.outcomes
    assert level.name == "open=6/s" and level.stop_reason == "duration"
    assert o is not None and o.sent == o.ok + o.overloaded + o.timeout + o.other and o.ok > 0
    assert sum(o.by_status.values()) == o.sent <= level.sent and o.by_status["200"] >= o.ok
    assert o.accepted_p99_ms is not None and o.accepted_p99_ms > 0
    assert level.peak_sessions >= 1 and level.summary.schedule_delay_ms is not None
    assert "open=6/s: sent" in report.table(result)
    assert json.loads(report.to_json(result))["levels"][0]["outcomes"]["ok"] == o.ok


def test_hard_request_cap_stops_the_run(server, scenes):
    cfg = _short(server, concurrency=(2, 4), max_requests=5, warmup_s=0.0, window_s=30.0)
    result = run(cfg, progress=None, scenes=scenes)
    assert result.stop_reason == "max_requests"
    assert sum(level.sent for level in result.levels) == 5 and len(result.levels) == 1


def test_duration_cap_is_shared_by_the_levels(server, scenes):
    cfg = _short(server, concurrency=(1, 2), max_duration_s=3.0, warmup_s=0.2, window_s=30.0, max_windows=1)
    result = run(cfg, progress=None, scenes=scenes)
    assert [lv.name for lv in result.levels] == ["concurrency=1", "concurrency=2"]  # the first level left time for the second
    assert all(lv.stop_reason == "max_duration" and lv.summary.ok > 0 for lv in result.levels)


@pytest.mark.parametrize("transport", ["http", "ws"])
def test_failures_are_recorded_not_raised(server, scenes, transport):
    import asyncio

    from clients.loadtest import run_level
    from clients.sdk import AsyncResWorldClient, RetryPolicy

    cfg = _short(server, concurrency=(2,), transport=transport, warmup_s=0.0, window_s=0.5, max_windows=2)

    async def main():
        async with AsyncResWorldClient(server.url, api_key="wrong-key", retry=RetryPolicy(max_retries=0)) as client:
            return await run_level(cfg, client, scenes, 2, None, Budget(10**6, float("inf")), f"lt-fail-{transport}", 2)

    level = asyncio.run(main())
    assert level.stop_reason == "no_replies" and not level.stable
    errors = {k: v for w in level.windows for k, v in w.errors.items()}
    assert sum(w.ok for w in level.windows) == 0 and sum(errors.values()) > 0
    wanted = "401:unauthorized" if transport == "http" else "ws:unauthorized"
    assert wanted in errors  # a websocket that is then closed by the server adds ConnectionClosed* kinds


def test_cli_writes_table_json_and_csv(server, tmp_path, capsys):
    from resworld_cli import main

    out_json, out_csv = tmp_path / "run.json", tmp_path / "run.csv"
    rc = main([
        "loadtest", "--url", server.url, "--api-key", API_KEY, "--concurrency", "1", "--warmup-s", "0.3", "--window-s", "0.8",
        "--max-windows", "3", "--scene-frames", "6", "--max-scenes", "1", "--json", str(out_json), "--csv", str(out_csv),
    ])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "concurrency=1" in captured.out and "window 1/3" in captured.err
    data = json.loads(out_json.read_text())
    assert data["levels"][0]["summary"]["ok"] > 0 and data["levels"][0]["summary"]["errors"] == {}
    assert out_csv.read_text().count("\n") == 2


def test_cli_refuses_remote_targets(capsys):
    from resworld_cli import main

    assert main(["loadtest", "--url", "http://192.0.2.1:8000"]) == 2
    assert "allow-remote" in capsys.readouterr().err
