"""What ``resworld drive`` reports: per-episode rows, per-method means, a Markdown table, figures.

As NAVSIM's scorer does, every number starts as a row of one method on one episode
(:func:`episode_rows`, written as CSV before any mean is taken); the table's rows are
means of those (:func:`summary_rows`):

* PDM score and its parts: the mean over all PDM start states of the method (NAVSIM
  averages over scenarios, not over scenes);
* driving score and route completion: the mean over episodes; success rate: the share
  of episodes that succeeded (Bench2Drive);
* infractions per km: the count of each kind over all episodes divided by the route
  distance driven in them;
* latency: p50 and p99 of every planner call (closed loop and PDM starts), and the calls
  over the budget (nuPlan's 1 s).

Figures (matplotlib, Agg backend, imported only when a figure is asked for): a bird's
eye view per episode (drivable area, agents at the start, every method's driven path
beside the reference planner's, infractions marked) and one summary figure.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .episode import EpisodeResult
from .scoring import PENALTIES, ClosedLoopResult, PdmResult

INFRACTION_KINDS: tuple[str, ...] = tuple(PENALTIES)
PDM_FIELDS: tuple[str, ...] = ("pdms", "nc", "dac", "ttc", "ep", "comfort")
LATENCY_FIELDS: tuple[str, ...] = ("latency_p50_ms", "latency_p99_ms", "budget_misses")


@dataclass(frozen=True, eq=False)
class EpisodeRecord:
    """One method driven through one episode: the closed loop, its score, and the PDM starts.

    ``pdm`` holds one result per PDM start state scored (empty when PDM was not run);
    ``pdm_latencies_s`` the planner call time of each of those starts.
    """

    index: int  # the episode's position in the run
    method: str
    result: EpisodeResult
    closed: ClosedLoopResult
    pdm: tuple[PdmResult, ...] = ()
    pdm_latencies_s: tuple[float, ...] = ()

    @property
    def episode_id(self) -> str:
        return self.result.episode_id

    @property
    def latencies_s(self) -> np.ndarray:
        return np.concatenate([np.asarray(self.result.latencies_s, dtype=np.float64), np.asarray(self.pdm_latencies_s)])


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if len(values) else None


def episode_rows(records: Sequence[EpisodeRecord]) -> list[dict[str, Any]]:
    """One row per (episode, method): the closed-loop score, the PDM means of its starts, latency."""
    rows = []
    for r in records:
        lat = r.latencies_s
        row: dict[str, Any] = {
            "episode": r.episode_id,
            "method": r.method,
            "end_reason": r.result.end_reason,
            "steps": int(len(r.result.plans)),
            "route_length_m": r.result.route_length_m,
            **r.closed.as_row(),
            "pdm_starts": len(r.pdm),
        }
        for name in PDM_FIELDS:
            row[name] = _mean([getattr(p, name) for p in r.pdm])
        row["latency_p50_ms"] = float(np.percentile(lat, 50) * 1e3) if lat.size else None
        row["latency_max_ms"] = float(lat.max() * 1e3) if lat.size else None
        row["budget_misses"] = int(np.sum(lat > r.result.budget_s))
        rows.append(row)
    return rows


def summary_rows(records: Sequence[EpisodeRecord], methods: Sequence[str]) -> list[dict[str, Any]]:
    """One row per method, in ``methods`` order (the module docstring says how each is taken)."""
    rows = []
    for method in methods:
        mine = [r for r in records if r.method == method]
        pdm = [p for r in mine for p in r.pdm]
        km = sum(r.closed.progress_m for r in mine) / 1000.0
        counts = {kind: sum(r.closed.counts()[kind] for r in mine) for kind in INFRACTION_KINDS}
        lat = np.concatenate([r.latencies_s for r in mine]) if mine else np.zeros(0)
        budget = mine[0].result.budget_s if mine else math.inf
        row: dict[str, Any] = {"method": method, "episodes": len(mine), "pdm_starts": len(pdm)}
        for name in PDM_FIELDS:
            row[name] = _mean([getattr(p, name) for p in pdm])
        row.update(
            driving_score=_mean([r.closed.driving_score for r in mine]),
            route_completion=_mean([r.closed.route_completion for r in mine]),
            success_rate=_mean([float(r.closed.success) for r in mine]),
            km_driven=km,
            infractions=counts,
            # per km of route driven; undefined (None) when nothing was driven
            infractions_per_km={kind: (n / km if km > 0 else None) for kind, n in counts.items()},
            end_reasons={reason: sum(r.result.end_reason == reason for r in mine)
                         for reason in sorted({r.result.end_reason for r in mine})},
            planner_calls=int(lat.size),
            latency_p50_ms=float(np.percentile(lat, 50) * 1e3) if lat.size else None,
            latency_p99_ms=float(np.percentile(lat, 99) * 1e3) if lat.size else None,
            budget_misses=int(np.sum(lat > budget)),
        )
        rows.append(row)
    return rows


# --------------------------------------------------------------------------- text


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """The per-method table: PDMS and its parts (x100, NAVSIM's scale), driving score,
    completion and success (x100), infractions per km, latency."""
    kinds = [k for k in INFRACTION_KINDS if k != "stop_sign"]  # the world has no stop signs
    short = {"collision_pedestrian": "ped/km", "collision_vehicle": "veh/km", "collision_static": "static/km",
             "red_light": "red/km"}
    head = ["method", "PDMS", "NC", "DAC", "TTC", "EP", "C", "DS", "RC", "success", *[short[k] for k in kinds],
            "p50 ms", "p99 ms", "over budget"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for r in rows:
        pct = [None if r[n] is None else 100.0 * r[n] for n in (*PDM_FIELDS, "driving_score", "route_completion", "success_rate")]
        per_km = [r["infractions_per_km"][k] for k in kinds]
        cells = [f"`{r['method']}`", *[_fmt(v, 1) for v in pct], *[_fmt(v, 2) for v in per_km],
                 _fmt(r["latency_p50_ms"], 0), _fmt(r["latency_p99_ms"], 0), f"{r['budget_misses']}/{r['planner_calls']}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_csv(path: Path, rows: Sequence[dict[str, Any]]) -> Path:
    """Rows (dicts with the same keys) as CSV; None as an empty cell."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["episode", "method"])
        writer.writeheader()
        for row in rows:
            writer.writerow({k: "" if v is None else v for k, v in row.items()})
    return path


# --------------------------------------------------------------------------- figures


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")  # files only, never a window
    import matplotlib.pyplot as plt

    return plt


def _draw_polygons(ax: Any, geom: Any, **style: Any) -> None:
    for poly in getattr(geom, "geoms", [geom]):
        x, y = poly.exterior.xy
        ax.fill(x, y, **style)
        for hole in poly.interiors:
            hx, hy = hole.xy
            ax.fill(hx, hy, color="white", zorder=style.get("zorder", 0))


def _box_outline(box: np.ndarray) -> np.ndarray:
    x, y, length, width, heading = box
    c, s = np.cos(heading), np.sin(heading)
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1], [1, 1]]) * np.array([length / 2, width / 2])
    return local @ np.array([[c, s], [-s, c]]) + np.array([x, y])


METHOD_COLOURS = {"model": "tab:blue", "prior": "tab:cyan", "model_no_ego": "tab:purple",
                  "constant_velocity": "tab:orange", "ego_mlp": "tab:green", "reference": "black"}
INFRACTION_MARKERS = {"collision_pedestrian": "X", "collision_vehicle": "s", "collision_static": "D",
                      "red_light": "^", "stop_sign": "v"}


def plot_episode(path: Path, records: Sequence[EpisodeRecord]) -> Path:
    """The bird's-eye view of one episode: road, agents at the start, each method's path
    (the reference planner's dashed black), infractions marked where they happened."""
    assert records and len({r.episode_id for r in records}) == 1, "one episode's records"
    plt = _pyplot()
    first = records[0].result
    paths = [r.result.ego.xy for r in records]
    route = np.asarray(first.map.route.coords)
    everything = np.concatenate(paths + [route])
    lo, hi = everything.min(axis=0) - 15.0, everything.max(axis=0) + 15.0
    fig, ax = plt.subplots(figsize=(7, 7))
    _draw_polygons(ax, first.map.drivable, color="0.85", zorder=0)
    ax.plot(route[:, 0], route[:, 1], color="0.55", lw=6, alpha=0.35, zorder=1, label="route")
    agents = first.agents
    for a in np.nonzero(agents.valid[0])[0]:
        box = agents.boxes[0, a]
        if np.all(np.isfinite(box)) and np.all((box[:2] > lo) & (box[:2] < hi)):
            outline = _box_outline(box)
            ax.plot(outline[:, 0], outline[:, 1], color="0.35" if agents.kind[a] != 1 else "tab:red", lw=0.7, zorder=2)
    for r in records:
        xy = r.result.ego.xy
        colour = METHOD_COLOURS.get(r.method, None)
        style = {"ls": "--", "lw": 1.6} if r.method == "reference" else {"lw": 1.4}
        label = f"{r.method} (DS {r.closed.driving_score:.2f}, {r.result.end_reason})"
        ax.plot(xy[:, 0], xy[:, 1], color=colour, zorder=4, label=label, **style)
        for inf in r.closed.infractions:
            ax.scatter([inf.xy[0]], [inf.xy[1]], marker=INFRACTION_MARKERS.get(inf.kind, "o"), s=60,
                       facecolor="none", edgecolor=colour or "red", linewidths=1.5, zorder=5)
    start = paths[0][0]
    ax.scatter([start[0]], [start[1]], marker="o", color="black", zorder=6, s=25)
    kinds = sorted({i.kind for r in records for i in r.closed.infractions})
    for kind in kinds:  # legend entries for the infraction markers that occur
        ax.scatter([], [], marker=INFRACTION_MARKERS.get(kind, "o"), facecolor="none", edgecolor="0.2", label=kind)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_title(f"{first.episode_id} ({first.mode} agents)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)  # beside the map, never over it
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_summary(path: Path, rows: Sequence[dict[str, Any]]) -> Path:
    """One figure of the table: PDMS and driving score per method, and infractions per km."""
    plt = _pyplot()
    methods = [r["method"] for r in rows]
    x = np.arange(len(methods))
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    for k, (name, label) in enumerate((("pdms", "PDMS"), ("driving_score", "driving score"),
                                       ("route_completion", "route completion"), ("success_rate", "success rate"))):
        values = [np.nan if r[name] is None else 100.0 * r[name] for r in rows]
        left.bar(x + (k - 1.5) * 0.2, values, width=0.2, label=label)
    left.set_xticks(x, methods, rotation=30, ha="right")
    left.set_ylim(0, 100)
    left.set_ylabel("score x 100")
    left.legend(fontsize=8, ncol=4, loc="lower center", bbox_to_anchor=(0.5, 1.0))  # above the bars
    bottom = np.zeros(len(methods))
    for kind in INFRACTION_KINDS:
        values = np.array([r["infractions_per_km"][kind] or 0.0 for r in rows])
        if values.any():
            right.bar(x, values, bottom=bottom, label=kind)
            bottom += values
    right.set_xticks(x, methods, rotation=30, ha="right")
    right.set_ylabel("infractions per km")
    if bottom.any():
        right.legend(fontsize=8)
    episodes = rows[0]["episodes"] if rows else 0
    fig.suptitle(f"resworld drive: {episodes} episodes", y=1.06)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
