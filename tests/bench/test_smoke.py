"""``resworld bench --smoke`` end to end: every section runs and the JSON/Markdown come out.

One smoke run (tiny exports in a temporary cache, real servers on loopback) shared
by the tests below. Nothing here looks at how fast anything was.
"""

from __future__ import annotations

import json
import shutil

import pytest

from bench.report import RATIO_KEYS
from bench.suite import SECTIONS

# the whole suite at smoke size takes about 3 minutes of the 2 cores: make test-all runs it, make test leaves it out
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory, export_tiny):
    from resworld_cli import main

    out = tmp_path_factory.mktemp("bench")
    json_path, md_path = out / "bench.json", out / "BENCHMARKS.md"
    # the suite reuses a cached export of the same config and weights: the session's random-init
    # tiny project export is that one (the warp model is the shipped checkpoint, exported here)
    shutil.copytree(export_tiny("project").model_dir, out / "cache" / "tiny-project")
    code = main(["bench", "--smoke", "--quiet", "--json", str(json_path), "--markdown", str(md_path), "--cache-dir", str(out / "cache")])
    return code, json.loads(json_path.read_text()), md_path.read_text()


def test_every_section_ran(smoke_run):
    code, doc, _ = smoke_run
    assert doc["errors"] == {}, doc["errors"]
    assert code == 0
    assert set(doc["sections"]) == set(SECTIONS)
    assert doc["smoke"] is True
    # an export of the same config and weights is reused; the shipped checkpoint's is made
    assert doc["models"]["tiny-project"]["reused_export"] is True
    assert doc["models"]["tiny-warp"]["reused_export"] is False


def test_json_has_the_ratios_beside_the_tables(smoke_run):
    _, doc, _ = smoke_run
    assert tuple(doc["ratios"]) == RATIO_KEYS
    for key, value in doc["ratios"].items():
        if key.endswith("_official"):
            assert value is None  # smoke skips official
        else:
            assert isinstance(value, float) and value == value, key  # a number, not NaN
    assert set(doc["targets"]) == set(RATIO_KEYS)
    machine = doc["machine"]
    assert machine["threads_used"] >= 1 and "amx_int8" in machine["isa"] and machine["versions"]["onnxruntime"]
    assert doc["command"].startswith("resworld bench --smoke --json ")


def test_section_contents(smoke_run):
    _, doc, _ = smoke_run
    s = doc["sections"]
    stages = s["stages"]["configs"]["tiny"]
    assert [r["stage"] for r in stages["stages"]] == ["image_stage", "bev_stage", "head"]
    assert stages["per_frame"]["max_abs_trajectory_diff_m"] < 1e-3  # both runtimes compute the same thing
    assert {r["temporal_mode"] for r in s["stateful"]["rows"]} == {"warp", "project"}
    assert {r["encoding"] for r in s["overhead"]["rows"]} >= {"JSON, base64 JPEG", "msgpack, binary JPEG"}
    assert {r["sessions"] for r in s["concurrency"]["rows"]} == {1, 2}
    assert all(r["ok"] > 0 for r in s["concurrency"]["rows"])
    image = s["roofline"]["configs"]["tiny"]["stages"]["image_stage"]
    assert image["flops"]["total"] > 0 and image["flops"]["unknown"] == []
    variants = {r["variant"]: r for r in s["precision"]["configs"]["tiny"]["rows"]}
    assert "max_waypoint_diff_m" in variants["int8 (image + bev)"]
    memory = {m["temporal_mode"]: m for m in s["memory"]["modes"]}
    assert memory["warp"]["cached_bytes_per_frame"] > 0 and memory["project"]["cached_bytes_per_frame"] > 0
    assert [r["sessions"] for r in memory["warp"]["rss"]] == doc["sections"]["memory"]["counts"]
    warm = s["memory"]["after_warmup"]
    assert {(r["temporal_mode"], r["max_batch_size"], r["arena"]) for r in warm} >= {("warp", 8, "arena off"), ("project", 1, "arena on")}
    assert all(r["rss_after_warmup_bytes"] > 0 for r in warm)
    best = s["torch_best"]["configs"]["tiny"]
    eager = [r for r in best["rows"] if not r["compile"]]
    assert {(r["threads"], r["wait_policy"]) for r in eager} >= {(1, "PASSIVE"), (1, "ACTIVE")}
    assert all("error" not in r and r["max_abs_trajectory_diff_m"] < 1e-3 for r in eager)
    assert best["best"] in {r["variant"] for r in eager}
    frame = s["roofline"]["tiny_frame"]
    assert frame["gflop"] > 0 and frame["pct_of_peak"] > 0 and "Engine.run_batch" in frame["source"]
    trained = s["precision"]["trained_tiny"]
    assert trained is None or trained["variant"] in variants


def test_markdown_report(smoke_run):
    _, doc, text = smoke_run
    assert text.startswith("# Benchmarks")
    assert doc["command"] in text.splitlines()[2]
    for title in ("## Machine", "## Targets (DESIGN section 4)") + tuple(f"## {t}" for _, t in SECTIONS.values()):
        assert title in text, title
