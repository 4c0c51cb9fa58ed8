"""Numba kernels of the simulator: ray casting against analytic primitives.

Every ``@njit`` of :mod:`rolling_bonxai.sim` lives in this file (numba's cache does not see
edits to jitted callees in other modules). Each kernel has one thin wrapper below it that
checks dtypes and contiguity; kernels then trust their input.

Primitive layouts (all float64, world frame, metres):

* boxes ``(B, 6)``: ``xmin, ymin, zmin, xmax, ymax, zmax`` (axis aligned);
* cylinders ``(C, 5)``: ``cx, cy, radius, zmin, zmax`` (vertical axis);
* the ground is the plane ``z = 0`` (a flag), seen from above only.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from rolling_bonxai.types import FloatArray

__all__ = ["cast_rays", "primitive_distances"]

_EPS = 1e-12


@njit(cache=True, nogil=True)
def _ray_box(
    ox: float,
    oy: float,
    oz: float,
    inv_x: float,
    inv_y: float,
    inv_z: float,
    box: FloatArray,
    t_best: float,
) -> float:
    """Slab test; entry parameter in ``[0, t_best)`` or ``t_best`` when the ray misses."""
    t0 = 0.0
    t1 = t_best
    # x slab
    ta = (box[0] - ox) * inv_x
    tb = (box[3] - ox) * inv_x
    if ta > tb:
        ta, tb = tb, ta
    if ta > t0:
        t0 = ta
    if tb < t1:
        t1 = tb
    if t0 > t1:
        return t_best
    # y slab
    ta = (box[1] - oy) * inv_y
    tb = (box[4] - oy) * inv_y
    if ta > tb:
        ta, tb = tb, ta
    if ta > t0:
        t0 = ta
    if tb < t1:
        t1 = tb
    if t0 > t1:
        return t_best
    # z slab
    ta = (box[2] - oz) * inv_z
    tb = (box[5] - oz) * inv_z
    if ta > tb:
        ta, tb = tb, ta
    if ta > t0:
        t0 = ta
    if tb < t1:
        t1 = tb
    if t0 > t1:
        return t_best
    return t0


@njit(cache=True, nogil=True)
def _ray_cylinder(
    ox: float,
    oy: float,
    oz: float,
    dx: float,
    dy: float,
    dz: float,
    cyl: FloatArray,
    t_best: float,
) -> float:
    """Vertical capped cylinder; entry parameter in ``[0, t_best)`` or ``t_best``."""
    px = ox - cyl[0]
    py = oy - cyl[1]
    r = cyl[2]
    a = dx * dx + dy * dy
    c = px * px + py * py - r * r
    if a < _EPS:
        # Vertical ray: inside the disc for every t, or never.
        if c > 0.0:
            return t_best
        t0 = -np.inf
        t1 = np.inf
    else:
        b = px * dx + py * dy
        disc = b * b - a * c
        if disc < 0.0:
            return t_best
        s = np.sqrt(disc)
        t0 = (-b - s) / a
        t1 = (-b + s) / a
    # Intersect with the z range [zmin, zmax].
    if abs(dz) < _EPS:
        if oz < cyl[3] or oz > cyl[4]:
            return t_best
    else:
        za = (cyl[3] - oz) / dz
        zb = (cyl[4] - oz) / dz
        if za > zb:
            za, zb = zb, za
        if za > t0:
            t0 = za
        if zb < t1:
            t1 = zb
    if t0 < 0.0:
        t0 = 0.0
    if t0 > t1 or t0 >= t_best:
        return t_best
    return t0


@njit(cache=True, nogil=True)
def _cast_rays(
    origin: FloatArray,
    directions: FloatArray,
    t_max: float,
    boxes: FloatArray,
    box_dist: FloatArray,
    cylinders: FloatArray,
    cyl_dist: FloatArray,
    ground: bool,
) -> FloatArray:
    """First hit parameter of every ray ``origin + t * directions[i]``, ``t`` in ``[0, t_max]``.

    ``box_dist`` / ``cyl_dist`` hold each primitive's Euclidean distance from ``origin``
    (lower bounds, sorted ascending) so a ray stops testing once a hit is closer than the
    next primitive can be. Misses return ``inf``.
    """
    n = directions.shape[0]
    out = np.full(n, np.inf)
    ox = origin[0]
    oy = origin[1]
    oz = origin[2]
    for i in range(n):
        dx = directions[i, 0]
        dy = directions[i, 1]
        dz = directions[i, 2]
        norm = np.sqrt(dx * dx + dy * dy + dz * dz)
        if norm < _EPS:
            continue
        t_best = t_max * (1.0 + 1e-12) + 1e-12
        if ground and dz < 0.0 and oz >= 0.0:
            tg = -oz / dz
            if tg < t_best:
                t_best = tg
        inv_x = 1.0 / dx if dx != 0.0 else np.inf
        inv_y = 1.0 / dy if dy != 0.0 else np.inf
        inv_z = 1.0 / dz if dz != 0.0 else np.inf
        for k in range(boxes.shape[0]):
            if box_dist[k] >= t_best * norm:
                break
            t_best = _ray_box(ox, oy, oz, inv_x, inv_y, inv_z, boxes[k], t_best)
        for k in range(cylinders.shape[0]):
            if cyl_dist[k] >= t_best * norm:
                break
            t_best = _ray_cylinder(ox, oy, oz, dx, dy, dz, cylinders[k], t_best)
        if t_best <= t_max:
            out[i] = t_best
    return out


@njit(cache=True, nogil=True)
def _primitive_distances(
    point: FloatArray, boxes: FloatArray, cylinders: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Euclidean distance from ``point`` to every box and cylinder (0 when inside)."""
    px = point[0]
    py = point[1]
    pz = point[2]
    db = np.zeros(boxes.shape[0])
    for k in range(boxes.shape[0]):
        ex = max(boxes[k, 0] - px, 0.0, px - boxes[k, 3])
        ey = max(boxes[k, 1] - py, 0.0, py - boxes[k, 4])
        ez = max(boxes[k, 2] - pz, 0.0, pz - boxes[k, 5])
        db[k] = np.sqrt(ex * ex + ey * ey + ez * ez)
    dc = np.zeros(cylinders.shape[0])
    for k in range(cylinders.shape[0]):
        rx = px - cylinders[k, 0]
        ry = py - cylinders[k, 1]
        er = max(np.sqrt(rx * rx + ry * ry) - cylinders[k, 2], 0.0)
        ez = max(cylinders[k, 3] - pz, 0.0, pz - cylinders[k, 4])
        dc[k] = np.sqrt(er * er + ez * ez)
    return db, dc


def _check(name: str, arr: FloatArray, cols: int | None) -> None:
    if arr.dtype != np.float64 or not arr.flags.c_contiguous:
        raise ValueError(f"{name} must be C-contiguous float64, got {arr.dtype}")
    if cols is None:
        if arr.shape != (3,):
            raise ValueError(f"{name} must have shape (3,), got {arr.shape}")
    elif arr.ndim != 2 or arr.shape[1] != cols:
        raise ValueError(f"{name} must have shape (N, {cols}), got {arr.shape}")


def cast_rays(
    origin: FloatArray,
    directions: FloatArray,
    t_max: float,
    boxes: FloatArray,
    box_dist: FloatArray,
    cylinders: FloatArray,
    cyl_dist: FloatArray,
    ground: bool,
) -> FloatArray:
    """Cast rays from one origin against boxes, cylinders and the ground plane.

    Args:
        origin: (3,) float64 ray origin, world frame, metres.
        directions: (N, 3) float64 ray directions (any non-zero length), world frame.
        t_max: Largest ray parameter considered (metres when directions are unit vectors).
        boxes: (B, 6) float64 boxes, sorted by ``box_dist``.
        box_dist: (B,) float64 ascending distance from ``origin`` to each box, metres.
        cylinders: (C, 5) float64 cylinders, sorted by ``cyl_dist``.
        cyl_dist: (C,) float64 ascending distance from ``origin`` to each cylinder, metres.
        ground: Whether the plane ``z = 0`` is solid.

    Returns:
        (N,) float64 hit parameter ``t`` (hit point = origin + t * direction), ``inf`` when
        nothing is hit within ``t_max``.
    """
    _check("origin", origin, None)
    _check("directions", directions, 3)
    _check("boxes", boxes, 6)
    _check("cylinders", cylinders, 5)
    if box_dist.shape != (boxes.shape[0],) or cyl_dist.shape != (cylinders.shape[0],):
        raise ValueError("box_dist/cyl_dist must have one entry per primitive")
    if box_dist.dtype != np.float64 or cyl_dist.dtype != np.float64:
        raise ValueError("box_dist/cyl_dist must be float64")
    return _cast_rays(
        origin, directions, float(t_max), boxes, box_dist, cylinders, cyl_dist, bool(ground)
    )


def primitive_distances(
    point: FloatArray, boxes: FloatArray, cylinders: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Distance from one point to every primitive.

    Args:
        point: (3,) float64 query point, world frame, metres.
        boxes: (B, 6) float64 boxes.
        cylinders: (C, 5) float64 cylinders.

    Returns:
        ``(box_dist (B,), cyl_dist (C,))`` float64 Euclidean distances in metres, 0 inside.
    """
    _check("point", point, None)
    _check("boxes", boxes, 6)
    _check("cylinders", cylinders, 5)
    return _primitive_distances(point, boxes, cylinders)
