"""A slow, obviously-correct pure-Python model of the update rule (SPEC A2-A5, C §2.5-2.6)."""

from __future__ import annotations

import math
from collections.abc import Iterable

Voxel = tuple[int, int, int]


def ray(a: Voxel, b: Voxel) -> list[Voxel]:
    """The original's integer walk: a included, b excluded."""
    if a == b:
        return []
    delta = [b[i] - a[i] for i in range(3)]
    step = [1 if d >= 0 else -1 for d in delta]
    delta = [abs(d) for d in delta]
    longest = max(delta)
    coord = list(a)
    error = [0, 0, 0]
    out: list[Voxel] = [a]
    for _ in range(longest - 1):
        for axis in range(3):
            error[axis] += delta[axis]
            if 2 * error[axis] >= longest:
                coord[axis] += step[axis]
                error[axis] -= longest
        out.append((coord[0], coord[1], coord[2]))
    return out


def voxel(p: Iterable[float], inv_resolution: float) -> Voxel:
    x, y, z = (math.floor(c * inv_resolution) for c in p)
    return (x, y, z)


def insert(
    cells: dict[Voxel, int],
    points: list[tuple[float, float, float]],
    origin: tuple[float, float, float],
    max_range: float,
    resolution: float,
    hit: int,
    miss: int,
    clamp_min: int,
    clamp_max: int,
) -> None:
    """Apply one scan to ``cells`` (voxel -> log-odds) in place."""
    inv = 1.0 / resolution
    hits: list[Voxel] = []
    misses: list[Voxel] = []
    for p in points:
        if not all(math.isfinite(c) for c in p):
            continue
        d = [p[i] - origin[i] for i in range(3)]
        n2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        if n2 >= max_range * max_range:
            norm = math.sqrt(n2)
            end = [origin[i] + (d[i] / norm) * max_range for i in range(3)]
            misses.append(voxel(end, inv))
        else:
            hits.append(voxel(p, inv))
    touched: set[Voxel] = set()
    for v in hits:
        if v not in touched:
            touched.add(v)
            cells[v] = min(cells.get(v, 0) + hit, clamp_max)
    for v in misses:
        if v not in touched:
            touched.add(v)
            cells[v] = max(cells.get(v, 0) + miss, clamp_min)
    o = voxel(origin, inv)
    for v in hits + misses:
        for r in ray(o, v):
            if r not in touched:
                touched.add(r)
                cells[r] = max(cells.get(r, 0) + miss, clamp_min)
