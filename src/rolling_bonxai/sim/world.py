"""Deterministic synthetic worlds built from analytic primitives.

A :class:`World` is a ground plane ``z = 0``, axis-aligned boxes (buildings, parked cars,
walls) and vertical cylinders (poles, tree trunks and crowns), all in the world frame in
metres, with ``z`` up. A uniform 2D spatial hash over ``(x, y)`` lets a sensor gather only
the primitives within its range, so ray casting costs the same in a 200 m street as in a
1.2 km city.

Two generators are provided, both pure functions of their seed:

* :func:`street_world`: one straight street canyon along +x, about 200 m long;
* :func:`city_world`: a Manhattan grid of blocks (default 1.4 km × 1.4 km) whose streets
  are centred on multiples of :attr:`World.block_pitch_m`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from rolling_bonxai.sim._kernels import primitive_distances
from rolling_bonxai.types import BoolArray, FloatArray, IntArray

__all__ = ["World", "city_world", "street_world"]

log = logging.getLogger(__name__)

_CAR_SIZE_M = (4.4, 1.8, 1.5)  # length, width, height of a parked car


@dataclass(frozen=True, slots=True, eq=False)
class World:
    """A static scene of primitives plus a 2D spatial hash over them.

    Build it with :meth:`World.build` (or one of the generators); the hash fields are filled
    there.

    Attributes:
        boxes: (B, 6) float64 ``xmin, ymin, zmin, xmax, ymax, zmax``, world frame, metres.
        cylinders: (C, 5) float64 ``cx, cy, radius, zmin, zmax`` (vertical), metres.
        ground: Whether the plane ``z = 0`` is solid (seen from above).
        street_width_m: Width of the streets (kerb to kerb plus sidewalks), metres; 0 if n/a.
        block_pitch_m: Street spacing of a grid city (streets at ``k * pitch``); 0 if n/a.
        bounds_xy: (4,) float64 ``xmin, ymin, xmax, ymax`` of the generated area, metres.
        cell_size_m: Edge of one spatial-hash cell, metres.
    """

    boxes: FloatArray
    cylinders: FloatArray
    ground: bool
    street_width_m: float
    block_pitch_m: float
    bounds_xy: FloatArray
    cell_size_m: float
    _hash_origin: FloatArray = field(repr=False)
    _hash_shape: tuple[int, int] = field(repr=False)
    _box_start: IntArray = field(repr=False)
    _box_items: IntArray = field(repr=False)
    _cyl_start: IntArray = field(repr=False)
    _cyl_items: IntArray = field(repr=False)

    @classmethod
    def build(
        cls,
        boxes: FloatArray,
        cylinders: FloatArray,
        *,
        ground: bool = True,
        street_width_m: float = 0.0,
        block_pitch_m: float = 0.0,
        cell_size_m: float = 16.0,
    ) -> World:
        """Validate primitives and build the spatial hash.

        Args:
            boxes: (B, 6) float64 boxes ``xmin, ymin, zmin, xmax, ymax, zmax``, metres.
            cylinders: (C, 5) float64 cylinders ``cx, cy, radius, zmin, zmax``, metres.
            ground: Whether the plane ``z = 0`` is solid.
            street_width_m: Street width recorded for path generators, metres.
            block_pitch_m: Street spacing of a grid city, metres (0: not a grid).
            cell_size_m: Hash cell edge, metres (> 0).

        Returns:
            The world.

        Raises:
            ValueError: on bad shapes, inverted boxes or non-positive radii.
        """
        boxes = np.ascontiguousarray(boxes, dtype=np.float64).reshape(-1, 6)
        cylinders = np.ascontiguousarray(cylinders, dtype=np.float64).reshape(-1, 5)
        if not (np.all(np.isfinite(boxes)) and np.all(np.isfinite(cylinders))):
            raise ValueError("primitives must be finite")
        if np.any(boxes[:, 3:] < boxes[:, :3]):
            raise ValueError("every box needs max >= min on each axis")
        if np.any(cylinders[:, 2] <= 0.0) or np.any(cylinders[:, 4] < cylinders[:, 3]):
            raise ValueError("every cylinder needs radius > 0 and zmax >= zmin")
        if not cell_size_m > 0.0:
            raise ValueError(f"cell_size_m must be > 0, got {cell_size_m}")
        box_xy = boxes[:, [0, 1, 3, 4]]
        cyl_xy = np.stack(
            [
                cylinders[:, 0] - cylinders[:, 2],
                cylinders[:, 1] - cylinders[:, 2],
                cylinders[:, 0] + cylinders[:, 2],
                cylinders[:, 1] + cylinders[:, 2],
            ],
            axis=1,
        )
        all_xy = np.concatenate([box_xy, cyl_xy, np.zeros((1, 4))])
        lo = np.minimum(all_xy[:, :2].min(axis=0), 0.0)
        hi = np.maximum(all_xy[:, 2:].max(axis=0), 0.0)
        shape = (
            int(np.floor((hi[0] - lo[0]) / cell_size_m)) + 1,
            int(np.floor((hi[1] - lo[1]) / cell_size_m)) + 1,
        )
        box_start, box_items = _build_hash(box_xy, lo, cell_size_m, shape)
        cyl_start, cyl_items = _build_hash(cyl_xy, lo, cell_size_m, shape)
        return cls(
            boxes=boxes,
            cylinders=cylinders,
            ground=bool(ground),
            street_width_m=float(street_width_m),
            block_pitch_m=float(block_pitch_m),
            bounds_xy=np.array([lo[0], lo[1], hi[0], hi[1]]),
            cell_size_m=float(cell_size_m),
            _hash_origin=lo,
            _hash_shape=shape,
            _box_start=box_start,
            _box_items=box_items,
            _cyl_start=cyl_start,
            _cyl_items=cyl_items,
        )

    @property
    def primitive_count(self) -> int:
        """Number of boxes plus cylinders (the ground plane not counted)."""
        return int(self.boxes.shape[0] + self.cylinders.shape[0])

    def nearby(self, center: FloatArray, radius_m: float) -> tuple[FloatArray, FloatArray]:
        """Primitives within ``radius_m`` of a point, sorted by distance, and their distances.

        Uses the spatial hash, then the exact point-to-primitive distance.

        Args:
            center: (3,) float64 query point, world frame, metres.
            radius_m: Search radius, metres.

        Returns:
            ``(boxes, cylinders)``: a (B', 7) float64 array of boxes and a (C', 6) float64
            array of cylinders, each with its distance from ``center`` (metres, 0 inside)
            appended as the last column, in ascending order of that distance.
        """
        center = np.ascontiguousarray(center, dtype=np.float64).reshape(3)
        box_ids = self._query(self._box_start, self._box_items, center, radius_m)
        cyl_ids = self._query(self._cyl_start, self._cyl_items, center, radius_m)
        boxes = np.ascontiguousarray(self.boxes[box_ids])
        cyls = np.ascontiguousarray(self.cylinders[cyl_ids])
        box_dist, cyl_dist = primitive_distances(center, boxes, cyls)
        keep_b = box_dist <= radius_m
        keep_c = cyl_dist <= radius_m
        ob = np.argsort(box_dist[keep_b], kind="stable")
        oc = np.argsort(cyl_dist[keep_c], kind="stable")
        box_out = np.concatenate([boxes[keep_b][ob], box_dist[keep_b][ob, None]], axis=1)
        cyl_out = np.concatenate([cyls[keep_c][oc], cyl_dist[keep_c][oc, None]], axis=1)
        return np.ascontiguousarray(box_out), np.ascontiguousarray(cyl_out)

    def clearance(self, points: FloatArray, max_distance_m: float = 5.0) -> FloatArray:
        """Distance from each point to the nearest box or cylinder (ground ignored).

        Args:
            points: (N, 3) float64 query points, world frame, metres.
            max_distance_m: Distances are exact up to this value and capped at it.

        Returns:
            (N,) float64 distances in metres; 0 for a point inside a primitive.
        """
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.full(pts.shape[0], float(max_distance_m))
        for i in range(pts.shape[0]):
            boxes, cyls = self.nearby(pts[i], max_distance_m)
            if boxes.shape[0]:
                out[i] = min(out[i], boxes[0, 6])
            if cyls.shape[0]:
                out[i] = min(out[i], cyls[0, 5])
        return out

    def is_free(self, points: FloatArray, margin_m: float = 0.0) -> BoolArray:
        """Whether each point is at least ``margin_m`` away from every primitive and above ground.

        Args:
            points: (N, 3) float64 query points, world frame, metres.
            margin_m: Required clearance, metres.

        Returns:
            (N,) bool.
        """
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        dist = self.clearance(pts, max(margin_m, 1e-9) * 2.0)
        above = pts[:, 2] >= margin_m if self.ground else np.ones(pts.shape[0], dtype=bool)
        return (dist >= margin_m) & (dist > 0.0) & above

    def _query(
        self, start: IntArray, items: IntArray, center: FloatArray, radius_m: float
    ) -> IntArray:
        nx, ny = self._hash_shape
        lo = self._hash_origin
        h = self.cell_size_m
        ix0 = max(int(np.floor((center[0] - radius_m - lo[0]) / h)), 0)
        iy0 = max(int(np.floor((center[1] - radius_m - lo[1]) / h)), 0)
        ix1 = min(int(np.floor((center[0] + radius_m - lo[0]) / h)), nx - 1)
        iy1 = min(int(np.floor((center[1] + radius_m - lo[1]) / h)), ny - 1)
        if ix0 > ix1 or iy0 > iy1:
            return np.zeros(0, dtype=np.int64)
        parts = []
        for ix in range(ix0, ix1 + 1):
            a = start[ix * ny + iy0]
            b = start[ix * ny + iy1 + 1]
            parts.append(items[a:b])
        return np.unique(np.concatenate(parts))


def _build_hash(
    rects: FloatArray, lo: FloatArray, cell: float, shape: tuple[int, int]
) -> tuple[IntArray, IntArray]:
    """CSR spatial hash: ``items[start[c]:start[c+1]]`` are the rects touching cell ``c``.

    Cell ``c = ix * ny + iy``; ``rects`` is (K, 4) ``xmin, ymin, xmax, ymax``.
    """
    nx, ny = shape
    if rects.shape[0] == 0:
        return np.zeros(nx * ny + 1, dtype=np.int64), np.zeros(0, dtype=np.int64)
    i0 = np.clip(np.floor((rects[:, :2] - lo) / cell).astype(np.int64), 0, [nx - 1, ny - 1])
    i1 = np.clip(np.floor((rects[:, 2:] - lo) / cell).astype(np.int64), 0, [nx - 1, ny - 1])
    ids_list: list[IntArray] = []
    cells_list: list[IntArray] = []
    for k in range(rects.shape[0]):
        gx, gy = np.meshgrid(
            np.arange(i0[k, 0], i1[k, 0] + 1), np.arange(i0[k, 1], i1[k, 1] + 1), indexing="ij"
        )
        c = (gx * ny + gy).ravel()
        cells_list.append(c)
        ids_list.append(np.full(c.shape[0], k, dtype=np.int64))
    cells = np.concatenate(cells_list)
    ids = np.concatenate(ids_list)
    order = np.argsort(cells, kind="stable")
    counts = np.bincount(cells, minlength=nx * ny)
    start = np.zeros(nx * ny + 1, dtype=np.int64)
    np.cumsum(counts, out=start[1:])
    return start, ids[order]


def _box(x0: float, y0: float, z0: float, x1: float, y1: float, z1: float) -> list[float]:
    return [min(x0, x1), min(y0, y1), z0, max(x0, x1), max(y0, y1), z1]


def _tree(x: float, y: float, rng: np.random.Generator) -> list[list[float]]:
    """A trunk and a crown as two stacked cylinders."""
    trunk_h = float(rng.uniform(2.5, 3.5))
    crown_r = float(rng.uniform(1.0, 1.6))
    return [
        [x, y, 0.2, 0.0, trunk_h],
        [x, y, crown_r, trunk_h, trunk_h + float(rng.uniform(2.0, 4.0))],
    ]


def street_world(seed: int = 0, length_m: float = 200.0) -> World:
    """A straight street canyon along +x with buildings both sides, parked cars and poles.

    Layout (metres, world frame): the road runs along the x axis from 0 to ``length_m``,
    centred on ``y = 0``, carriageway ``|y| < 6``, sidewalks ``6 <= |y| < 9``, building
    fronts at ``|y| = 9`` (10 to 20 m deep, 6 to 30 m tall, small gaps between them). Cars
    (4.4 × 1.8 × 1.5 m) are parked at ``|y| ≈ 5``; poles (r 0.12 m, 6 m tall) and trees
    stand on the sidewalks at ``|y| ≈ 7.5``; walls close both ends at ``x = -5`` and
    ``x = length_m + 5``. The lane ``|y| <= 3`` is kept free for a sensor path.

    Args:
        seed: Seed of the generator; the same seed gives the same world.
        length_m: Street length, metres (>= 40).

    Returns:
        The world (``street_width_m = 18``, ``block_pitch_m = 0``).
    """
    if length_m < 40.0:
        raise ValueError(f"length_m must be >= 40, got {length_m}")
    rng = np.random.default_rng(seed)
    boxes: list[list[float]] = []
    cyls: list[list[float]] = []
    front = 9.0
    for side in (-1.0, 1.0):
        x = -5.0
        while x < length_m + 5.0:
            w = float(rng.uniform(8.0, 25.0))
            x1 = min(x + w, length_m + 5.0)
            depth = float(rng.uniform(10.0, 20.0))
            h = float(rng.uniform(6.0, 30.0))
            boxes.append(_box(x, side * front, 0.0, x1, side * (front + depth), h))
            x = x1 + float(rng.choice([0.0, 0.0, 1.5, 3.0]))
        x = float(rng.uniform(2.0, 8.0))
        while x < length_m - 5.0:
            y_car = side * float(rng.uniform(4.6, 5.2))
            lc, wc, hc = _CAR_SIZE_M
            boxes.append(_box(x, y_car - wc / 2, 0.0, x + lc, y_car + wc / 2, hc))
            x += lc + float(rng.uniform(1.0, 12.0))
        for x_pole in np.arange(5.0, length_m, 20.0):
            xp = float(x_pole + rng.uniform(-1.0, 1.0))
            if rng.uniform() < 0.3:
                cyls.extend(_tree(xp, side * 7.5, rng))
            else:
                cyls.append([xp, side * 7.5, 0.12, 0.0, 6.0])
    boxes.append(_box(-6.0, -front, 0.0, -5.0, front, 12.0))
    boxes.append(_box(length_m + 5.0, -front, 0.0, length_m + 6.0, front, 12.0))
    return World.build(
        np.array(boxes), np.array(cyls).reshape(-1, 5), street_width_m=18.0, cell_size_m=16.0
    )


def city_world(
    extent_m: float = 1400.0,
    seed: int = 0,
    block_pitch_m: float = 100.0,
    street_width_m: float = 20.0,
) -> World:
    """A Manhattan grid of city blocks, centred on the origin.

    Streets run along x and along y, centred on ``k * block_pitch_m`` for every integer
    ``k`` inside ``[-extent_m / 2, extent_m / 2]``. Each street has a carriageway of
    ``street_width_m - 6`` m and 3 m sidewalks. Between them, every block is split into a
    2×2 to 4×4 grid of lots holding one building each (6 to 60 m tall; about 10 % are open
    lots with trees). Cars are parked along both kerbs, away from intersections; poles and
    trees stand on the sidewalks. The central lane of each street, ``|offset| <= 3`` m, and
    every intersection are kept free, so paths along street centrelines are collision free.

    Args:
        extent_m: Edge of the square area, metres (>= 2 * block_pitch_m).
        seed: Seed of the generator; the same seed gives the same world.
        block_pitch_m: Distance between parallel street centrelines, metres.
        street_width_m: Street width including sidewalks, metres (12 to pitch/2).

    Returns:
        The world, with ``block_pitch_m`` and ``street_width_m`` recorded for
        :func:`rolling_bonxai.sim.city_path`.
    """
    if not 12.0 <= street_width_m <= block_pitch_m / 2.0:
        raise ValueError(f"street_width_m must be in [12, pitch/2], got {street_width_m}")
    if extent_m < 2.0 * block_pitch_m:
        raise ValueError(f"extent_m must be >= 2 * block_pitch_m, got {extent_m}")
    rng = np.random.default_rng(seed)
    half = extent_m / 2.0
    k_max = int(np.floor(half / block_pitch_m))
    ks = np.arange(-k_max, k_max + 1)
    hw = street_width_m / 2.0
    kerb = hw - 3.0
    boxes: list[list[float]] = []
    cyls: list[list[float]] = []
    lc, wc, hc = _CAR_SIZE_M
    # Blocks between consecutive streets.
    for bx in ks[:-1]:
        for by in ks[:-1]:
            x0 = bx * block_pitch_m + hw
            y0 = by * block_pitch_m + hw
            x1 = (bx + 1) * block_pitch_m - hw
            y1 = (by + 1) * block_pitch_m - hw
            nx = int(rng.integers(2, 5))
            ny = int(rng.integers(2, 5))
            xs = np.linspace(x0, x1, nx + 1)
            ys = np.linspace(y0, y1, ny + 1)
            for i in range(nx):
                for j in range(ny):
                    gap = float(rng.uniform(0.5, 2.5))
                    if rng.uniform() < 0.1:
                        cx = float(0.5 * (xs[i] + xs[i + 1]))
                        cy = float(0.5 * (ys[j] + ys[j + 1]))
                        cyls.extend(_tree(cx, cy, rng))
                        continue
                    h = float(rng.uniform(6.0, 60.0))
                    boxes.append(
                        _box(xs[i] + gap, ys[j] + gap, 0.0, xs[i + 1] - gap, ys[j + 1] - gap, h)
                    )
    # Street furniture: along every street segment between two intersections.
    for k in ks:
        for s in ks[:-1]:
            a = s * block_pitch_m + hw + 2.0
            b = (s + 1) * block_pitch_m - hw - 2.0
            c = k * block_pitch_m
            for side in (-1.0, 1.0):
                # cars along the kerb
                t = a + float(rng.uniform(0.0, 6.0))
                while t + lc < b:
                    off = c + side * (kerb - wc / 2.0 - float(rng.uniform(0.1, 0.4)))
                    boxes.append(_box(t, off - wc / 2, 0.0, t + lc, off + wc / 2, hc))
                    boxes.append(_box(off - wc / 2, t, 0.0, off + wc / 2, t + lc, hc))
                    t += lc + float(rng.uniform(1.5, 20.0))
                # poles and trees on the sidewalk
                for t_pole in np.arange(a + 3.0, b, 25.0):
                    tp = float(t_pole + rng.uniform(-2.0, 2.0))
                    off = c + side * (hw - 1.5)
                    if rng.uniform() < 0.3:
                        cyls.extend(_tree(tp, off, rng))
                        cyls.extend(_tree(off, tp, rng))
                    else:
                        cyls.append([tp, off, 0.12, 0.0, 7.0])
                        cyls.append([off, tp, 0.12, 0.0, 7.0])
    world = World.build(
        np.array(boxes),
        np.array(cyls).reshape(-1, 5),
        street_width_m=street_width_m,
        block_pitch_m=block_pitch_m,
        cell_size_m=16.0,
    )
    log.debug("city_world: %d boxes, %d cylinders", world.boxes.shape[0], world.cylinders.shape[0])
    return world
