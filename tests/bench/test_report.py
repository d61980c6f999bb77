"""Ratios, verdicts and the Markdown skeleton from hand-made section results (no measuring)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from bench.report import RATIO_KEYS, busy_text, markdown, ratios_and_targets, verdict
from bench.timing import Timing, bootstrap_ci, rate_ci, ratio, ratio_ci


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
    # no timings were given, so no interval: said, then the bound
    assert targets["stateful_vs_stateless_warp"]["note"] == (
        "no interval (fewer than 3 rounds); FLOP bound 2.77x, time bound 2.31x (section 2)")
    assert "bound" not in targets["stateful_vs_stateless_project"]["note"]  # passed: nothing to explain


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
    assert command_line(parser.parse_args(["--write-docs"])) == "resworld bench --write-docs"
    assert command_line(parser.parse_args(["--json", "out/b.json", "--markdown", "out/b.md"])) == "resworld bench --json out/b.json"


# --------------------------------------------------------------------------- intervals and verdicts


def _alternating(base_ms: float, factor: float, rounds: int, noise: float, seed: int = 0) -> tuple[Timing, Timing]:
    """Two timings taken in alternating rounds: each round's load (shared) scales both; ``factor`` apart."""
    rng = np.random.default_rng(seed)
    load = 1.0 + rng.uniform(0.0, 1.0, rounds)  # bursts from elsewhere hit both calls of a round alike
    jitter = rng.normal(0.0, noise, (2, rounds))
    slow = base_ms * factor * load * (1.0 + jitter[0])
    fast = base_ms * load * (1.0 + jitter[1])
    return Timing.from_samples(list(slow)), Timing.from_samples(list(fast))


def test_verdict_needs_the_whole_interval_on_one_side():
    assert verdict(3.0, (2.7, 3.3), ">=", 2.5) == "pass"
    assert verdict(2.6, (2.4, 2.8), ">=", 2.5) == "within noise"  # above the target, but not by more than the spread
    assert verdict(2.4, (2.2, 2.45), ">=", 2.5) == "fail"
    assert verdict(4.0, (3.0, 4.9), "<=", 5.0) == "pass"
    assert verdict(4.8, (4.0, 5.6), "<=", 5.0) == "within noise"
    assert verdict(6.0, (5.5, 6.5), "<=", 5.0) == "fail"
    assert verdict(2.6, None, ">=", 2.5) == "pass"  # no interval: the value alone
    assert verdict(None, None, ">=", 2.5) is None
    with pytest.raises(ValueError, match="op"):
        verdict(1.0, None, ">", 1.0)


def test_paired_rounds_give_a_tight_interval_around_the_ratio():
    slow, fast = _alternating(10.0, 3.0, rounds=40, noise=0.01)
    lo, hi = ratio_ci(slow, fast)
    assert lo <= slow.median_ms / fast.median_ms <= hi
    assert 2.9 < lo < hi < 3.1  # the shared load cancels in each round's pair
    # the same samples with the rounds shuffled apart: the load no longer cancels, the interval widens
    rng = np.random.default_rng(1)
    unpaired = Timing.from_samples(list(rng.permutation(slow.samples_ms)))
    lo_u, hi_u = ratio_ci(unpaired, fast)
    assert hi_u - lo_u > hi - lo


def test_interval_needs_three_rounds_and_is_reproducible():
    assert ratio_ci(Timing.from_samples([2.0, 2.0]), Timing.from_samples([1.0, 1.0])) is None
    assert ratio_ci(None, Timing.from_samples([1.0, 1.0, 1.0])) is None
    slow, fast = _alternating(5.0, 2.0, rounds=12, noise=0.05)
    assert ratio_ci(slow, fast) == ratio_ci(slow.to_dict(), fast.to_dict())  # the JSON form works alike, same seed
    assert bootstrap_ci(lambda r: r.mean(axis=1), np.array([1.0, 2.0])) is None
    constant = rate_ci(100.0, Timing.from_samples([4.0, 4.0, 4.0, 4.0]))
    assert constant == (25.0, 25.0)


def _timed_results(tiny_factor: float, noise: float) -> dict:
    slow, fast = _alternating(30.0, tiny_factor, rounds=30, noise=noise)
    return {"stages": {"configs": {"tiny": {"per_frame": {
        "speedup": slow.median_ms / fast.median_ms, "torch": slow.to_dict(), "onnxruntime": fast.to_dict()}}}}}


def test_a_ratio_just_over_its_target_with_noise_is_within_noise():
    ratios, targets = ratios_and_targets(_timed_results(2.55, noise=0.15), smoke=False)
    t = targets["ort_vs_torch_tiny"]
    assert ratios["ort_vs_torch_tiny"] > 2.5 and t["ci95"][0] < 2.5 < t["ci95"][1]
    assert t["verdict"] == "within noise" and t["pass"] is None and "holds the target" in t["note"]
    _, quiet = ratios_and_targets(_timed_results(3.2, noise=0.01), smoke=False)
    assert quiet["ort_vs_torch_tiny"]["verdict"] == "pass" and quiet["ort_vs_torch_tiny"]["pass"] is True


def test_new_ratio_keys_read_their_sections():
    results = {
        "torch_best": {"configs": {"tiny": {"speedup": 1.4, "speedup_ci": [1.3, 1.5], "torch_ms": 42.0}}},
        "roofline": {"peak": {"peak_gflops": 250.0},
                     "configs": {"tiny": {"stages": {g: {"flop_per_call": 1e9} for g in ("image_stage", "bev_stage", "head")}}},
                     "tiny_frame": {"pct_of_peak": 48.0, "pct_of_peak_ci": [44.0, 52.0], "ms_at_50_pct": 24.0,
                                    "conv_kernel_ms": {"image_stage": 6.0, "bev_stage": 5.0, "head": 1.0},
                                    "conv_only_pct_of_peak": 100.0}},
        "precision": {"trained_tiny": {"speedup": 1.3, "speedup_ci": [1.25, 1.35], "l2_change_pct": -1.5, "note": "int8 (all graphs)"}},
    }
    ratios, targets = ratios_and_targets(results, smoke=False)
    assert ratios["ort_vs_best_torch_tiny"] == 1.4 and targets["ort_vs_best_torch_tiny"]["verdict"] == "pass"
    # 3 GFLOP at 250 GFLOP/s is 12 ms: PyTorch's 42 ms leaves any fp32 runtime at most 3.5x
    assert "per-frame fp32 bound 3.50x" in targets["ort_vs_best_torch_tiny"]["note"]
    assert targets["tiny_frame_pct_of_peak"]["verdict"] == "within noise"
    assert "50 % needs 24.0 ms per frame; the convolution kernels alone take 12.0 ms" in targets["tiny_frame_pct_of_peak"]["note"]
    assert targets["int8_speedup_trained_tiny"]["verdict"] == "fail"  # 1.35 < 1.5
    assert targets["int8_l2_change_pct_trained_tiny"]["verdict"] == "pass"  # -1.5 % <= 2 %: no interval for a metric
    assert ratios["ort_vs_best_torch_official"] is None and targets["ort_vs_best_torch_official"]["verdict"] is None


def test_busy_machine_is_flagged_before_or_after():
    assert busy_text({"usable_cpus": 2, "load_average_at_start": [0.3, 0, 0], "load_average_at_end": [0.4, 0, 0]}) is None
    text = busy_text({"usable_cpus": 2, "load_average_at_start": [0.3, 0, 0], "load_average_at_end": [2.4, 0, 0]})
    assert "not quiet" in text and "2.4 at its end" in text


def _args(*argv: str) -> argparse.Namespace:
    from bench.cli import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_only_a_full_run_with_write_docs_writes_docs():
    from bench.cli import output_paths

    assert output_paths(_args("--write-docs")) == ("docs/benchmarks.json", "docs/BENCHMARKS.md")
    assert output_paths(_args("--smoke", "--json", "/tmp/run/b.json")) == ("/tmp/run/b.json", "/tmp/run/b.md")  # beside it
    with pytest.raises(ValueError, match="--write-docs"):
        output_paths(_args("--smoke", "--write-docs"))
    with pytest.raises(ValueError, match="--json docs/benchmarks.json"):
        output_paths(_args("--smoke", "--json", "docs/benchmarks.json"))
    with pytest.raises(ValueError, match="--markdown docs/BENCHMARKS.md"):
        output_paths(_args("--json", "/tmp/b.json", "--markdown", "docs/BENCHMARKS.md"))
    with pytest.raises(ValueError, match="--json: required"):
        output_paths(_args("--smoke"))


def test_best_torch_verdict_takes_each_runtime_at_its_best():
    """PyTorch's ACTIVE OpenMP threads spin beside onnxruntime in their own child, so the verdict is
    the fastest PyTorch row against onnxruntime from the child where it ran fastest."""
    from bench.timing import independent_ratio_ci
    from bench.torch_best import verdict

    def timing(ms):
        return {"median_ms": float(np.median(ms)), "samples_ms": list(ms), "repeats": len(ms)}

    passive = {"variant": "eager, PASSIVE", "torch": timing([50, 51, 49, 50]), "onnxruntime": timing([20, 21, 20, 19])}
    active = {"variant": "compile, ACTIVE", "torch": timing([30, 31, 29, 30]), "onnxruntime": timing([26, 25, 27, 26])}
    failed = {"variant": "compile, 1 thread", "error": "did not finish"}
    v = verdict([passive, active, failed])
    assert (v["best"], v["ort_best"]) == ("compile, ACTIVE", "eager, PASSIVE")
    assert v["speedup"] == pytest.approx(30 / 20) and (v["torch_ms"], v["ort_ms"]) == (30, 20)
    lo, hi = v["speedup_ci"]
    assert lo <= 1.5 <= hi and lo > 1.3 and hi < 1.7
    assert independent_ratio_ci(timing([1, 2]), timing([1, 2, 3])) is None  # too few calls for an interval
    assert verdict([failed])["speedup"] is None


def test_busy_text_judges_by_the_cpu_time_others_used_when_it_is_known():
    # the run's own servers push the load average up; only CPU time outside the run means "not quiet"
    own_load = {"usable_cpus": 2, "load_average_at_start": [0.3, 0, 0], "load_average_at_end": [2.4, 0, 0]}
    assert busy_text({**own_load, "foreign_cpu_share": 0.02}) is None
    assert "35 % of its CPU time" in busy_text({**own_load, "foreign_cpu_share": 0.35})


def test_foreign_cpu_share_subtracts_the_run_itself():
    from bench.machine import cpu_seconds, foreign_cpu_share

    assert foreign_cpu_share((100.0, 10.0), (150.0, 50.0), wall_s=25.0, cpus=2) == pytest.approx(10.0 / 50.0)
    assert foreign_cpu_share((100.0, 10.0), (120.0, 40.0), wall_s=10.0, cpus=2) == 0.0  # never negative
    assert foreign_cpu_share(None, (1.0, 1.0), 1.0, 2) is None
    reading = cpu_seconds()
    assert reading is not None and reading[0] > 0 and reading[1] > 0


def test_a_full_run_keeps_the_sections_other_runs_wrote(tmp_path):
    """A run of its own writes only its section of docs/BENCHMARKS.md; regenerating the page keeps it."""
    from bench.report import owned_sections, with_owned_sections, write_owned_section

    page = tmp_path / "BENCHMARKS.md"
    write_owned_section(page, "drive-loop", "## Drive loop\n\n| a |\n|---|\n| 1 |")
    write_owned_section(page, "overhead", "## Overhead\n\nfirst")
    write_owned_section(page, "overhead", "## Overhead\n\nsecond")
    sections = owned_sections(page.read_text())
    assert list(sections) == ["drive-loop", "overhead"] and sections["overhead"] == "## Overhead\n\nsecond"
    regenerated = with_owned_sections("# Benchmarks\n\n## Machine\n", sections)
    assert regenerated.startswith("# Benchmarks\n\n## Machine\n") and owned_sections(regenerated) == sections
    with pytest.raises(ValueError, match="no end marker"):
        owned_sections("<!-- run: x -->\nbroken")
