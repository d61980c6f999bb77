"""``resworld bench overhead`` at smoke size: real servers, the JSON and the page section come out.

One step (the shipped defaults: one server to start), JPEG only, both transports (HTTP
and the websocket stream), two rounds of two frames: a check of the code; the step and
transport comparisons are checked on made-up rounds. Nothing here looks at how fast
anything was.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from bench import cli, overhead

SHIPPED = Path(__file__).resolve().parents[2] / "weights" / "tiny-export"
LAST = overhead.STEPS[-1].key  # the shipped defaults


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    from resworld_cli import main

    out = tmp_path_factory.mktemp("overhead")
    json_path = out / "overhead.json"
    page = out / "BENCHMARKS.md"
    page.write_text("# Benchmarks\n\nkept text\n")
    code = main(["bench", "overhead", "--smoke", "--quiet", "--model-dir", str(SHIPPED), "--steps", LAST, "--image-formats", "jpeg",
                 "--json", str(json_path), "--markdown", str(page)])
    return code, json.loads(json_path.read_text()), page.read_text()


def test_the_run_writes_its_json(smoke):
    code, doc, _ = smoke
    assert code == 0
    assert doc["smoke"] is True
    assert [s["key"] for s in doc["steps"]] == [LAST]
    assert doc["steps"][0]["settings"] == overhead.step_settings(len(overhead.STEPS) - 1)
    assert doc["config"]["transports"] == ["http", "websocket"]
    assert [(r["step"], r["image_format"], r["transport"]) for r in doc["rows"]] == [
        (LAST, "jpeg", "http"), (LAST, "jpeg", "websocket")]
    for r in doc["rows"]:
        assert r["rounds"] == 2 and r["requests"] == 4
        for key in ("client_ms", "server_total_ms", "model_ms", "decode_ms", "overhead_ms", "overhead_pct", "http_floor_ms"):
            assert isinstance(r[key], float) and r[key] == r[key], key
        assert len(r["overhead_ms_per_round"]) == 2 and len(r["server_cpu_ms_per_round"]) == 2
        assert r["server_cpu_ms"] > 0  # the server's threads ran the model, at least
        assert r["overhead_pct_ci"] is None  # fewer than 3 rounds: no interval
    assert doc["deltas"] == []
    (both,) = doc["transports"]
    assert (both["step"], both["image_format"]) == (LAST, "jpeg")
    http, ws = doc["rows"]
    assert (both["http_pct"], both["websocket_pct"]) == (http["overhead_pct"], ws["overhead_pct"])
    assert both["delta_pct"] == pytest.approx(
        float(np.median(np.array(ws["overhead_pct_per_round"]) - np.array(http["overhead_pct_per_round"]))))
    assert both["verdict"] is None  # 2 rounds: no interval
    assert doc["websocket_extensions"] == []  # the service declines permessage-deflate (service/cli.py)
    # the load: two sessions at once in both rounds, every reply counted
    load = doc["load"]
    assert (load["sessions"], load["rounds"], load["image_format"]) == (2, 2, "jpeg")
    (row,) = load["rows"]
    assert row["step"] == LAST and len(row["fps_per_round"]) == 2 and all(f > 0 for f in row["fps_per_round"])
    assert load["deltas"] == []
    assert doc["target"]["step"] == LAST and doc["target"]["verdict"] is None
    assert doc["target"]["transport"] == "http"
    assert doc["command"].startswith("resworld bench overhead --smoke ")
    # the stage timeline of the instrumented shipped server: one round, every path, each session's first frame out
    timeline = doc["timeline"]
    assert timeline["rounds"] == 1
    assert [(p["transport"], p["image_format"]) for p in timeline["paths"]] == [("http", "jpeg"), ("websocket", "jpeg")]
    http_path, ws_path = timeline["paths"]
    assert http_path["frames"] == ws_path["frames"] == 2
    assert list(http_path["stages"])[:3] == ["head (parse, task start)", "middleware, routing and auth", "body arrival"]
    assert "body arrival" not in ws_path["stages"] and list(ws_path["stages"])[:2] == ["message arrival (frames, unmasking)", "parse"]
    for p in timeline["paths"]:
        assert p["model_ms"] > 0 and p["span_ms"] > p["model_ms"] and p["client_ms"] > p["span_ms"]
        assert all(v >= 0 for v in p["stages"].values())


def test_the_page_gets_its_section_and_keeps_the_rest(smoke):
    _, doc, text = smoke
    assert text.startswith("# Benchmarks\n\nkept text\n")
    assert "<!-- run: overhead -->" in text and "<!-- end run: overhead -->" in text
    assert "## Service overhead, step by step" in text and "Smoke run" in text
    assert text.count(f"| {overhead.STEPS[-1].label} |") == 2  # one row per transport
    assert "| HTTP `POST /v1/plan` | msgpack, binary JPEG |" in text
    assert "| websocket `/v1/sessions/{id}/stream` | msgpack, binary JPEG |" in text
    assert f"The two transports side by side, step `{LAST}`" in text
    assert "Websocket extensions the service agreed to: none" in text
    assert f"step `{LAST}`, HTTP `POST /v1/plan`, msgpack, binary JPEG:" in text  # the target names what it is for
    assert overhead.STREAM_NOTE in text
    assert "Throughput under load, each step's server: 2 websocket sessions at once" in text
    assert "| stage | HTTP, jpeg | websocket, jpeg |" in text and "| body arrival | " in text
    assert "right after its thread slept" in text and doc["machine"]["wake"]["hot_us"] > 0
    assert doc["command"] in text


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="resworld bench")
    cli.add_arguments(parser)
    return parser.parse_args(["overhead", *argv])


def test_docs_are_written_only_by_a_full_run_with_write_docs(capsys):
    assert overhead.run_command(_args("--smoke", "--write-docs")) == 2
    assert "smoke run" in capsys.readouterr().err
    assert overhead.run_command(_args("--json", "docs/x.json")) == 2
    assert "--write-docs only" in capsys.readouterr().err
    assert overhead.run_command(_args()) == 2
    assert "--json: required" in capsys.readouterr().err
    assert overhead.output_paths(_args("--write-docs")) == (overhead.DOCS_JSON, overhead.DOCS_MARKDOWN)


def test_bad_transports_are_refused_with_their_names():
    with pytest.raises(ValueError, match=r"transports: unknown \['grpc'\]"):
        overhead.config_from_args(_args("--transports", "http,grpc", "--json", "/tmp/o.json"))
    with pytest.raises(ValueError, match="once each"):
        overhead.config_from_args(_args("--transports", "http,http", "--json", "/tmp/o.json"))
    args = _args("--transports", "websocket", "--json", "/tmp/o.json")
    cfg = overhead.config_from_args(args)
    assert cfg.transports == ("websocket",)
    assert overhead.command_line(args, cfg).endswith("--transports websocket --json /tmp/o.json")


def test_bad_steps_are_refused_with_their_names():
    with pytest.raises(ValueError, match="unknown"):
        overhead.config_from_args(_args("--steps", "reference,warp_speed", "--json", "/tmp/o.json"))
    with pytest.raises(ValueError, match="in the order"):
        overhead.config_from_args(_args("--steps", "inline_decode,reference", "--json", "/tmp/o.json"))


def test_the_quoted_command_parses_back_to_the_run():
    args = _args("--write-docs", "--rounds", "12", "--frames", "16")
    command = overhead.command_line(args, overhead.config_from_args(args))
    assert command == "resworld bench overhead --write-docs --model-dir weights/tiny-export --rounds 12 --frames 16 --threads 0"
    again = _args(*command.split()[3:])
    assert overhead.config_from_args(again) == overhead.config_from_args(args)
    loaded = _args("--write-docs", "--load-sessions", "4", "--load-s", "2")  # a load other than the default is quoted
    command = overhead.command_line(loaded, overhead.config_from_args(loaded))
    assert command.endswith("--threads 0 --load-sessions 4 --load-rounds 4 --load-s 2")
    assert overhead.config_from_args(_args(*command.split()[3:])) == overhead.config_from_args(loaded)


def test_each_step_adds_to_the_one_before():
    assert overhead.step_settings(0) == overhead.REFERENCE
    last = overhead.step_settings(len(overhead.STEPS) - 1)
    from service.settings import Settings

    shipped = Settings(model_dir="weights/tiny-export")
    assert {k: getattr(shipped, k) for k in last} == last  # the last step is the shipped defaults
    for i in range(1, len(overhead.STEPS)):
        changed = {k for k, v in overhead.step_settings(i).items() if overhead.step_settings(i - 1)[k] != v}
        assert changed == set(overhead.STEPS[i].settings), overhead.STEPS[i].key


def _made_up_row(step: str, per_round_ms: list[float], cpu_ms: list[float], transport: str = "http") -> dict:
    request = {"client_ms": 0.0, "total_ms": 0.0, "model_ms": 10.0, "decode_ms": 0.0, "queue_ms": 0.0, "body_bytes": 1.0, "reply_bytes": 1.0}
    rounds = [[{**request, "client_ms": 10.0 + ms}] for ms in per_round_ms]
    return overhead._row(next(s for s in overhead.STEPS if s.key == step), "jpeg", rounds, [0.5] * len(rounds), cpu_ms, transport)


def test_a_change_inside_the_spread_is_within_noise():
    rows = [
        _made_up_row("reference", [3.0, 3.2, 2.9, 3.1, 3.0, 3.3], [30.0, 31.0, 30.5, 30.0, 31.5, 30.2]),
        _made_up_row("vectorised_checks", [2.0, 2.1, 1.9, 2.2, 2.0, 2.1], [30.1, 30.9, 30.7, 29.8, 31.4, 30.4]),  # lower latency, CPU alike
        _made_up_row("fast_digest", [2.1, 1.9, 2.0, 2.0, 2.2, 1.9], [29.0, 30.0, 29.4, 29.1, 30.5, 29.2]),  # the other way round
    ]
    assert rows[0]["overhead_ms"] == pytest.approx(3.05) and rows[0]["overhead_pct"] == pytest.approx(30.5)
    deltas = {(d["step"], d["vs"]): d for d in overhead._deltas(rows)}
    assert deltas[("vectorised_checks", "reference")]["verdict"] == "lower"
    assert deltas[("fast_digest", "vectorised_checks")]["verdict"] == "within noise"
    assert deltas[("fast_digest", "reference")]["verdict"] == "lower"
    assert deltas[("vectorised_checks", "reference")]["cpu_verdict"] == "within noise"
    assert deltas[("fast_digest", "vectorised_checks")]["cpu_verdict"] == "lower"
    assert rows[2]["server_cpu_ms"] == pytest.approx(29.3)
    # the model's time is the same in every made-up round: the client's latency changes as the overhead does
    assert deltas[("vectorised_checks", "reference")]["model_delta_ms"] == 0.0
    assert deltas[("vectorised_checks", "reference")]["client_delta_ms"] == deltas[("vectorised_checks", "reference")]["delta_ms"]
    assert deltas[("vectorised_checks", "reference")]["client_verdict"] == "lower"
    target = overhead._target(rows)
    assert target["step"] == "fast_digest" and target["verdict"] == "fail"  # ~20 % against <= 10 %
    text = overhead.markdown({"generated_at": "t", "duration_s": 1.0, "machine": {"cpus": 2, "platform": "p"},
                              "config": {"threads": 0, "frames": 1, "rounds": 6}, "steps": [{"key": s.key, "label": s.label}
                              for s in overhead.STEPS[:3]], "rows": rows, "deltas": overhead._deltas(rows), "target": target}, "cmd")
    assert "within noise" in text and "**fail**" in text


def test_the_transports_are_compared_round_by_round_on_the_last_step():
    cpu = [30.0] * 6
    rows = [
        _made_up_row("reference", [3.0, 3.2, 2.9, 3.1, 3.0, 3.3], cpu),
        _made_up_row("inline_parse", [1.4, 1.5, 1.3, 1.6, 1.4, 1.5], cpu),
        _made_up_row("reference", [2.0, 2.1, 1.9, 2.2, 2.0, 2.1], cpu, "websocket"),
        _made_up_row("inline_parse", [0.6, 0.7, 0.5, 0.7, 0.6, 0.7], [29.0] * 6, "websocket"),
    ]
    deltas = overhead._deltas(rows)
    assert [(d["transport"], d["step"], d["vs"]) for d in deltas] == [
        ("http", "inline_parse", "reference"), ("websocket", "inline_parse", "reference")]  # never across transports
    (both,) = overhead._transports(rows)
    assert both["step"] == "inline_parse"
    assert both["http_pct"] == pytest.approx(14.5) and both["websocket_pct"] == pytest.approx(6.5)
    assert both["http_verdict"] == "fail" and both["websocket_verdict"] == "pass"
    assert both["delta_ms"] == pytest.approx(-0.8) and both["verdict"] == "lower" and both["cpu_verdict"] == "lower"
    same = overhead._transports([rows[1], _made_up_row("inline_parse", [1.5, 1.4, 1.4, 1.5, 1.3, 1.6], cpu, "websocket")])
    assert same[0]["verdict"] == "within noise"
    assert overhead._transports(rows[:2]) == []  # one transport: nothing to compare
    target = overhead._target(rows)
    assert (target["transport"], target["step"], target["verdict"]) == ("http", "inline_parse", "fail")
    assert overhead._target(rows[2:])["transport"] == "websocket"
    targets = overhead._targets(rows)  # every path on its last step, lowest first
    assert [(x["transport"], x["step"], x["verdict"]) for x in targets] == [("websocket", "inline_parse", "pass"), ("http", "inline_parse", "fail")]
    text = overhead.markdown({"generated_at": "t", "duration_s": 1.0, "machine": {"cpus": 2, "platform": "p"},
                              "config": {"threads": 0, "frames": 1, "rounds": 6, "transports": ["http", "websocket"]},
                              "steps": [{"key": s.key, "label": s.label} for s in (overhead.STEPS[0], overhead.STEPS[-1])],
                              "rows": rows, "deltas": deltas, "transports": [both], "websocket_extensions": [], "target": target,
                              "targets": targets}, "cmd")
    assert "The target on every path" in text and "| 6.5 [" in text and "| 10 %: pass |" in text
    assert "| msgpack, binary JPEG | 14.5 [" in text and "]: **fail** | 6.5 [" in text and "]: pass | -8.0 [" in text
    assert text.count("Each step against the one before") == 2  # a table per transport


def test_a_step_that_only_moves_work_beside_the_model_shows_no_gain_in_the_client_latency():
    request = {"total_ms": 0.0, "decode_ms": 0.0, "queue_ms": 0.0, "body_bytes": 1.0, "reply_bytes": 1.0}
    jitter = [0.0, 0.2, -0.1, 0.1, -0.2, 0.05]

    def row(step: str, model_ms: float) -> dict:
        rounds = [[{**request, "client_ms": 13.0 + j, "model_ms": model_ms + j}] for j in jitter]
        return overhead._row(next(s for s in overhead.STEPS if s.key == step), "jpeg", rounds, [0.5] * 6, [30.0] * 6)

    # the same client latency, one more ms inside the model's time: the overhead falls by that ms, the latency does not
    (d,) = overhead._deltas([row("inline_parse", 10.0), row("digest_while_running", 11.0)])
    assert d["delta_ms"] == pytest.approx(-1.0) and d["verdict"] == "lower"
    assert d["model_delta_ms"] == pytest.approx(1.0) and d["model_verdict"] == "higher"
    assert d["client_delta_ms"] == pytest.approx(0.0) and d["client_verdict"] == "within noise"


def test_the_load_is_compared_step_by_step_and_higher_is_better():
    steps = [s for s in overhead.STEPS if s.key in ("inline_parse", "digest_while_running", "inline_decode_threads")]
    loads = {"inline_parse": [40.0, 42.0, 39.0, 41.0, 40.5, 41.5], "digest_while_running": [40.5, 41.0, 39.5, 41.5, 40.0, 42.0],
             "inline_decode_threads": [35.0, 36.0, 34.0, 35.5, 35.0, 36.5]}
    load = overhead._load_rows(steps, loads, overhead.OverheadConfig(rounds=6, load_rounds=6), "jpeg")
    assert [r["fps"] for r in load["rows"]] == [40.75, 40.75, 35.25]
    verdicts = {(d["step"], d["vs"]): d["verdict"] for d in load["deltas"]}
    assert verdicts == {("digest_while_running", "inline_parse"): "within noise",
                        ("inline_decode_threads", "digest_while_running"): "lower",
                        ("inline_decode_threads", "inline_parse"): "lower"}


def test_the_wake_probe_times_the_same_work_after_each_sleep_and_back_to_back():
    slept: list[float] = []
    now = [0.0]
    state = {"woke": False}

    def sleep(s: float) -> None:
        slept.append(s)
        state["woke"] = True

    def clock() -> float:  # the work takes 10 us on a busy core, 30 us on the first timing after a sleep
        if state.get("started"):
            now[0] += 30e-6 if state["woke"] else 10e-6
            state["woke"] = False
        state["started"] = not state.get("started", False)
        return now[0]

    wake = overhead.wake_probe(0.023, repeats=5, clock=clock, sleep=sleep)
    assert slept == [0.023] * 5
    assert wake["hot_us"] == pytest.approx(10.0) and wake["after_idle_us"] == pytest.approx(30.0)
    assert wake["ratio"] == pytest.approx(3.0) and wake["idle_ms"] == pytest.approx(23.0)
