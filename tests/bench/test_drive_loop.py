"""``resworld bench drive-loop``: a short run on a real server, its report, its refusals.

The run drives the shipped tiny export through ``resworld serve`` on loopback (two
scenes, two planner calls an episode, 1 and 2 episodes at once; no official config:
its CPU frames take seconds). Nothing here looks at how fast anything was: only at
what was counted, and that the parts of a call nest (server inside round trip inside
call), which holds for any speed.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from bench import drive_loop
from bench.report import owned_sections, write_owned_section

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    from resworld_cli import main

    out = tmp_path_factory.mktemp("drive-loop")
    json_path = out / "dl.json"
    code = main(["bench", "drive-loop", "--model-dir", str(ROOT / "weights" / "tiny-export"), "--scenes", "2",
                 "--episode-s", "1", "--workers", "1,2", "--no-official", "--json", str(json_path)])
    return code, json.loads(json_path.read_text()), json_path.with_suffix(".md").read_text()


def test_every_planner_call_is_timed_and_split(short_run):
    code, doc, _ = short_run
    assert code == 0
    levels = doc["tiny"]["levels"]
    # every level once per image format: raw pixels (the drive's default) and PNG, side by side
    assert [(r["image_format"], r["workers"]) for r in levels] == [("raw", 1), ("raw", 2), ("png", 1), ("png", 2)]
    for r in levels:
        # 1 s episodes plan at 0 and 0.5 s: two calls each, every one answered
        assert r["episodes"] == 2 and r["planner_calls"] == 4
        assert 0 <= r["budget_misses"] <= r["planner_calls"]
        for q in ("p50", "p99"):
            assert r["server_ms"][q] <= r["round_trip_ms"][q] <= r["call_ms"][q]
            assert r["encode_ms"][q] <= r["call_ms"][q]
        assert r["render_ms"]["p50"] > 0 and r["step_ms"]["p50"] >= r["call_ms"]["p50"]  # step = render + call
        assert r["step_ms"]["max"] >= r["call_ms"]["max"]
        assert set(r["server_parts_p50_ms"]) == {"decode_ms", "queue_ms", "image_ms", "bev_ms", "head_ms"}
        assert r["mean_batch_size"] >= 1
    assert doc["official"] == []
    assert doc["tiny"]["model"]["image"] == "256x96"
    assert doc["machine"]["cpu_model"] is not None


def test_the_report_has_a_row_per_level(short_run):
    _, doc, text = short_run
    assert text.startswith("## Drive loop: planner calls against the 1 s budget")
    assert "| tiny (256x96) | raw pixels | 1 | 4 |" in text and "| tiny (256x96) | PNG | 2 | 4 |" in text
    assert "Reading: tiny, raw pixels, at 1 at once" in text and "tiny, PNG, at 2 at once" in text
    assert doc["command"] == ("resworld bench drive-loop --model-dir " + str(ROOT / "weights" / "tiny-export")
                              + " --workers 1,2 --scenes 2 --episode-s 1 --no-official --json " + doc["command"].split()[-1])


def test_the_section_goes_into_the_page_between_its_markers(short_run, tmp_path):
    _, doc, text = short_run
    page = tmp_path / "BENCHMARKS.md"
    page.write_text("# Benchmarks\n\nthe suite's tables\n")
    write_owned_section(page, drive_loop.SECTION, drive_loop.markdown(doc, doc["command"]))
    assert owned_sections(page.read_text())["drive-loop"] == text.strip()
    assert "the suite's tables" in page.read_text()


def test_official_rows_are_read_against_the_budget(short_run):
    """The official part renders as the tiny levels do (its run takes minutes here: the row is a tiny level relabelled)."""
    _, doc, _ = short_run
    level = {**doc["tiny"]["levels"][0], "workers": 1, "budget_misses": 3, "planner_calls": 4}
    official = [{"precision": p, "model": {**doc["tiny"]["model"], "image": "704x256"}, "levels": [level]} for p in ("fp32", "int8")]
    text = drive_loop.markdown({**doc, "official": official}, doc["command"])
    assert "| official fp32 (704x256) | raw pixels | 1 | 4 |" in text and "| official int8 (704x256) | raw pixels | 1 | 4 |" in text
    assert "official int8 on this CPU:" in text and "3 of 4 calls over 1000 ms" in text


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    drive_loop.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_outputs_are_refused_unless_exactly_one_is_given(capsys, tmp_path):
    assert drive_loop.run_command(_args()) == 2
    assert "give --json FILE, or --write-docs" in capsys.readouterr().err
    assert drive_loop.run_command(_args("--write-docs", "--json", str(tmp_path / "x.json"))) == 2
    assert drive_loop.run_command(_args("--json", "docs/x.json")) == 2
    assert "docs/ is written with --write-docs only" in capsys.readouterr().err


def test_bad_settings_are_named(tmp_path, capsys):
    with pytest.raises(SystemExit):
        _args("--workers", "1,x")
    assert "--workers" in capsys.readouterr().err
    assert drive_loop.run_command(_args("--model-dir", str(tmp_path), "--json", str(tmp_path / "x.json"))) == 2
    assert "no manifest.json" in capsys.readouterr().err
    with pytest.raises(ValueError, match="episode_s"):
        drive_loop.DriveLoopConfig(episode_s=0)
    with pytest.raises(ValueError, match="image_formats"):
        drive_loop.DriveLoopConfig(image_formats=("raw", "bmp"))


def test_the_default_run_is_the_documented_one():
    """``make bench-drive``: 16 scenes of 4 s (8 calls each) at 1, 4 and 16 at once, then official fp32 and int8 (about 6 calls each)."""
    cfg = drive_loop.DriveLoopConfig()
    assert cfg.workers == (1, 4, 16) and cfg.scenes == 16 and cfg.official and cfg.budget_ms == 1000.0
    assert int(cfg.official_episode_s / 0.5) == 6
    assert drive_loop.command_line(_args("--write-docs")) == "resworld bench drive-loop --write-docs"
    assert cfg.image_formats == ("raw", "png")
    assert drive_loop.command_line(_args("--write-docs", "--image-formats", "png")) == \
        "resworld bench drive-loop --image-formats png --write-docs"
