"""Synthetic worlds, sensors and paths for tests, demos and benchmarks.

Everything here is deterministic for a given seed and lives in the world frame (metres,
``z`` up; sensor frames follow REP-103: +x forward, +y left, +z up).

Example:
    >>> from rolling_bonxai import sim
    >>> world = sim.street_world(seed=0)
    >>> path = sim.street_path(world)
    >>> points = sim.spinning_lidar(world, path.world_from_sensor[0], rows=16, cols=512)
"""

from __future__ import annotations

import numpy as np

from rolling_bonxai.sim.sensors import (
    cast_world_rays,
    depth_camera,
    depth_camera_directions,
    lidar_directions,
    spinning_lidar,
)
from rolling_bonxai.sim.trajectory import Trajectory, city_path, loop_path, street_path
from rolling_bonxai.sim.world import World, city_world, street_world

__all__ = [
    "Trajectory",
    "World",
    "cast_world_rays",
    "city_path",
    "city_world",
    "depth_camera",
    "depth_camera_directions",
    "lidar_directions",
    "loop_path",
    "spinning_lidar",
    "street_path",
    "street_world",
    "warmup",
]


def warmup() -> None:
    """Compile (or load from the cache) the simulator's kernels with a tiny scene."""
    world = World.build(
        np.array([[1.0, -1.0, 0.0, 2.0, 1.0, 1.0]]), np.array([[0.0, 3.0, 0.5, 0, 2]])
    )
    pose = np.eye(4)
    pose[2, 3] = 0.5
    spinning_lidar(world, pose, rows=2, cols=8, max_range_m=5.0)
