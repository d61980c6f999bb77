"""How often the scenario events happen and how much of the ego's future they shape.

``python -m resworld_data.world.event_report --world dynamic --scenes 32 --seed 0``
prints, over scenes ``Scene.generate((seed, i))``, i < scenes, at 2 Hz keyframes:

* per event kind the share of keyframes in which it is **active** (the pedestrian is
  on the road between its curbs, the pull-out or cut-in is changing lane, the hard
  brake is braking) with its agent within 50 m of the ego, so in the frame's agents
  and, unless occluded, in the cameras;
* for the keyframes with a full 3 s future, whether the ego's position at 3 s is more
  than 0.5 m from constant velocity (its current speed along its current heading) and,
  for those, the **cause**: the first of the causes below that limited the ego's IDM
  acceleration (``traffic.accelerations(explain=...)``) at some tick of those 3 s, in
  this order: a crossing pedestrian, a leader in or just after a hard brake, a leader
  that cut in, a leader that pulled out, a stop line (red light, left-turn yield),
  any other leader, else the free road (speeding up, slowing for a curve); except that
  a deviation more sideways than along the heading counts as map geometry (the
  route's curves and turns) whatever else happened.

``resworld synth`` prints the same numbers for the scenes it wrote when the world has
events. For a world without events the limiting terms are recomputed from the log
(the traffic model is a function of the logged state), so both worlds are counted
the same way.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field

import numpy as np

from resworld.geometry import ego_xy_to_planning

from .config import FUTURE_STEPS, TICK_RATE_HZ, TICKS_PER_KEYFRAME, WORLD_PRESETS, WorldConfig
from .events import EVENT_CUT_IN, EVENT_HARD_BRAKE, EVENT_NAMES, EVENT_PULL_OUT
from .scene import EGO_CENTRE_AHEAD_M, Scene, scene_occurrences
from .traffic import BOUND_STOP, BOUND_VEHICLE, BOUND_WALKER, accelerations

ACTIVE_RANGE_M = 50.0
DEVIATION_M = 0.5
BRAKE_AFTER_TICKS = 2 * TICK_RATE_HZ  # a leader's hard brake still counts this long after it ends
CAUSES = ("crossing_pedestrian", "hard_brake", "cut_in", "pull_out", "stop_line", "leader", "map_geometry",
          "free_road")


@dataclass
class EventShares:
    """Counts over scenes; ``shares()`` turns them into fractions."""

    scenes: int = 0
    frames: int = 0
    active: dict[str, int] = field(default_factory=lambda: {name: 0 for name in EVENT_NAMES})
    occurred: dict[str, int] = field(default_factory=lambda: {name: 0 for name in EVENT_NAMES})
    samples: int = 0  # frames with a full 3 s future
    deviating: int = 0
    causes: dict[str, int] = field(default_factory=lambda: {name: 0 for name in CAUSES})

    def add(self, other: "EventShares") -> None:
        self.scenes += other.scenes
        self.frames += other.frames
        self.samples += other.samples
        self.deviating += other.deviating
        for table in ("active", "occurred", "causes"):
            for k, v in getattr(other, table).items():
                getattr(self, table)[k] += v

    def shares(self) -> dict:
        return {
            "scenes": self.scenes, "frames": self.frames, "samples": self.samples,
            "events": dict(self.occurred),
            "active_share": {k: v / max(self.frames, 1) for k, v in self.active.items()},
            "deviating_share": self.deviating / max(self.samples, 1),
            "cause_share_of_deviating": {k: v / max(self.deviating, 1) for k, v in self.causes.items()},
        }


def ego_bounds(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Per scene tick, the term limiting the ego (``traffic.BOUND_*``) and its leader."""
    if scene.events is not None:
        return scene.events.log.ego_bound, scene.events.log.ego_leader
    if scene.lights is None:
        raise ValueError(f"{scene.scene_id} carries no signal plan")
    park = (scene.parked.centre, scene.parked.heading, scene.parked.size[:, 0])
    warmup = int(round(scene.config.warmup_s * TICK_RATE_HZ))
    bound, leader = np.zeros(scene.num_ticks, dtype=np.int64), np.zeros(scene.num_ticks, dtype=np.int64)
    for k in range(scene.num_ticks):
        explain: dict[str, np.ndarray] = {}
        accelerations(scene.fleet, scene.lights, park, scene.log.s[k], scene.log.v[k], (warmup + k) / TICK_RATE_HZ,
                      explain=explain)
        bound[k], leader[k] = explain["bound"][0], explain["leader"][0]
    return bound, leader


def scene_shares(scene: Scene, rate: str = "keyframe") -> EventShares:
    """The counts of one scene (module docstring)."""
    out = EventShares(scenes=1)
    occ = scene_occurrences(scene)
    for o in occ:
        out.occurred[o.name] += 1
    ticks = scene.frame_ticks(rate)
    out.frames = len(ticks)
    horizon = FUTURE_STEPS * TICKS_PER_KEYFRAME
    bound, leader = ego_bounds(scene)
    n_fleet = len(scene.fleet.routes)
    # fleet index -> the event kind of that vehicle and when it started
    vehicle_kind, vehicle_start = {}, {}
    if scene.events is not None:
        plan, log = scene.events.plan, scene.events.log
        for j, (kind, start) in enumerate(zip(plan.vehicle_kind, log.vehicle_start)):
            if start >= 0:
                vehicle_kind[plan.first_vehicle + j], vehicle_start[plan.first_vehicle + j] = int(kind), int(start)
    brakes = [(int(o.agent) + 1, o.first_tick, o.last_tick + BRAKE_AFTER_TICKS) for o in occ
              if o.kind == EVENT_HARD_BRAKE]

    for tick in ticks:
        tick = int(tick)
        pose = scene.ego_to_global(tick)
        xy, _ = scene.agent_poses(tick)
        ego_centre = pose[:2, 3] + EGO_CENTRE_AHEAD_M * pose[:2, 0]
        active = {o.name for o in occ
                  if o.first_tick <= tick <= o.last_tick and np.hypot(*(xy[o.agent] - ego_centre)) <= ACTIVE_RANGE_M}
        for name in active:
            out.active[name] += 1
        if tick + horizon >= scene.num_ticks:
            continue
        out.samples += 1
        later = np.linalg.solve(pose, scene.ego_to_global(tick + horizon))[:2, 3]  # ego frame
        cv = np.array([scene.log.v[tick, 0] * horizon / TICK_RATE_HZ, 0.0])
        dev = ego_xy_to_planning(later - cv)
        if np.hypot(*dev) <= DEVIATION_M:
            continue
        out.deviating += 1
        out.causes[_cause(tick, horizon, bound, leader, n_fleet, vehicle_kind, vehicle_start, brakes, dev)] += 1
    return out


def _cause(tick: int, horizon: int, bound: np.ndarray, leader: np.ndarray, n_fleet: int, vehicle_kind: dict,
           vehicle_start: dict, brakes: list, dev: np.ndarray) -> str:
    if abs(dev[0]) >= abs(dev[1]):
        return "map_geometry"  # mostly sideways: the route's curves and turns
    window = range(tick, tick + horizon + 1)
    if any(bound[k] == BOUND_WALKER for k in window):
        return "crossing_pedestrian"
    followed = [(k, int(leader[k])) for k in window if bound[k] == BOUND_VEHICLE]
    if any(v == lead and first <= k <= last for k, lead in followed for v, first, last in brakes):
        return "hard_brake"
    for kind, name in ((EVENT_CUT_IN, "cut_in"), (EVENT_PULL_OUT, "pull_out")):
        if any(vehicle_kind.get(lead) == kind and vehicle_start[lead] <= k for k, lead in followed):
            return name
    if any(bound[k] == BOUND_STOP for k in window):
        return "stop_line"
    if followed:
        return "leader"
    return "free_road"


def event_shares(seed: int, num_scenes: int, config: WorldConfig | None = None, duration_s: float = 19.5,
                 rate: str = "keyframe") -> EventShares:
    """Counts over ``Scene.generate((seed, i), config, duration_s)`` for i < ``num_scenes``
    (19.5 s: the 40 keyframes of ``resworld synth``'s default scene)."""
    total = EventShares()
    for i in range(num_scenes):
        total.add(scene_shares(Scene.generate((seed, i), config, duration_s), rate))
    return total


def format_shares(shares: EventShares) -> str:
    """A fixed-width table of ``shares.shares()``."""
    r = shares.shares()
    lines = [f"{r['scenes']} scenes, {r['frames']} keyframes, {r['samples']} with a full 3 s future",
             f"{'event':<22}{'events':>8}{'active frames':>15}"]
    for name in EVENT_NAMES:
        lines.append(f"{name:<22}{r['events'][name]:>8}{100 * r['active_share'][name]:>14.1f}%")
    lines.append(f"GT at 3 s more than {DEVIATION_M} m from constant velocity: {100 * r['deviating_share']:.1f}% "
                 f"of {r['samples']}")
    lines.append(f"{'cause':<22}{'share of those':>15}")
    for name in CAUSES:
        lines.append(f"{name:<22}{100 * r['cause_share_of_deviating'][name]:>14.1f}%")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m resworld_data.world.event_report",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--world", choices=sorted(WORLD_PRESETS), default="dynamic")
    parser.add_argument("--scenes", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration-s", type=float, default=19.5)
    args = parser.parse_args(argv)
    print(format_shares(event_shares(args.seed, args.scenes, WORLD_PRESETS[args.world](), args.duration_s)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
