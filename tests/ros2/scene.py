"""The scene every ROS 2 test maps: a robot driving through a round room, TF from DDS.

Shared by the test processes and the scenario scripts they run inside a network namespace,
so the expected map is computed from exactly the clouds and transforms sent.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai.config import RollingParams
from tests.conftest import ring_scan

TOPIC_IN = "/rb_test/cloud"
MAP_FRAME = "map"
BASE_FRAME = "base_link"
LIDAR_FRAME = "lidar"
RESOLUTION = 0.1
LIDAR_HEIGHT_M = 0.5
STEP_M = 0.3


def scene_params(root: Path | None = None) -> RollingParams:
    """Small map (10 cm voxels, 1.6 m chunks) with the test topic; chunk files when ``root``."""
    values: dict[str, object] = {
        "frame_id": MAP_FRAME,
        "topic_in": TOPIC_IN,
        "occupancy.resolution": RESOLUTION,
        "rolling.coordinate_system.chunk_size": 1.6,
        "rolling.loading_policy.neighborhood.radius": 2,
        "sensor_model.max_range": 10.0,
        "stats.publish_rate": 5.0,
        "rolling.asyncio.enable_io": root is not None,
        "rolling.storage.full_save_folder_path": str(root) if root is not None else "",
    }
    return RollingParams().with_overrides(**values)


def cloud_stamp_ns(i: int) -> int:
    """Stamp of cloud ``i``: 1 s apart, starting at 100 s."""
    return (100 + i) * 1_000_000_000


def scene_clouds(n: int = 4, points: int = 3000) -> list[tuple[NDArray[np.float32], int]]:
    """``n`` (points, 3) float32 clouds in the lidar frame, metres, with their stamps."""
    clouds = []
    for i in range(n):
        world = ring_scan(np.array([0.0, 0.0, 0.0]), 3.0, points, seed=i, z_spread=1.0)
        lidar = world - np.array([STEP_M * i, 0.0, LIDAR_HEIGHT_M])
        clouds.append((lidar.astype(np.float32), cloud_stamp_ns(i)))
    return clouds


def _transform(parent: str, child: str, stamp_ns: int, xyz: tuple[float, float, float]) -> Any:
    from rolling_bonxai.adapters.ros2 import convert, idl

    return idl.TransformStamped(
        header=convert.header(stamp_ns, parent),
        child_frame_id=child,
        transform=idl.Transform(translation=idl.Vector3(x=xyz[0], y=xyz[1], z=xyz[2])),
    )


def tf_messages(n: int = 4) -> tuple[Any, list[Any]]:
    """The static TFMessage (base_link ← lidar) and the /tf messages (map ← base_link).

    The base moves ``STEP_M`` along x per second, sampled every 0.5 s around the clouds.
    """
    from rolling_bonxai.adapters.ros2 import idl

    static = idl.TFMessage(
        transforms=[_transform(BASE_FRAME, LIDAR_FRAME, 0, (0.0, 0.0, LIDAR_HEIGHT_M))]
    )
    dynamic = []
    for k in range(-2, 2 * n + 2):
        stamp = cloud_stamp_ns(0) + k * 500_000_000
        x = STEP_M * (stamp - cloud_stamp_ns(0)) / 1e9
        dynamic.append(
            idl.TFMessage(transforms=[_transform(MAP_FRAME, BASE_FRAME, stamp, (x, 0.0, 0.0))])
        )
    return static, dynamic


def expected_voxels(params: RollingParams, n: int = 4, points: int = 3000) -> set[tuple[int, ...]]:
    """Occupied voxels of a ServerCore fed the same clouds and TF directly (no DDS)."""
    from rolling_bonxai.adapters.pointcloud2 import encode_xyz
    from rolling_bonxai.pipeline import ServerCore

    static, dynamic = tf_messages(n)
    with ServerCore(params) as core:
        core.on_tf_message(static, static=True)
        for message in dynamic:
            core.on_tf_message(message, static=False)
        for pts, stamp in scene_clouds(n, points):
            result = core.on_pointcloud2(encode_xyz(pts, frame_id=LIDAR_FRAME, stamp_ns=stamp))
            assert result.status == "mapped", result.message
        return voxel_set(core.occupied_voxels(0).points_m, params.occupancy.resolution)


def voxel_set(centres_m: Any, resolution: float) -> set[tuple[int, ...]]:
    """Voxel indices of (N, 3) voxel centres, metres."""
    keys = np.floor(np.asarray(centres_m, dtype=np.float64) / resolution).astype(np.int64)
    return {tuple(int(v) for v in row) for row in keys}
