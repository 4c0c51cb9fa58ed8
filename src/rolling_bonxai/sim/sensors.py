"""Simulated range sensors: a spinning lidar and a pinhole depth camera.

Sensor frames follow REP-103 body conventions: +x forward, +y left, +z up. A pose
``world_from_sensor`` is a (4, 4) float64 homogeneous transform, so
``p_world = R @ p_sensor + t``; the sensor origin in the world is ``t``. Every function
returns points in the **world** frame, in metres, as (N, 3) float64 arrays.
"""

from __future__ import annotations

import numpy as np

from rolling_bonxai.sim._kernels import cast_rays
from rolling_bonxai.sim.world import World
from rolling_bonxai.types import FloatArray, Points

__all__ = [
    "cast_world_rays",
    "depth_camera",
    "depth_camera_directions",
    "lidar_directions",
    "spinning_lidar",
]


def _check_pose(world_from_sensor: FloatArray) -> FloatArray:
    pose = np.asarray(world_from_sensor, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"world_from_sensor must be a finite (4, 4) array, got {pose.shape}")
    return pose


def lidar_directions(
    rows: int = 64, cols: int = 1024, vfov_deg: tuple[float, float] = (-22.5, 22.5)
) -> FloatArray:
    """Unit beam directions of a spinning lidar in its own frame.

    Row ``r`` has elevation ``vfov_deg[0] + r * (vfov_deg[1] - vfov_deg[0]) / (rows - 1)``
    (both limits included; a single row sits at ``vfov_deg[0]``); column ``c`` has azimuth
    ``2 * pi * c / cols`` counter-clockwise from +x about +z. Order is row-major.

    Args:
        rows: Number of beams (elevations), >= 1.
        cols: Number of azimuth steps per revolution, >= 1.
        vfov_deg: (lowest, highest) elevation in degrees.

    Returns:
        (rows * cols, 3) float64 unit vectors, sensor frame.
    """
    if rows < 1 or cols < 1:
        raise ValueError(f"rows and cols must be >= 1, got {rows}, {cols}")
    lo, hi = np.deg2rad(vfov_deg[0]), np.deg2rad(vfov_deg[1])
    elev = np.full(1, lo) if rows == 1 else np.linspace(lo, hi, rows)
    azim = 2.0 * np.pi * np.arange(cols) / cols
    ce, se = np.cos(elev)[:, None], np.sin(elev)[:, None]
    dirs = np.stack(
        [
            (ce * np.cos(azim)[None, :]).ravel(),
            (ce * np.sin(azim)[None, :]).ravel(),
            np.broadcast_to(se, (rows, cols)).ravel(),
        ],
        axis=1,
    )
    return np.ascontiguousarray(dirs)


def depth_camera_directions(
    width: int = 640, height: int = 480, hfov_deg: float = 87.0
) -> FloatArray:
    """Pixel rays of a pinhole camera looking along the sensor +x axis.

    The image's right points to sensor -y and its down to sensor -z (REP-103 body frame, not
    the optical frame). Pixels are square: ``f = (width / 2) / tan(hfov / 2)``; pixel
    ``(u, v)`` (column, row, centre at ``u + 0.5``) maps to
    ``(1, -(u + 0.5 - width / 2) / f, -(v + 0.5 - height / 2) / f)``. The x component is 1,
    so a ray parameter ``t`` equals the depth along +x.

    Args:
        width: Image width in pixels, >= 1.
        height: Image height in pixels, >= 1.
        hfov_deg: Horizontal field of view in degrees, in (0, 180).

    Returns:
        (height * width, 3) float64 directions (x = 1), sensor frame, row-major pixels.
    """
    if width < 1 or height < 1:
        raise ValueError(f"width and height must be >= 1, got {width}, {height}")
    if not 0.0 < hfov_deg < 180.0:
        raise ValueError(f"hfov_deg must be in (0, 180), got {hfov_deg}")
    f = (width / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2.0)
    u = (np.arange(width) + 0.5 - width / 2.0) / f
    v = (np.arange(height) + 0.5 - height / 2.0) / f
    vv, uu = np.meshgrid(v, u, indexing="ij")
    dirs = np.stack([np.ones(vv.size), -uu.ravel(), -vv.ravel()], axis=1)
    return np.ascontiguousarray(dirs)


def cast_world_rays(
    world: World, origin: FloatArray, directions: FloatArray, t_max: float
) -> FloatArray:
    """First-hit ray parameter of each ray against a world.

    Only the primitives within ``t_max * max|direction|`` of the origin are tested (spatial
    hash), nearest first.

    Args:
        world: The scene.
        origin: (3,) float64 ray origin, world frame, metres.
        directions: (N, 3) float64 non-zero directions, world frame.
        t_max: Largest ray parameter (metres for unit directions).

    Returns:
        (N,) float64 ``t`` with hit point ``origin + t * direction``; ``inf`` for no hit.
    """
    o = np.ascontiguousarray(origin, dtype=np.float64).reshape(3)
    d = np.ascontiguousarray(directions, dtype=np.float64).reshape(-1, 3)
    if d.shape[0] == 0:
        return np.zeros(0)
    reach = float(t_max) * float(np.sqrt(np.max(np.sum(d * d, axis=1))))
    boxes, cyls = world.nearby(o, reach)
    return cast_rays(
        o,
        d,
        float(t_max),
        np.ascontiguousarray(boxes[:, :6]),
        np.ascontiguousarray(boxes[:, 6]),
        np.ascontiguousarray(cyls[:, :5]),
        np.ascontiguousarray(cyls[:, 5]),
        world.ground,
    )


def spinning_lidar(
    world: World,
    world_from_sensor: FloatArray,
    rows: int = 64,
    cols: int = 1024,
    vfov_deg: tuple[float, float] = (-22.5, 22.5),
    max_range_m: float = 30.0,
    *,
    return_misses: bool = True,
) -> Points:
    """One revolution of an ideal spinning lidar (no noise, no motion distortion).

    Beams are those of :func:`lidar_directions`, rotated by the pose.

    Args:
        world: The scene.
        world_from_sensor: (4, 4) float64 pose of the sensor in the world frame.
        rows: Number of beams.
        cols: Azimuth steps per revolution.
        vfov_deg: (lowest, highest) beam elevation in degrees.
        max_range_m: Maximum range, metres (> 0).
        return_misses: When True, a beam that hits nothing within range yields the point at
            exactly ``max_range_m`` along it (a mapper then treats it as a max-range miss:
            free space along the beam, no hit); when False such beams are dropped.

    Returns:
        (N, 3) float64 points, world frame, metres, in beam order (row-major), N =
        rows * cols with misses returned.
    """
    directions = lidar_directions(rows, cols, vfov_deg)
    return _sense(world, world_from_sensor, directions, max_range_m, return_misses)


def depth_camera(
    world: World,
    world_from_sensor: FloatArray,
    width: int = 640,
    height: int = 480,
    hfov_deg: float = 87.0,
    max_range_m: float = 6.0,
    *,
    return_misses: bool = False,
) -> Points:
    """An ideal depth camera looking along the sensor +x axis (REP-103 body frame).

    Pixel rays are those of :func:`depth_camera_directions`; depth is measured along +x
    (like a real depth image), so a pixel is valid when the surface it sees has depth
    ``<= max_range_m``.

    Args:
        world: The scene.
        world_from_sensor: (4, 4) float64 pose of the camera body frame in the world.
        width: Image width in pixels.
        height: Image height in pixels.
        hfov_deg: Horizontal field of view in degrees.
        max_range_m: Maximum depth, metres (> 0).
        return_misses: When True, a pixel with no surface within range yields the point at
            depth ``max_range_m`` along its ray; by default such pixels are dropped (a real
            camera reports no depth there).

    Returns:
        (N, 3) float64 points, world frame, metres, row-major pixel order.
    """
    directions = depth_camera_directions(width, height, hfov_deg)
    return _sense(world, world_from_sensor, directions, max_range_m, return_misses)


def _sense(
    world: World,
    world_from_sensor: FloatArray,
    directions: FloatArray,
    max_range_m: float,
    return_misses: bool,
) -> Points:
    """Cast (N, 3) sensor-frame ray directions from the sensor pose; world-frame points.

    A ray's parameter ``t`` is the distance in units of its direction's length (depth for
    the camera, range for the lidar); rays that hit nothing within ``max_range_m`` end
    there when ``return_misses``, else they are dropped.
    """
    if not max_range_m > 0.0:
        raise ValueError(f"max_range_m must be > 0, got {max_range_m}")
    pose = _check_pose(world_from_sensor)
    dirs = np.ascontiguousarray(directions @ pose[:3, :3].T)
    origin = np.ascontiguousarray(pose[:3, 3])
    t = cast_world_rays(world, origin, dirs, max_range_m)
    hit = np.isfinite(t)
    if return_misses:
        t = np.where(hit, t, max_range_m)
    else:
        dirs, t = dirs[hit], t[hit]
    return np.ascontiguousarray(origin + dirs * t[:, None])
