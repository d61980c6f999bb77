"""Small worlds for the synthetic-world tests (fast on 2 CPU cores)."""

from __future__ import annotations

from resworld_data.world import RenderConfig, WorldConfig

SMALL_WORLD = WorldConfig(grid_size=(3, 3), num_vehicles=14, num_parked=8, num_pedestrians=12, warmup_s=3.0)
TINY_RENDER = RenderConfig(height=24, width=64)
