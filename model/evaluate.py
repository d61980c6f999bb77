"""Open-loop evaluation of a planner and two baselines on synthetic samples.

The planner is a PyTorch checkpoint (``.safetensors``) or an exported model
directory run through onnxruntime; both see the same samples and produce the
same JSON layout::

    {"rows": [{"method", "style", "l2": {"1s", "2s", "3s", "avg"},
               "collision": {"1s", "2s", "3s", "avg"}}, ...], "samples": N,
     "refinement": {"uniad" | "vad": {"final_l2_avg", "prior_l2_avg", "change_pct",
                    "ci95_pct", "clusters", "clusters_better"}, "resamples": R}}

L2 in metres, collision in %. Methods: ``model`` (the final, refined trajectory),
``prior`` (the same model's prior trajectory, so that the refinement's gain is in
every table) and the baselines constant velocity from the CAN bus (current velocity
held for 3 s), any given (``ego_mlp``: the ego-status-only MLP, from the command line by
default) and stationary (all zeros). ``refinement`` (only with a prior) is the
final's change of average L2 against the prior with a 95 % paired bootstrap
interval over scenes: the samples of one scene are not independent, so whole
scenes are resampled (a sample without a ``scene`` is a cluster of its own).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from model.metrics import MetricAccumulator, constant_velocity_offsets, cumulative, occupancy
from resworld_runtime.offline import INPUT_KEYS

# the head's trajectory outputs, by their graph output names; each (B, modes, steps, 2) per-step offsets
TRAJECTORY_KEYS = ("final_trajectory", "prior_trajectory")
# batch of numpy inputs -> {"final_trajectory", "prior_trajectory"}; a bare array is the final trajectory alone
Planner = Callable[[dict[str, np.ndarray]], "Mapping[str, np.ndarray] | np.ndarray"]
# a baseline planner: one sample -> its (steps, 2) cumulative waypoints
Baseline = Callable[[dict[str, Any]], np.ndarray]
# method name of each trajectory in the tables
METHOD_OF = {"final_trajectory": "model", "prior_trajectory": "prior"}
# resamples of the refinement's bootstrap interval (seeded: the same samples give the same interval)
BOOTSTRAP_RESAMPLES = 4000
STYLE_NAMES = {"uniad": "UniAD", "vad": "VAD"}


def torch_planner(checkpoint: str | Path) -> tuple[Planner, dict[str, Any]]:
    from model.checkpoint import load_checkpoint

    cfg, model = load_checkpoint(checkpoint)
    return module_planner(model), cfg.to_dict()


def module_planner(model: Any) -> Planner:
    """A planner over an in-memory ``ResWorld`` (put in eval mode here)."""
    import torch

    model.eval()

    def plan(batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        with torch.no_grad():
            out = model(**{k: torch.from_numpy(np.ascontiguousarray(batch[k])) for k in INPUT_KEYS})
        return {k: getattr(out, k).numpy() for k in TRAJECTORY_KEYS}

    return plan


def onnx_planner(model_dir: str | Path, threads: int = 0) -> tuple[Planner, dict[str, Any]]:
    from resworld_runtime.offline import plan_offline
    from resworld_runtime.loader import RuntimeOptions, load_model

    runtime = load_model(model_dir, RuntimeOptions(intra_op_threads=threads))
    config = runtime.manifest.config

    def plan(batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = plan_offline(runtime.run, config, **{k: batch[k] for k in INPUT_KEYS})
        return {k: out[k] for k in TRAJECTORY_KEYS}

    return plan, config


def load_planner(path: str | Path, threads: int = 0) -> tuple[Planner, dict[str, Any]]:
    """A checkpoint file -> PyTorch; a directory with manifest.json -> onnxruntime."""
    path = Path(path)
    if path.is_dir():
        return onnx_planner(path, threads)
    return torch_planner(path)


def stack(samples: Sequence[dict[str, Any]], keys: Sequence[str]) -> dict[str, np.ndarray]:
    return {k: np.stack([np.asarray(s[k]) for s in samples]) for k in keys}


def trajectories(planner: Planner, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The planner's trajectories by output name (a bare array is ``final_trajectory``)."""
    out = planner(batch)
    if isinstance(out, np.ndarray):
        return {"final_trajectory": out}
    unknown = set(out) - set(TRAJECTORY_KEYS)
    if "final_trajectory" not in out or unknown:
        raise ValueError(f"a planner returns {sorted(TRAJECTORY_KEYS)} (final required), got {sorted(out)}")
    return dict(out)


class _Tally:
    """The metric sums of one set of samples: the planner's trajectories, the baselines, the paired averages."""

    def __init__(self, with_planner: bool, baselines: Mapping[str, Baseline]):
        self.planned: dict[str, MetricAccumulator] = {"model": MetricAccumulator()} if with_planner else {}
        self.baseline_plans = {"constant_velocity": _constant_velocity, **baselines, "stationary": _stationary}
        self.baselines = {name: MetricAccumulator() for name in self.baseline_plans}
        self.paired: list[tuple[Any, dict[str, tuple[float, float]]]] = []  # (cluster, style -> (final, prior) avg L2)
        self.samples = 0

    def add(self, cluster: Any, sample: dict[str, Any], plans: Mapping[str, np.ndarray]) -> None:
        """One sample; ``plans``: its commanded mode's cumulative waypoints by trajectory key."""
        gt = cumulative(sample["gt_future"])
        occ = occupancy(sample["agent_boxes"], sample["agent_valid"])
        scored = {key: self.planned.setdefault(METHOD_OF[key], MetricAccumulator()).add(plans[key], gt, occ)
                  for key in TRAJECTORY_KEYS if key in plans}  # model first, then prior
        if len(scored) == len(TRAJECTORY_KEYS):
            final, prior = scored["final_trajectory"], scored["prior_trajectory"]
            averages = {style: (float(np.mean(list(getattr(final, f"l2_{style}").values()))),
                                float(np.mean(list(getattr(prior, f"l2_{style}").values())))) for style in ("uniad", "vad")}
            self.paired.append((cluster, averages))
        for name, plan in self.baseline_plans.items():
            self.baselines[name].add(plan(sample), gt, occ)
        self.samples += 1

    def result(self) -> dict[str, Any]:
        rows = [row for name, acc in {**self.planned, **self.baselines}.items() for row in acc.rows(name)]
        result: dict[str, Any] = {"rows": rows, "samples": self.samples}
        if self.paired:
            result["refinement"] = refinement_interval(self.paired)
        return result


def _constant_velocity(sample: dict[str, Any]) -> np.ndarray:
    return cumulative(constant_velocity_offsets(sample["can_bus"][0]))


def _stationary(sample: dict[str, Any]) -> np.ndarray:
    return np.zeros((len(sample["gt_future"]), 2))


def evaluate(planner: Planner | None, samples: Sequence[dict[str, Any]], batch_size: int = 4,
             baselines: Mapping[str, Baseline] | None = None) -> dict[str, Any]:
    """Metrics of the planner (if any: its final and, when it gives one, its prior
    trajectory) and the baselines over samples with a full future.

    ``baselines``: more planners of one sample each (name -> sample -> (steps, 2) cumulative
    waypoints; e.g. the ego-status MLP), tabulated between constant velocity and stationary.
    """
    return evaluate_groups(planner, {"": samples}, batch_size, baselines)["pooled"]


def evaluate_groups(planner: Planner | None, groups: Mapping[str, Sequence[dict[str, Any]]], batch_size: int = 4,
                    baselines: Mapping[str, Baseline] | None = None) -> dict[str, Any]:
    """:func:`evaluate` of each group of samples (e.g. one held-out dataset seed each) and of all of them pooled.

    Returns ``{"groups": {name: result}, "pooled": result}``, each in :func:`evaluate`'s
    layout. The pooled refinement interval resamples the scenes of every group together
    (a scene is the pair (group, scene)), so it is one interval over all held-out scenes
    rather than an average of per-group intervals.
    """
    pooled = _Tally(planner is not None, baselines or {})
    tallies = {name: _Tally(planner is not None, baselines or {}) for name in groups}
    for name, samples in groups.items():
        for chunk in _scored_chunks(samples, batch_size):
            preds = trajectories(planner, stack(chunk, INPUT_KEYS)) if planner is not None else {}
            for j, sample in enumerate(chunk):
                command = int(sample["command"])
                plans = {key: cumulative(pred[j, command]) for key, pred in preds.items()}
                cluster = (name, sample.get("scene", ("sample", tallies[name].samples)))
                for tally in (tallies[name], pooled):
                    tally.add(cluster, sample, plans)
    return {"groups": {name: t.result() for name, t in tallies.items()}, "pooled": pooled.result()}


def refinement_interval(paired: Sequence[tuple[Any, Mapping[str, tuple[float, float]]]], resamples: int = BOOTSTRAP_RESAMPLES) -> dict[str, Any]:
    """The final's change of average L2 against the prior (%), with a 95 % interval from a
    paired bootstrap that resamples whole clusters (scenes).

    ``paired``: per sample its cluster key and, per metric style, (final, prior) average L2.
    """
    keys = list(dict.fromkeys(key for key, _ in paired))
    where = {key: i for i, key in enumerate(keys)}
    rng = np.random.default_rng(0)
    picks = rng.integers(0, len(keys), (resamples, len(keys)))  # the same resamples for both styles
    out: dict[str, Any] = {"resamples": resamples}
    for style in ("uniad", "vad"):
        sums = np.zeros((len(keys), 2))  # per cluster: sum of final, sum of prior
        for key, averages in paired:
            sums[where[key]] += averages[style]
        final, prior = sums[:, 0].sum(), sums[:, 1].sum()
        boot = sums[picks].sum(axis=1)  # (resamples, 2)
        change = 100.0 * (boot[:, 0] - boot[:, 1]) / np.maximum(boot[:, 1], 1e-12)
        out[style] = {
            "final_l2_avg": final / len(paired),
            "prior_l2_avg": prior / len(paired),
            "change_pct": 100.0 * (final - prior) / prior if prior > 0 else 0.0,
            "ci95_pct": [float(np.percentile(change, 2.5)), float(np.percentile(change, 97.5))],
            "clusters": len(keys),
            "clusters_better": int((sums[:, 0] < sums[:, 1]).sum()),
        }
    return out


def _scored_chunks(samples: Sequence[dict[str, Any]], batch_size: int):
    """Batches of the samples with a whole valid future, assembled one batch at a time."""
    chunk: list[dict[str, Any]] = []
    for i in range(len(samples)):
        sample = samples[i]
        if bool(np.all(sample["gt_valid"])):
            chunk.append(sample)
        if len(chunk) == batch_size:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


def commanded_plans(planner: Planner, samples: Sequence[dict[str, Any]], batch_size: int = 4) -> np.ndarray:
    """(S, steps, 2) cumulative waypoints of each sample's commanded mode (the test-time selection)."""
    out = []
    for start in range(0, len(samples), batch_size):
        chunk = samples[start : start + batch_size]
        preds = trajectories(planner, stack(chunk, INPUT_KEYS))["final_trajectory"]
        out.extend(cumulative(preds[j, int(s["command"])]) for j, s in enumerate(chunk))
    return np.stack(out)


def evaluate_logged(
    planner: Planner, samples: Sequence[dict[str, Any]], batch_size: int = 4, reference: Sequence[Sequence[Sequence[float]]] | None = None
) -> dict[str, Any]:
    """L2 (VAD "AVG" style) of the planner on logged samples without agent boxes (nuScenes).

    Samples come from ``resworld_data.nuscenes.samples.released_samples``; every sample is
    planned, the samples with all 6 future steps are scored. ``reference`` (per-sample
    cumulative waypoints, e.g. the service's plans from ``resworld replay-nuscenes
    --json``) adds their largest distance to these plans, in metres.
    """
    plans = commanded_plans(planner, samples, batch_size)
    frames, scored = [], []
    for sample, plan in zip(samples, plans):
        gt = cumulative(sample["gt_future"])
        full = bool(np.all(sample["gt_valid"]))
        d = np.linalg.norm(plan - gt, axis=-1)
        l2 = {f"{k}s": float(d[: 2 * k].mean()) for k in (1, 2, 3)} if full else None
        if l2 is not None:
            l2["avg"] = float(np.mean([l2["1s"], l2["2s"], l2["3s"]]))
            scored.append(l2)
        frames.append({"sample_token": sample.get("sample_token"), "command": int(sample["command"]),
                       "final_waypoints": plan.tolist(), "l2": l2})
    result: dict[str, Any] = {
        "frames": frames,
        "scored_frames": len(scored),
        "mean_l2": {k: float(np.mean([x[k] for x in scored])) for k in scored[0]} if scored else None,
    }
    if reference is not None:
        ref = np.asarray(reference, dtype=np.float64)
        if ref.shape != plans.shape:
            raise ValueError(f"reference plans have shape {ref.shape}, the samples give {plans.shape}")
        result["max_abs_diff_to_reference_m"] = float(np.abs(ref - plans).max())
    return result


def markdown_table(result: dict[str, Any]) -> str:
    """Paper Table 1 style: one row per method and style."""
    lines = [
        "| method | metric style | L2 1s | L2 2s | L2 3s | L2 avg | CR 1s | CR 2s | CR 3s | CR avg |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in result["rows"]:
        l2 = " | ".join(f"{row['l2'][k]:.3f}" for k in ("1s", "2s", "3s", "avg"))
        cr = " | ".join(f"{row['collision'][k]:.2f}" for k in ("1s", "2s", "3s", "avg"))
        lines.append(f"| {row['method']} | {row['style']} | {l2} | {cr} |")
    lines.append(f"\n{result['samples']} samples; L2 in m, collision rate (CR) in %.")
    for style in ("uniad", "vad"):
        gain = refinement_gain(result, style)
        if gain is None:
            continue
        text = (f"Refinement (model against its own prior, {STYLE_NAMES[style]} avg L2): {gain['final_l2_avg']:.3f} m against "
                f"{gain['prior_l2_avg']:.3f} m ({gain['change_pct']:+.1f} %")
        if "ci95_pct" in gain:
            low, high = gain["ci95_pct"]
            text += f", 95 % interval over {gain['clusters']} scenes [{low:+.1f}, {high:+.1f}] %, better in {gain['clusters_better']} of them"
        lines.append(text + "; negative = the refinement helps).")
    return "\n".join(lines)


def markdown_groups(result: dict[str, Any]) -> str:
    """:func:`evaluate_groups`' result: one line per group (the refinement, the collision
    rates of the final and the prior, the baselines' L2), then the pooled table."""
    methods = [r["method"] for r in result["pooled"]["rows"] if r["style"] == "vad"]
    baselines = [m for m in methods if m not in ("model", "prior", "stationary")]
    lines = [
        "| data | samples | scenes | VAD L2 final | VAD L2 prior | change | 95 % interval | UniAD CR final | UniAD CR prior | "
        + " | ".join(f"{m} VAD L2" for m in baselines) + " |",
        "|---|---|---|---|---|---|---|---|---|" + "---|" * len(baselines),
    ]
    for name, group in [*result["groups"].items(), ("pooled", result["pooled"])]:
        rows = {(r["method"], r["style"]): r for r in group["rows"]}
        base = " | ".join(f"{rows[(m, 'vad')]['l2']['avg']:.3f}" for m in baselines)
        gain = refinement_gain(group, "vad")
        if gain is None:
            lines.append(f"| {name} | {group['samples']} | - | - | - | - | - | - | - | {base} |")
            continue
        low, high = gain.get("ci95_pct", (float("nan"), float("nan")))
        cr = [rows[(m, "uniad")]["collision"]["avg"] for m in ("model", "prior")]
        lines.append(f"| {name} | {group['samples']} | {gain.get('clusters', '-')} | {gain['final_l2_avg']:.3f} | {gain['prior_l2_avg']:.3f} | "
                     f"{gain['change_pct']:+.1f} % | [{low:+.1f}, {high:+.1f}] % | {cr[0]:.2f} % | {cr[1]:.2f} % | {base} |")
    return "\n".join(lines) + "\n\nPooled over every group:\n\n" + markdown_table(result["pooled"])


def refinement_gain(result: dict[str, Any], style: str = "uniad") -> dict[str, Any] | None:
    """Final against prior average L2 of one metric style (with the bootstrap interval when
    the result has one); None without a prior row."""
    rows = {(r["method"], r["style"]): r for r in result["rows"]}
    final, prior = rows.get(("model", style)), rows.get(("prior", style))
    if final is None or prior is None:
        return None
    f, p = final["l2"]["avg"], prior["l2"]["avg"]
    gain: dict[str, Any] = {"final_l2_avg": f, "prior_l2_avg": p, "change_pct": 100.0 * (f - p) / p if p > 0 else 0.0}
    interval = result.get("refinement", {}).get(style)
    if interval is not None:
        gain.update({k: interval[k] for k in ("ci95_pct", "clusters", "clusters_better")})
    return gain
