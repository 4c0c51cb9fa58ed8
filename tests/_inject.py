"""Inject an exception at one chosen bytecode of chosen functions (interrupt simulation).

Python delivers a ``KeyboardInterrupt`` between two bytecodes of the main thread; running
a function once per bytecode index with :func:`raise_at_step` and checking the state after
each failure proves, deterministically, that no interrupt point can break an invariant.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from types import CodeType, FrameType
from typing import Any

import numpy as np

from rolling_bonxai.grid import _kernels as k
from rolling_bonxai.grid.voxel_grid import VoxelGrid


class Injected(Exception):  # noqa: N818 - it names what happened, like KeyboardInterrupt
    """The exception the injector raises (stands in for a KeyboardInterrupt)."""


@dataclass
class Steps:
    """How many bytecodes of the traced functions ran, and whether the injection fired."""

    executed: int = 0
    fired: bool = False
    positions: list[tuple[CodeType, int]] = field(default_factory=list)  # (code, offset)


@contextmanager
def raise_at_step(functions: list[Callable[..., Any]], step: int) -> Iterator[Steps]:
    """Raise :class:`Injected` before the ``step``-th bytecode run in ``functions`` (from 0).

    Bytecodes are counted over every call of the given functions (not their callees)
    while the block runs. ``step < 0`` never fires: a dry run that counts the steps.
    """
    codes: set[CodeType] = {f.__code__ for f in functions}
    steps = Steps()

    def local(frame: FrameType, event: str, arg: object) -> Any:
        del arg
        if event == "opcode":
            if steps.executed == step and not steps.fired:
                steps.fired = True
                raise Injected(f"injected at bytecode {step}")
            steps.executed += 1
            if step < 0:
                steps.positions.append((frame.f_code, frame.f_lasti))
        return local

    def on_call(frame: FrameType, event: str, arg: object) -> Any:
        del event, arg
        if frame.f_code in codes:
            frame.f_trace_opcodes = True
            frame.f_trace_lines = False
            return local
        return None

    previous = sys.gettrace()
    sys.settrace(on_call)
    try:
        yield steps
    finally:
        sys.settrace(previous)


def count_steps(functions: list[Callable[..., Any]], run: Callable[[], object]) -> int:
    """Bytecodes ``run()`` executes in ``functions`` (a dry run of :func:`raise_at_step`)."""
    with raise_at_step(functions, -1) as steps:
        run()
    return steps.executed


def first_steps(functions: list[Callable[..., Any]], run: Callable[[], object]) -> list[int]:
    """For each bytecode of ``functions`` that ``run()`` executes, the step it first runs at.

    Injecting at these steps reaches every instruction the run executes at least once
    (a loop's later rounds repeat the same instructions).
    """
    with raise_at_step(functions, -1) as steps:
        run()
    first: dict[tuple[CodeType, int], int] = {}
    for index, position in enumerate(steps.positions):
        first.setdefault(position, index)
    return sorted(first.values())


def assert_sound(grid: VoxelGrid) -> None:
    """Array sizes agree, the hash table indexes exactly the used blocks, counts match.

    The free rows are exactly those on the free-row stack (none is, in append mode), and
    every row a new block may take is all zeros.
    """
    arrays = grid._arrays
    capacities = {a.shape[0] for a in arrays[1:]}
    assert capacities == {arrays.capacity}, f"per-block arrays differ in size: {capacities}"
    rows = grid.row_count
    assert rows <= arrays.capacity and 2 * rows <= arrays.table.shape[0]
    coords = arrays.block_coords
    free = {i for i in range(rows) if coords[i, 0] == k.FREE_ROW}
    stacked: list[int] = []
    row = int(grid._meta[k.META_FIRST_FREE])
    while row >= 0 and len(stacked) <= rows:
        stacked.append(row)
        row = int(coords[row, 1])
    on_stack = set() if grid.appends_rows else free
    assert sorted(stacked) == sorted(on_stack), "the free-row stack misses or repeats rows"
    assert grid.block_count == rows - len(free)
    table = arrays.table
    used = table[table[:, 3] != k.EMPTY_SLOT]
    assert sorted(map(tuple, used.tolist())) == sorted(
        (*map(int, coords[i]), i) for i in range(rows) if i not in free
    )
    assert not arrays.mask[sorted(free)].any(), "a free row has cells"
    bits = int(np.unpackbits(arrays.mask[:rows].view(np.uint8)).sum())
    assert bits == grid.cell_count
    # New blocks take these rows as they are: free ones first (unless appending), then the
    # rows past the last in use.
    takeable = ([] if grid.appends_rows else sorted(free)) + list(range(rows, arrays.capacity))
    for name in ("logodds", "mask", "touched", "touched_scan"):
        assert not getattr(arrays, name)[takeable].any(), f"a row a new block may take has {name}"
