"""deploy/grafana/resworld.json: valid dashboard JSON whose every PromQL metric exists in a real scrape."""

from __future__ import annotations

import json
import re
from pathlib import Path

import httpx
from prometheus_client.parser import text_string_to_metric_families

from clients import ResWorldClient
from clients.sdk import frame_from_world
from resworld_data.world import RenderConfig, Scene
from resworld_fleet.process import ServerProcess
from tests.service.conftest import SERVER_SETTINGS, warp_model  # noqa: F401  (a fixture: a tiny export)

DASHBOARD = Path(__file__).resolve().parents[2] / "deploy" / "grafana" / "resworld.json"
PROMQL_WORDS = {
    "sum", "min", "max", "avg", "count", "by", "without", "rate", "irate", "increase", "histogram_quantile",
    "le", "on", "ignoring", "group_left", "group_right", "offset", "and", "or", "unless", "bool", "label_values",
}  # fmt: skip
SERIES_SUFFIXES = {"counter": ("_total",), "histogram": ("_bucket", "_sum", "_count"), "gauge": ("",)}


def expressions(dashboard: dict) -> list[str]:
    return [t["expr"] for p in dashboard["panels"] for t in p.get("targets", [])]


def metric_names(expr: str) -> set[str]:
    """Series names in a PromQL expression: identifiers that are not functions, keywords, labels or variables."""
    text = re.sub(r'"[^"]*"', '""', expr)  # label values and legend text
    text = re.sub(r"\{[^}]*\}", "", text)  # label matchers
    text = re.sub(r"\[[^\]]*\]", "", text)  # range selectors ([$__rate_interval])
    text = re.sub(r"\b(by|without)\s*\([^)]*\)", "", text)  # grouping labels
    names = set(re.findall(r"[A-Za-z_:][A-Za-z0-9_:]*", text))
    return {n for n in names if n not in PROMQL_WORDS and not re.fullmatch(r"\d.*", n)}


def test_metric_names_reads_promql():
    expr = 'histogram_quantile(0.95, sum by (le, stage) (rate(resworld_stage_seconds_bucket{job=~"$job"}[$__rate_interval])))'
    assert metric_names(expr) == {"resworld_stage_seconds_bucket"}
    assert metric_names("sum(a_total) / sum(rate(b_count[5m]))") == {"a_total", "b_count"}


def test_dashboard_is_well_formed():
    dash = json.loads(DASHBOARD.read_text())
    assert dash["uid"] and dash["panels"]
    ids = [p["id"] for p in dash["panels"]]
    assert len(ids) == len(set(ids))
    for p in dash["panels"]:
        g = p["gridPos"]
        assert g["x"] + g["w"] <= 24 and p["targets"], p["title"]
    exprs = expressions(dash)
    assert any("histogram_quantile" in e and "_bucket" in e for e in exprs)
    named = set().union(*(metric_names(e) for e in exprs))
    for required in ("resworld_cached_bytes", "resworld_cached_bytes_budget", "resworld_store_up", "resworld_store_errors_total", "resworld_watchers"):
        assert required in named, required


def test_every_dashboard_metric_is_in_a_real_scrape(warp_model):
    frames = list(Scene.generate(seed=1, duration_s=1.5).frames(render=RenderConfig(height=96, width=256)))
    with ServerProcess(warp_model.model_dir, SERVER_SETTINGS) as server:
        with ResWorldClient(server.url) as client:
            for f in frames:
                client.plan(frame_from_world(f, session_id="graf"))
        scrape = httpx.get(server.url + "/metrics", timeout=10).text
    exposed = set()
    for fam in text_string_to_metric_families(scrape):
        exposed.update(s.name for s in fam.samples)
        # a labelled counter with no child yet (no store error so far) is declared by HELP/TYPE alone
        exposed.update(fam.name + suffix for suffix in SERIES_SUFFIXES.get(fam.type, ("",)))
    wanted = set().union(*(metric_names(e) for e in expressions(json.loads(DASHBOARD.read_text()))))
    assert wanted and sorted(wanted - exposed) == []
