"""Ratios, verdicts and the Markdown skeleton from hand-made section results (no measuring)."""

from __future__ import annotations

from bench.report import RATIO_KEYS, markdown, ratios_and_targets
from bench.timing import Timing, ratio


def _results(speedup_tiny=3.0, warp=2.0, project=1.9, overhead=4.0, pct=50.0, int8=2.5):
    return {
        "stages": {"configs": {"tiny": {"per_frame": {"speedup": speedup_tiny}}}},
        "stateful": {"headline": {"warp": warp, "project": project}},
        "overhead": {"headline": {"overhead_pct": overhead}},
        "roofline": {"headline": {"config": "tiny", "image_stage_pct_of_peak": pct}},
        "precision": {"headline": {"config": "tiny", "int8_speedup": int8, "accuracy": "max waypoint diff 0.010 m"}},
    }


def test_every_ratio_key_and_verdict():
    ratios, targets = ratios_and_targets(_results(), smoke=False)
    assert tuple(ratios) == RATIO_KEYS
    assert ratios["ort_vs_torch_official"] is None and targets["ort_vs_torch_official"]["pass"] is None
    assert targets["ort_vs_torch_tiny"]["pass"] is True
    assert targets["stateful_vs_stateless_warp"]["pass"] is False  # 2.0 < 2.5
    assert targets["stateful_vs_stateless_project"]["pass"] is True  # 1.9 >= 1.8
    assert targets["service_overhead_pct"]["pass"] is True  # <= 5
    assert targets["image_stage_pct_of_peak"]["pass"] is False
    assert "official" in targets["image_stage_pct_of_peak"]["note"]  # measured on tiny: said so
    assert targets["int8_speedup"]["note"].startswith("max waypoint diff")


def test_a_missed_target_says_what_bounds_it():
    results = _results(warp=2.0)
    results["stateful"].update(
        headline_config="tiny",
        by_config={"tiny": {"warp": 2.0, "project": 1.9}},
        rows=[{"config": "tiny", "temporal_mode": "warp", "flop_bound": 2.77, "time_bound": 2.31}],
    )
    ratios, targets = ratios_and_targets(results, smoke=False)
    assert ratios["stateful_vs_stateless_warp_tiny"] == 2.0 and targets["stateful_vs_stateless_warp_tiny"]["pass"] is False
    assert targets["stateful_vs_stateless_warp"]["note"] == "FLOP bound 2.77x, time bound 2.31x (section 2)"
    assert targets["stateful_vs_stateless_project"]["note"] is None  # passed: nothing to explain


def test_smoke_values_are_flagged():
    _, targets = ratios_and_targets(_results(), smoke=True)
    assert all("smoke" in (t["note"] or "") for t in targets.values() if t["value"] is not None)


def test_markdown_skeleton_without_sections():
    ratios, targets = ratios_and_targets({}, smoke=True)
    doc = {
        "smoke": True, "generated_at": "2026-01-01T00:00:00", "duration_s": 1.0, "json_path": "x.json",
        "machine": {"cpu_model": "cpu", "isa": {"avx2": True, "amx_int8": False}, "versions": {}, "load_average_at_start": [0.0, 0, 0]},
        "models": {}, "ratios": ratios, "targets": targets, "sections": {}, "errors": {"memory": "RuntimeError: boom"},
    }
    text = markdown(doc, "resworld bench --smoke --json x.json")
    assert text.startswith("# Benchmarks")
    assert "`resworld bench --smoke --json x.json`" in text.splitlines()[2]
    assert "Smoke run" in text and "not measured" in text and "lacking amx_int8" in text
    assert "- `memory`: RuntimeError: boom" in text


def test_timing_and_ratio():
    t = Timing.from_samples([3.0, 1.0, 2.0])
    assert (t.median_ms, t.min_ms, t.repeats) == (2.0, 1.0, 3)
    assert ratio(4.0, 2.0) == 2.0 and ratio(None, 1.0) is None and ratio(1.0, 0.0) is None


def test_command_line_is_canonical():
    import argparse

    from bench.cli import add_arguments, command_line

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--json", "out.json", "--smoke", "--sections", "stages,memory", "--ort-config", "session.intra_op.allow_spinning=0"])
    assert command_line(args) == (
        "resworld bench --smoke --json out.json --sections stages,memory --ort-config session.intra_op.allow_spinning=0"
    )
    assert command_line(parser.parse_args(["--json", "docs/benchmarks.json"])) == "resworld bench --json docs/benchmarks.json"
