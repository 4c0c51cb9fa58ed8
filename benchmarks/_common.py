"""Helpers shared by the benchmarks: machine facts, timing, workloads, octomap glue."""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from rolling_bonxai import RollingParams

HIT, MISS, CLAMP_MIN, CLAMP_MAX, THRESHOLD = 0.7, 0.4, 0.12, 0.97, 0.5
AVIA_DIR = (
    Path(os.environ.get("ROLLING_BONXAI_DATA", "/work/shared/data")) / "hku_avia_main_building"
)


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def machine_info() -> dict[str, str]:
    """CPU model, core counts and library versions, for the record."""
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count() or 0
    mem = "unknown"
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem = f"{int(line.split()[1]) / 1024**2:.1f} GiB"
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": f"{os.cpu_count()} logical, {usable} usable",
        "memory": mem,
        "os": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": _version("numba"),
        "rolling-bonxai": _version("rolling-bonxai"),
        "octomap-python": _version("octomap-python"),
    }


def window_params(root: Path, args: Any, **overrides: object) -> RollingParams:
    """A disk-backed rolling map's parameters from ``args`` (resolution, chunk_size, radius,
    max_range: m, m, chunks, m), chunks stored under ``root``, then ``overrides`` (dotted)."""
    from rolling_bonxai import RollingParams

    return RollingParams().with_overrides(
        **{
            "occupancy.resolution": args.resolution,
            "rolling.coordinate_system.chunk_size": args.chunk_size,
            "rolling.loading_policy.neighborhood.radius": args.radius,
            "rolling.asyncio.enable_io": True,
            "rolling.storage.full_save_folder_path": str(root),
            "sensor_model.max_range": args.max_range,
            **overrides,
        }
    )


def median_time(fn: Callable[[], Any], runs: int, setup: Callable[[], Any] | None = None) -> float:
    """Median wall time of ``fn()`` in seconds over ``runs`` calls (``setup`` untimed)."""
    times = []
    for _ in range(runs):
        if setup is not None:
            setup()
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


@dataclass
class Workload:
    """A sequence of clouds inserted one after the other (one cloud for the sim workloads).

    ``clouds`` are (N, 3) float64 world-frame points already rounded to float32 (octomap
    stores float32 points, so both mappers see bit-identical input); ``origins`` are the
    matching (3,) sensor positions, also float32-rounded.
    """

    name: str
    resolution: float
    max_range: float
    clouds: list[NDArray[np.float64]]
    origins: list[NDArray[np.float64]]
    notes: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def n_points(self) -> int:
        return sum(c.shape[0] for c in self.clouds)


def f32(a: NDArray[Any]) -> NDArray[np.float64]:
    """Round to float32 and back to contiguous float64."""
    return np.ascontiguousarray(np.asarray(a, dtype=np.float32), dtype=np.float64)


def push_misses_beyond_range(
    points: NDArray[np.float64], origin: NDArray[np.float64], max_range: float
) -> NDArray[np.float64]:
    """Move max-range returns 1 m beyond ``max_range``.

    The simulator puts a no-return beam at exactly ``max_range``. Octomap counts a point
    with ``|p - origin| <= maxrange`` as a hit, we count ``>= max_range`` as a miss, so
    a point exactly at the limit would be a hit for one and a miss for the other. 1 m beyond
    makes both treat it as a truncated, free-only ray.
    """
    d = points - origin
    r = np.linalg.norm(d, axis=1)
    far = r >= max_range - 1e-6
    out = points.copy()
    out[far] = origin + d[far] * ((max_range + 1.0) / r[far])[:, None]
    return out


def lidar_workload() -> Workload:
    from rolling_bonxai import sim

    world = sim.street_world(seed=0)
    pose = sim.street_path(world, step_m=0.5).world_from_sensor[100]
    max_range = 30.0
    pts = sim.spinning_lidar(world, pose, rows=64, cols=1024, max_range_m=max_range)
    origin = f32(pose[:3, 3])
    cloud = f32(push_misses_beyond_range(pts, pose[:3, 3], max_range))
    n_miss = int(np.sum(np.linalg.norm(cloud - origin, axis=1) > max_range))
    return Workload(
        "a: lidar 64x1024, street_world",
        0.05,
        max_range,
        [cloud],
        [origin],
        f"street_world(seed=0), pose street_path[100] (x={pose[0, 3]:.1f} m), "
        f"{n_miss} no-return beams placed 1 m beyond range",
    )


def depth_workload() -> Workload:
    from rolling_bonxai import sim

    world = sim.street_world(seed=0)
    yaw = np.deg2rad(-50.0)
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    pose[:3, 3] = [50.0, -2.0, 1.8]
    pts = sim.depth_camera(world, pose, width=640, height=480, hfov_deg=87.0, max_range_m=6.0)
    return Workload(
        "b: depth 640x480, street_world",
        0.02,
        6.0,
        [f32(pts)],
        [f32(pose[:3, 3])],
        "camera at (50, -2, 1.8) m, yaw -50 deg (towards parked cars and fronts); "
        "pixels without a surface within 6 m dropped",
    )


def avia_workload(n_scans: int = 20, resolution: float = 0.1, max_range: float = 30.0) -> Workload:
    from rolling_bonxai.adapters import ScanDataset

    ds = ScanDataset(AVIA_DIR, poses="optimized", frame="world")
    clouds, origins = [], []
    for i in range(n_scans):
        scan = ds[i]
        clouds.append(f32(scan.points))
        origins.append(f32(scan.world_from_body[:3, 3]))
    return Workload(
        f"c: Livox Avia x{n_scans}, real",
        resolution,
        max_range,
        clouds,
        origins,
        f"hku_avia_main_building scans 0..{n_scans - 1} (optimized poses), "
        f"origin = pose translation",
    )


# --------------------------------------------------------------------------- octomap glue
def octomap_tree(resolution: float) -> Any:
    import octomap

    tree = octomap.OcTree(resolution)
    tree.setProbHit(HIT)
    tree.setProbMiss(MISS)
    tree.setClampingThresMin(CLAMP_MIN)
    tree.setClampingThresMax(CLAMP_MAX)
    tree.setOccupancyThres(THRESHOLD)
    return tree


def octomap_insert(tree: Any, wl: Workload, discretize: bool) -> None:
    for cloud, origin in zip(wl.clouds, wl.origins, strict=True):
        tree.insertPointCloud(cloud, origin, maxrange=wl.max_range, discretize=discretize)


def octomap_occupied(tree: Any, wl: Workload) -> NDArray[np.int64]:
    """Octomap's occupied voxels as OUR voxel indices (int64 (K, 3)).

    Only hit endpoints ever become occupied, so the candidates are the endpoint voxels of
    every inserted point, ``floor(p / res)`` (octomap's key is that plus 2^15). Each
    candidate's metric centre ``(i + 0.5) * res`` is looked up in octomap with
    ``getLabels`` (which maps the centre to octomap's own key, pruned nodes included), so the
    key offset never enters the comparison.
    """
    inv = 1.0 / wl.resolution
    cand = np.unique(np.floor(np.concatenate(wl.clouds) * inv).astype(np.int64), axis=0)
    labels = tree.getLabels(np.ascontiguousarray((cand + 0.5) * wl.resolution))
    occupied: NDArray[np.int64] = cand[np.asarray(labels) == 1]
    return occupied


def octomap_labels_at(tree: Any, voxels: NDArray[Any], resolution: float) -> NDArray[np.int32]:
    """Octomap label (-1 unknown, 0 free, 1 occupied) at the centre of each of our voxels."""
    centres = np.ascontiguousarray((np.asarray(voxels, dtype=np.float64) + 0.5) * resolution)
    return np.asarray(tree.getLabels(centres), dtype=np.int32)


def jaccard(a: NDArray[Any], b: NDArray[Any]) -> tuple[float, int, int, int]:
    """|A∩B| / |A∪B| of two (K, 3) integer voxel sets, plus |A|, |B| and |A∩B|."""
    ka = {tuple(v) for v in np.asarray(a, dtype=np.int64).tolist()}
    kb = {tuple(v) for v in np.asarray(b, dtype=np.int64).tolist()}
    inter = len(ka & kb)
    union = len(ka | kb)
    return (inter / union if union else 1.0), len(ka), len(kb), inter
