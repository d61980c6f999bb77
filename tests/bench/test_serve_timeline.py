"""The stage marks of ``bench/serve_timeline.py``: one line per answered request, the stages chained mark to mark."""

from __future__ import annotations

import json

import pytest

from bench.serve_timeline import MARKS, RUN, STAGES, Timeline


def _marked(timeline: Timeline, transport: str, model_ms: float = 20.0) -> dict[str, float]:
    """Every mark of ``transport`` set 1 ms apart (the run 25 ms), as one request would set them."""
    t, marks = 100.0, {}
    for name in MARKS[transport][:-1]:  # "sent" is set by finish
        marks[name] = t
        t += 0.025 if name == "run_start" else 0.001
    timeline.marks = dict(marks)
    timeline.info = {"model_ms": model_ms, "session": "s", "timestamp": 0.5}
    return marks


@pytest.mark.parametrize("transport", ["http", "websocket"])
def test_a_request_gives_one_line_whose_stages_add_up_to_its_span(tmp_path, transport, monkeypatch):
    out = tmp_path / "t.jsonl"
    timeline = Timeline(out)
    marks = _marked(timeline, transport)
    monkeypatch.setattr("bench.serve_timeline.time.perf_counter", lambda: max(marks.values()) + 0.001)
    timeline.finish(transport)
    (line,) = out.read_text().splitlines()
    row = json.loads(line)
    assert (row["transport"], row["session"], row["timestamp"], row["model_ms"]) == (transport, "s", 0.5, 20.0)
    assert row["stages"][RUN] == pytest.approx(25.0 - 20.0)  # the run without the model
    assert sum(row["stages"].values()) + row["model_ms"] == pytest.approx(row["span_ms"])
    expected = [stage for a, b, stage in STAGES if a in MARKS[transport] and b in MARKS[transport]]
    assert list(row["stages"]) == list(dict.fromkeys(expected))
    assert timeline.marks == {} and timeline.info == {}  # the next request starts clean


def test_a_request_without_a_plan_writes_nothing_and_clears_its_marks(tmp_path):
    out = tmp_path / "t.jsonl"
    timeline = Timeline(out)
    timeline.mark("first_byte")
    timeline.mark("app")  # a probe: no route, no model
    timeline.finish("http")
    assert not out.exists() and timeline.marks == {}


def test_a_mark_keeps_its_first_time(tmp_path):
    timeline = Timeline(tmp_path / "t.jsonl")
    timeline.mark("first_byte")
    first = timeline.marks["first_byte"]
    timeline.mark("first_byte")  # a body's later chunk
    assert timeline.marks["first_byte"] == first
