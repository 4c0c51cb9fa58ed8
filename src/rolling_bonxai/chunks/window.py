"""A window that is the same cube around every centre: what enters and leaves, in arrays.

The neighbourhood policy wants every chunk within Chebyshev distance ``radius`` of the
reference chunk, in an order that depends on the offset alone. When the reference moves,
the chunks to bring in and to take out therefore follow from the offsets and the keys in
memory, with no set of every wanted key (35,937 of them at radius 16): the map asks
:func:`cube_window_change`, and keeps :class:`CubeWanted` as its set of wanted chunks.

Pure: keys in, keys out. The answers are exactly those of the set operations they
replace (``tests/chunks/test_window.py`` checks them against those).
"""

from __future__ import annotations

import itertools
import operator
from collections.abc import Container, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai.types import ChunkKey

__all__ = ["CubeWanted", "cube_window_change"]


@dataclass(slots=True)
class CubeWanted:
    """The chunks within Chebyshev distance ``radius`` of ``centre``, and ``extra`` ones.

    What a set of those keys would answer, without holding them: ``in``, ``len`` and
    ``update`` (more keys wanted until the next window).

    Attributes:
        centre: The reference chunk key.
        radius: Chebyshev radius in chunks, >= 0.
        extra: Keys wanted wherever they are (chunks made resident on request); owned.
    """

    centre: ChunkKey
    radius: int
    extra: set[ChunkKey] = field(default_factory=set)

    def __contains__(self, key: object) -> bool:
        if not isinstance(key, tuple) or len(key) != 3:
            return False
        return self._in_cube(key) or key in self.extra

    def __len__(self) -> int:
        outside = sum(1 for key in self.extra if not self._in_cube(key))
        return (2 * self.radius + 1) ** 3 + outside

    def update(self, keys: Iterable[ChunkKey]) -> None:
        """Want ``keys`` too."""
        self.extra.update(keys)

    def _in_cube(self, key: tuple[object, ...]) -> bool:
        try:  # ints and numpy integers, as a set of int tuples would match them
            x, y, z = (operator.index(v) for v in key)  # type: ignore[arg-type]
        except TypeError:
            return False
        cx, cy, cz = self.centre
        return max(abs(x - cx), abs(y - cy), abs(z - cz)) <= self.radius


def cube_window_change(
    active: Sequence[ChunkKey],
    centre: ChunkKey,
    radius: int,
    offsets: NDArray[np.int64],
    priorities: Sequence[float],
    keep: Container[ChunkKey],
    skip: Container[ChunkKey],
) -> tuple[list[ChunkKey], list[tuple[ChunkKey, float]]]:
    """The keys that leave and enter the cube window around ``centre``.

    Args:
        active: The keys in memory, in the order they came.
        centre: The new reference chunk key.
        radius: Chebyshev radius of the window, chunks.
        offsets: (K, 3) int64, every offset within ``radius`` once, in the order the window
            wants them (most urgent first); ``priorities`` are their K priorities.
        keep: Keys that stay in memory outside the window too (made resident on request).
        skip: Keys on their way in already (loads in flight).

    Returns:
        (leaving, entering): the ``active`` keys outside the window and not in ``keep``, in
        ``active``'s order; then ``(key, priority)`` for the window's keys neither in
        ``active`` nor in ``skip``, in the window's order.
    """
    side = 2 * radius + 1
    centre_xyz = np.asarray(centre, dtype=np.int64)
    keys = np.fromiter(
        itertools.chain.from_iterable(active), dtype=np.int64, count=3 * len(active)
    ).reshape(-1, 3)
    relative = keys - centre_xyz
    inside = np.abs(relative).max(axis=1, initial=0) <= radius
    leaving = [active[i] for i in np.flatnonzero(~inside).tolist() if active[i] not in keep]
    present = np.zeros(side**3, dtype=bool)
    present[_cube_index(relative[inside], radius)] = True
    absent = np.flatnonzero(~present[_cube_index(offsets, radius)])
    window = offsets[absent] + centre_xyz
    columns = (window[:, 0].tolist(), window[:, 1].tolist(), window[:, 2].tolist())
    entering = [
        (key, priorities[i])
        for i, key in zip(absent.tolist(), zip(*columns, strict=True), strict=True)
        if key not in skip
    ]
    return leaving, entering


def _cube_index(relative: NDArray[np.int64], radius: int) -> NDArray[np.int64]:
    """Flat index in a (2r+1)^3 cube of (N, 3) offsets within ``radius``."""
    side = 2 * radius + 1
    shifted = relative + radius
    return (shifted[:, 0] * side + shifted[:, 1]) * side + shifted[:, 2]
