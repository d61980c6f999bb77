"""``resworld drive`` without a model: determinism, the JSON's fields, the report files, argument errors.

Episodes are short (a 2 s time limit: four replanning steps) in a small world, and
only the baselines that need no service drive them (constant velocity, the
privileged reference), so these tests need neither an export nor a server.
"""

from __future__ import annotations

import json
import math

import pytest

from resworld_data.world import WorldConfig
from resworld_drive import cli
from resworld_drive.cli import DriveConfig, run_drive, write_outputs
from resworld_drive.report import INFRACTION_KINDS, LATENCY_FIELDS, PDM_FIELDS

SMALL_WORLD = WorldConfig(grid_size=(3, 3), num_vehicles=8, num_parked=4, num_pedestrians=4, warmup_s=2.0)
UNIT_FIELDS = (*PDM_FIELDS, "driving_score", "route_completion", "success_rate")


def tiny_config(seed: int, workers: int = 1) -> DriveConfig:
    return DriveConfig(scenes=2, seed=seed, methods=("constant_velocity", "reference"), timeout_s=2.0,
                       route_length_m=150.0, world=SMALL_WORLD, pdm_every=16, workers=workers)


def without_latency(summary: dict) -> dict:
    """The summary with the fields that measure time (and nothing else) removed."""
    out = json.loads(json.dumps(summary))
    for row in out["rows"]:
        for name in LATENCY_FIELDS:
            row.pop(name)
    out["config"].pop("workers")
    return out


@pytest.fixture(scope="module")
def runs():
    """Seed 3 twice (one and two workers) and seed 4 once."""
    lines: list[str] = []
    return {
        "a": run_drive(tiny_config(3), progress=lines.append),
        "b": run_drive(tiny_config(3, workers=2)),
        "other": run_drive(tiny_config(4)),
        "progress": lines,
    }


def test_the_same_seed_gives_the_same_scores(runs):
    a, b, other = (without_latency(runs[k].summary) for k in ("a", "b", "other"))
    assert a == b  # bit for bit, with one worker or two
    assert a["episode_ids"] == ["ep-3-0-t0", "ep-3-1-t0"] and other["episode_ids"] == ["ep-4-0-t0", "ep-4-1-t0"]
    # another seed drives other scenes: the scores move (the test could fail)
    assert [r["route_completion"] for r in a["rows"]] != [r["route_completion"] for r in other["rows"]]
    assert len(runs["progress"]) == 2 and runs["progress"][-1].startswith("drive: episode 2/2")


def test_the_json_carries_every_field_of_the_interface(runs, tmp_path):
    run = runs["a"]
    write_outputs(run, tmp_path / "drive.json", tmp_path / "drive.md", tmp_path / "out")
    data = json.loads((tmp_path / "drive.json").read_text())
    assert data["episodes"] == 2 and data["seed"] == 3
    assert data["config"]["methods"] == ["constant_velocity", "reference"] and data["config"]["agents"] == "non-reactive"
    assert [r["method"] for r in data["rows"]] == ["constant_velocity", "reference"]
    for row in data["rows"]:
        assert row["episodes"] == 2 and row["pdm_starts"] >= 2
        for name in UNIT_FIELDS:
            assert 0.0 <= row[name] <= 1.0, (row["method"], name, row[name])
        assert set(row["infractions_per_km"]) == set(INFRACTION_KINDS)
        assert all(v is None or (v >= 0 and math.isfinite(v)) for v in row["infractions_per_km"].values())
        # four replanning steps per episode, plus one PDM start each
        assert row["planner_calls"] == 2 * 4 + row["pdm_starts"]
        assert row["latency_p50_ms"] <= row["latency_p99_ms"] and 0 <= row["budget_misses"] <= row["planner_calls"]
        assert sum(row["end_reasons"].values()) == 2
    assert data["service"] is None
    assert sum(data["episode_kinds"][k] for k in ("turn", "trivial")) <= 2


def test_the_report_files(runs, tmp_path):
    run = runs["a"]
    write_outputs(run, tmp_path / "drive.json", tmp_path / "drive.md", tmp_path / "out")
    table = (tmp_path / "drive.md").read_text().splitlines()
    assert table[0].startswith("`resworld drive`: 2 episodes, seed 3")
    header = [c.strip() for c in table[2].strip("|").split("|")]
    assert header[:10] == ["method", "PDMS", "NC", "DAC", "TTC", "EP", "C", "DS", "RC", "success"]
    assert table[4].startswith("| `constant_velocity` |") and table[5].startswith("| `reference` |")
    csv_lines = (tmp_path / "out" / "episodes.csv").read_text().splitlines()
    assert len(csv_lines) == 1 + 2 * 2  # a row per episode and method, before any mean
    assert csv_lines[0].startswith("episode,method,end_reason")
    for name in ("bev/ep-3-0-t0.png", "bev/ep-3-1-t0.png", "summary.png"):
        data = (tmp_path / "out" / name).read_bytes()
        assert data.startswith(b"\x89PNG") and len(data) > 5000


def test_command_line_errors_name_the_problem(tmp_path, capsys):
    from resworld_cli import main

    out = tmp_path / "x.json"
    assert main(["drive", "--scenes", "1", "--seed", "1", "--json", str(out)]) == 2
    assert "need the service: give --url or --model-dir" in capsys.readouterr().err
    assert main(["drive", "--scenes", "1", "--seed", "1", "--methods", "reference,modle", "--json", str(out)]) == 2
    assert "unknown 'modle'" in capsys.readouterr().err
    assert main(["drive", "--scenes", "0", "--seed", "1", "--methods", "reference", "--json", str(out)]) == 2
    assert "scenes must be >= 1" in capsys.readouterr().err
    assert main(["drive", "--model-dir", str(tmp_path), "--scenes", "1", "--seed", "1", "--json", str(out)]) == 2
    assert "model_dir: no manifest.json" in capsys.readouterr().err
    assert main(["drive", "--scenes", "1", "--seed", "1", "--methods", "ego_mlp", "--ego-mlp",
                 str(tmp_path / "none.npz"), "--json", str(out)]) == 2
    assert "ego-MLP weights not found" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(SystemExit):
        main(["drive", "--url", "http://x", "--model-dir", str(tmp_path), "--scenes", "1", "--seed", "1", "--json", str(out)])
    assert cli.DriveConfig(scenes=1, seed=0).methods == ("model", "prior", "model_no_ego", "constant_velocity",
                                                         "ego_mlp", "reference")
