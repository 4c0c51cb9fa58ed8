"""Smooth sensor paths through the synthetic worlds.

A path is made of straight lines and circular arcs in the ``z = height`` plane, tangent
continuous, sampled every ``step_m`` metres of arc length. Each pose faces along the path
(yaw = heading, no roll or pitch), so a sensor's +x axis points forward. Loops are traversed
counter-clockwise and continue ``overlap_m`` past their start, so the end of a path revisits
the area mapped first.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from rolling_bonxai.sim.world import World
from rolling_bonxai.types import FloatArray

__all__ = ["Trajectory", "city_path", "loop_path", "street_path"]


class Trajectory(NamedTuple):
    """Poses sampled along a path.

    Attributes:
        world_from_sensor: (M, 4, 4) float64 poses, world frame, metres.
        distance_m: (M,) float64 cumulative arc length at each pose, metres, from 0.
    """

    world_from_sensor: FloatArray
    distance_m: FloatArray

    @property
    def positions(self) -> FloatArray:
        """(M, 3) float64 sensor positions, world frame, metres."""
        return np.ascontiguousarray(self.world_from_sensor[:, :3, 3])

    @property
    def length_m(self) -> float:
        """Arc length from the first to the last pose, metres."""
        return float(self.distance_m[-1]) if self.distance_m.size else 0.0


# A segment is ("line", x0, y0, x1, y1, 0.0) or ("arc", cx, cy, radius, angle0, angle1); arcs
# turn counter-clockwise when angle1 > angle0.
_Segment = tuple[str, float, float, float, float, float]


def _segment_length(seg: _Segment) -> float:
    if seg[0] == "line":
        return math.hypot(seg[3] - seg[1], seg[4] - seg[2])
    return abs(seg[5] - seg[4]) * seg[3]


def _segment_at(seg: _Segment, s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Position and heading at arc lengths ``s`` (metres from the segment start)."""
    if seg[0] == "line":
        _, x0, y0, x1, y1, _ = seg
        length = max(math.hypot(x1 - x0, y1 - y0), 1e-12)
        u = s / length
        heading = math.atan2(y1 - y0, x1 - x0)
        return x0 + u * (x1 - x0), y0 + u * (y1 - y0), np.full(s.shape, heading)
    _, cx, cy, r, a0, a1 = seg
    sign = 1.0 if a1 >= a0 else -1.0
    a = a0 + sign * s / r
    return cx + r * np.cos(a), cy + r * np.sin(a), a + sign * np.pi / 2.0


def _sample(
    segments: list[_Segment], step_m: float, total_m: float, height_m: float, *, closed: bool
) -> Trajectory:
    """Sample the segments every ``step_m`` up to ``total_m`` (repeated cyclically if closed)."""
    if not step_m > 0.0:
        raise ValueError(f"step_m must be > 0, got {step_m}")
    lengths = np.array([_segment_length(seg) for seg in segments])
    cycle = float(lengths.sum())
    starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    n = math.floor(total_m / step_m + 1e-9) + 1
    dist = np.arange(n) * step_m
    local = np.mod(dist, cycle) if closed else np.minimum(dist, cycle)
    idx = np.clip(np.searchsorted(starts, local, side="right") - 1, 0, len(segments) - 1)
    x = np.zeros(n)
    y = np.zeros(n)
    yaw = np.zeros(n)
    for k, seg in enumerate(segments):
        sel = idx == k
        if np.any(sel):
            x[sel], y[sel], yaw[sel] = _segment_at(seg, local[sel] - starts[k])
    poses = np.zeros((n, 4, 4))
    c, s = np.cos(yaw), np.sin(yaw)
    poses[:, 0, 0] = c
    poses[:, 0, 1] = -s
    poses[:, 1, 0] = s
    poses[:, 1, 1] = c
    poses[:, 2, 2] = 1.0
    poses[:, 3, 3] = 1.0
    poses[:, 0, 3] = x
    poses[:, 1, 3] = y
    poses[:, 2, 3] = height_m
    return Trajectory(poses, dist.astype(np.float64))


def _rounded_rectangle(
    x0: float, y0: float, x1: float, y1: float, radius: float, start_xy: tuple[float, float]
) -> list[_Segment]:
    """Counter-clockwise rounded rectangle starting on the bottom edge at ``start_xy``."""
    r = radius
    half_pi = np.pi / 2.0
    sx = start_xy[0]
    return [
        ("line", sx, y0, x1 - r, y0, 0.0),
        ("arc", x1 - r, y0 + r, r, -half_pi, 0.0),
        ("line", x1, y0 + r, x1, y1 - r, 0.0),
        ("arc", x1 - r, y1 - r, r, 0.0, half_pi),
        ("line", x1 - r, y1, x0 + r, y1, 0.0),
        ("arc", x0 + r, y1 - r, r, half_pi, np.pi),
        ("line", x0, y1 - r, x0, y0 + r, 0.0),
        ("arc", x0 + r, y0 + r, r, np.pi, 1.5 * np.pi),
        ("line", x0 + r, y0, sx, y0, 0.0),
    ]


def loop_path(
    length_m: float = 1200.0,
    step_m: float = 1.0,
    height_m: float = 1.8,
    corner_radius_m: float = 8.0,
    aspect: float = 1.0,
    overlap_m: float = 100.0,
    center_xy: tuple[float, float] = (0.0, 0.0),
) -> Trajectory:
    """A rounded-rectangle loop of a given length, independent of any world.

    The loop's sides are axis aligned with width/height ratio ``aspect``, centred on
    ``center_xy``; it starts in the middle of the bottom side heading +x and runs
    counter-clockwise for ``length_m + overlap_m`` metres, so the last ``overlap_m`` metres
    drive over the start again.

    Args:
        length_m: Length of one lap, metres (> 8 * corner_radius_m).
        step_m: Arc length between consecutive poses, metres.
        height_m: Sensor height above the ground, metres.
        corner_radius_m: Radius of the rounded corners, metres.
        aspect: Width (along x) divided by height (along y), > 0.
        overlap_m: Distance driven past the start, metres (>= 0).
        center_xy: Loop centre, world frame, metres.

    Returns:
        The trajectory.
    """
    r = corner_radius_m
    if not (r > 0.0 and aspect > 0.0 and overlap_m >= 0.0):
        raise ValueError("corner_radius_m and aspect must be > 0, overlap_m >= 0")
    # perimeter = 2 (W + H) - 8 r + 2 pi r with W = aspect * H
    h = (length_m + 8.0 * r - 2.0 * np.pi * r) / (2.0 * (1.0 + aspect))
    w = aspect * h
    if min(w, h) <= 2.0 * r:
        raise ValueError(f"length_m {length_m} is too short for corner radius {r}")
    cx, cy = center_xy
    segs = _rounded_rectangle(cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2, r, (cx, cy))
    return _sample(segs, step_m, length_m + overlap_m, height_m, closed=True)


def city_path(
    world: World,
    length_m: float = 1000.0,
    step_m: float = 1.0,
    height_m: float = 1.8,
    corner_radius_m: float = 8.0,
    overlap_m: float = 100.0,
) -> Trajectory:
    """A loop along the street centrelines of a :func:`city_world`, at least ``length_m`` long.

    The loop is the smallest rectangle of ``nx × ny`` blocks (``ny <= nx <= ny + 1``),
    centred on the origin, whose lap is at least ``length_m``; its corners are rounded inside
    the intersections. The path runs counter-clockwise from the middle of the bottom street,
    one full lap plus ``overlap_m`` metres, so it ends on streets it mapped at the start.

    Args:
        world: A grid city (``world.block_pitch_m > 0``).
        length_m: Minimum lap length, metres.
        step_m: Arc length between consecutive poses, metres.
        height_m: Sensor height above the ground, metres.
        corner_radius_m: Corner radius, metres (< half the street width).
        overlap_m: Distance driven past the start, metres (>= 0).

    Returns:
        The trajectory; its length is the lap plus ``overlap_m``.

    Raises:
        ValueError: if the world is not a grid city or the loop does not fit in it.
    """
    pitch = world.block_pitch_m
    if pitch <= 0.0:
        raise ValueError("city_path needs a grid world (block_pitch_m > 0), see city_world")
    if not 0.0 < corner_radius_m < world.street_width_m / 2.0:
        raise ValueError(f"corner_radius_m must be in (0, {world.street_width_m / 2.0})")
    r = corner_radius_m
    corner_loss = 8.0 * r - 2.0 * np.pi * r
    nx = ny = 1
    while 2.0 * (nx + ny) * pitch - corner_loss < length_m:
        if nx == ny:
            nx += 1
        else:
            ny += 1
    x0 = -math.floor(nx / 2) * pitch
    y0 = -math.floor(ny / 2) * pitch
    x1 = x0 + nx * pitch
    y1 = y0 + ny * pitch
    bx0, by0, bx1, by1 = world.bounds_xy
    if x0 < bx0 or y0 < by0 or x1 > bx1 or y1 > by1:
        raise ValueError(
            f"a {nx}x{ny}-block loop ({length_m} m) does not fit the world; use a larger extent"
        )
    lap = 2.0 * (nx + ny) * pitch - corner_loss
    start = (0.5 * (x0 + x1) + 0.5 * pitch * ((nx + 1) % 2), y0)
    # Start mid-block rather than in an intersection when nx is even.
    segs = _rounded_rectangle(x0, y0, x1, y1, r, start)
    return _sample(segs, step_m, lap + overlap_m, height_m, closed=True)


def street_path(
    world: World, step_m: float = 0.5, height_m: float = 1.8, lane_offset_m: float = 2.0
) -> Trajectory:
    """Drive down a :func:`street_world` and back (out on the right lane, U-turn, return).

    Out along ``y = -lane_offset_m`` heading +x from ``x = 5`` to 10 m before the far wall,
    a U-turn of radius ``lane_offset_m``, then back along ``y = +lane_offset_m`` to
    ``x = 5``: the second half revisits everything the first half saw.

    Args:
        world: A street world (street along +x centred on ``y = 0``).
        step_m: Arc length between consecutive poses, metres.
        height_m: Sensor height, metres.
        lane_offset_m: Lateral offset of each lane from the centreline, metres (0 < . <= 3).

    Returns:
        The trajectory.
    """
    if not 0.0 < lane_offset_m <= 3.0:
        raise ValueError(f"lane_offset_m must be in (0, 3], got {lane_offset_m}")
    x_end = float(world.bounds_xy[2]) - 11.0 - lane_offset_m
    a = lane_offset_m
    segs: list[_Segment] = [
        ("line", 5.0, -a, x_end, -a, 0.0),
        ("arc", x_end, 0.0, a, -np.pi / 2.0, np.pi / 2.0),
        ("line", x_end, a, 5.0, a, 0.0),
    ]
    total = sum(_segment_length(seg) for seg in segs)
    return _sample(segs, step_m, total, height_m, closed=False)
