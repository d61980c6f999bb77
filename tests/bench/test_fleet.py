"""The fleet benchmark's arithmetic and report (the measurement itself runs in `make bench-fleet`)."""

from __future__ import annotations

import numpy as np

from bench.fleet import entry_shapes, make_entry, markdown


def test_entry_sizes_are_the_served_cache_entries():
    """Tiny sizes as the service reports them (docs/api.md): 64 x 32 x 32 BEV, 6 x 32 x 34 x 16 frustum."""
    rng = np.random.default_rng(0)
    warp = make_entry(entry_shapes("tiny", "warp"), 0.0, rng)
    project = make_entry(entry_shapes("tiny", "project"), 0.0, rng)
    assert warp.features.shape == (64, 32, 32) and warp.intrinsics is None
    assert project.features.shape == (6, 32, 34, 16) and project.cam_to_ego.shape == (6, 4, 4)
    assert warp.nbytes == 64 * 32 * 32 * 4 + (16 + 18) * 8
    assert entry_shapes("official", "warp")["features"] == (256, 100, 100)


def _timing(median: float, spread: float) -> dict:
    return {"median_ms": median, "min_ms": median - spread, "p25_ms": median - spread, "p75_ms": median + spread, "repeats": 4}


def test_report_verdicts_use_the_spread():
    doc = {
        "generated_at": "t", "duration_s": 1.0, "tiny_frame_ms": 20.0,
        "machine": {"load_before": [0.1, 0, 0], "load_after": [0.2, 0, 0], "cpus": 2},
        "store_writes": [
            {"config": "tiny", "mode": "warp", "entry_bytes": 262416, "local_ms": _timing(0.001, 0.0), "redis_ms": _timing(0.5, 0.1),
             "redis_mb_per_s": 500.0, "redis_pct_of_tiny_frame": 2.5},
            {"config": "tiny", "mode": "project", "entry_bytes": 419840, "local_ms": _timing(0.001, 0.0), "redis_ms": _timing(0.95, 0.2),
             "redis_mb_per_s": 400.0, "redis_pct_of_tiny_frame": 4.75},
            {"config": "official", "mode": "warp", "entry_bytes": 10240272, "local_ms": _timing(0.001, 0.0), "redis_ms": _timing(40.0, 1.0),
             "redis_mb_per_s": 250.0, "redis_pct_of_tiny_frame": 200.0},
        ],
        "failover": [{"first_after_kill_ms": 30.0, "normal_ms": 20.0, "ratio": 1.5}],
        "replicas": [{"replicas": 1, "round": 0, "throughput_fps": 20.0, "p50_ms": 50, "p99_ms": 80, "errors": {}},
                     {"replicas": 2, "round": 0, "throughput_fps": 19.0, "p50_ms": 52, "p99_ms": 90, "errors": {"503": 2}}],
    }  # fmt: skip
    text = markdown(doc, "resworld bench fleet")
    assert "2.5 % (pass)" in text  # 0.6 ms at the 75th percentile is 3 % of 20 ms
    assert "4.8 % (within noise)" in text  # 1.15 ms is 5.75 %: the margin is inside the spread
    assert "scale only" in text and "0.95x throughput" in text
    assert "| 2 | 0 | 19.0 | 52 | 90 | 2 |" in text


def test_the_fleet_and_soak_runs_are_bench_subcommands():
    """``resworld bench fleet`` / ``resworld bench soak`` parse to their run, and quote a command that reproduces it."""
    import argparse

    from bench import cli, fleet, soak

    parser = argparse.ArgumentParser(prog="resworld bench")
    cli.add_arguments(parser)
    args = parser.parse_args(["fleet", "--rounds", "2", "--load-s", "1.5"])
    assert args.run == "fleet" and (args.rounds, args.load_s) == (2, 1.5)
    again = parser.parse_args(fleet.command_line(args).split()[2:])
    assert vars(again) == vars(args)
    args = parser.parse_args(["soak", "--soak-s", "20", "--json", "/tmp/s.json"])
    assert args.run == "soak" and (args.soak_s, args.json) == (20.0, "/tmp/s.json")
    assert fleet.command_line(parser.parse_args(["fleet"])).startswith("resworld bench fleet --model-dir weights/tiny-export")
    assert parser.parse_args(soak.command_line(args).split()[2:]) == args
    assert parser.parse_args(["--smoke", "--json", "b.json"]).run is None  # the suite, as before
