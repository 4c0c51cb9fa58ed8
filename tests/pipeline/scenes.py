"""A looping drive through a room of walls, as frames with poses (shared by pipeline tests)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from rolling_bonxai.pipeline.source import Frame
from tests.conftest import ring_scan


def loop_poses(n: int, radius_m: float = 3.0, laps: float = 1.0) -> list[np.ndarray]:
    """(4, 4) map_from_sensor poses on a circle (yawing with the path), 10 Hz."""
    poses = []
    for i in range(n):
        angle = 2 * np.pi * laps * i / n
        pose = np.eye(4)
        c, s = np.cos(angle), np.sin(angle)
        pose[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        pose[:3, 3] = [radius_m * c, radius_m * s, 0.1]
        poses.append(pose)
    return poses


def sensor_points(pose: np.ndarray, seed: int) -> np.ndarray:
    """(N, 3) points of walls 1.5 m around the sensor, in the sensor frame."""
    world = ring_scan(pose[:3, 3], 1.5, n=400, seed=seed)
    points: np.ndarray = (world - pose[:3, 3]) @ pose[:3, :3]
    return points


class LoopSource:
    """Frames along :func:`loop_poses` (points in the sensor frame, poses attached)."""

    offline = True

    def __init__(self, n: int = 40, laps: float = 1.5) -> None:
        self.poses = loop_poses(n, laps=laps)

    @property
    def total_frames(self) -> int:
        return len(self.poses)

    def describe(self) -> str:
        return f"loop of {len(self.poses)} scans"

    def __iter__(self) -> Iterator[Frame]:
        for i, pose in enumerate(self.poses):
            yield Frame(sensor_points(pose, i), "sensor", i * 100_000_000, pose, index=i)
