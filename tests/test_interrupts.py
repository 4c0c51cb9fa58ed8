"""Interrupts never corrupt (issue 7 item 3): deferred Ctrl-C, and an exception injected at
every bytecode of an eviction and of a load merge loses nothing."""

from __future__ import annotations

import contextlib
import os
import signal
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from rolling_bonxai._interrupts import deferred_sigint
from rolling_bonxai.rolling_map import RollingOccupancyMap
from rolling_bonxai.storage.filesystem import FileChunkStore
from tests._inject import Injected, assert_sound, count_steps, first_steps, raise_at_step
from tests.conftest import mounted_tmpfs, ring_scan, rolling_params

Cells = dict[tuple[int, int, int], dict[tuple[int, int, int], int]]


def test_sigint_is_held_back_to_the_end_of_the_section(default_sigint: None) -> None:
    steps = []
    with pytest.raises(KeyboardInterrupt), deferred_sigint():
        os.kill(os.getpid(), signal.SIGINT)
        steps.append("after the signal")  # the section runs to its end ...
        with deferred_sigint():  # ... nested sections included
            steps.append("nested")
    assert steps == ["after the signal", "nested"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    with deferred_sigint():  # no signal, no exception
        steps.append("quiet")


def test_sigint_in_a_nested_section_waits_for_the_outer_one(default_sigint: None) -> None:
    steps = []
    with pytest.raises(KeyboardInterrupt), deferred_sigint():
        with deferred_sigint():
            os.kill(os.getpid(), signal.SIGINT)
        steps.append("after the nested section")  # not raised at the inner one's end
    assert steps == ["after the nested section"]
    with pytest.raises(ValueError), deferred_sigint():  # a section that fails ...
        raise ValueError("body failed")
    with pytest.raises(KeyboardInterrupt), deferred_sigint():  # ... leaves the next one whole
        os.kill(os.getpid(), signal.SIGINT)
        steps.append("held again")
    assert steps[-1] == "held again"


def test_sigint_left_alone_under_a_custom_handler() -> None:
    seen: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: seen.append(signum))
    try:
        with deferred_sigint():
            assert signal.getsignal(signal.SIGINT) is not signal.default_int_handler
            os.kill(os.getpid(), signal.SIGINT)
        assert seen == [signal.SIGINT]  # the application's handler ran, nothing raised
    finally:
        signal.signal(signal.SIGINT, previous)


def test_ctrl_c_during_an_insert_lands_after_it(
    default_sigint: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A Ctrl-C inside the update (here: while cells are integrated) waits for its end."""
    with RollingOccupancyMap(rolling_params(tmp_path / "map")) as rm:
        integrate = rm._integrate
        calls = []

        def interrupted_integrate(*args: object) -> object:
            os.kill(os.getpid(), signal.SIGINT)
            calls.append(1)
            return integrate(*args)  # type: ignore[arg-type]

        monkeypatch.setattr(rm, "_integrate", interrupted_integrate)
        origin = np.array([0.0, 0.05, 0.05])
        with pytest.raises(KeyboardInterrupt):
            rm.insert_point_cloud(ring_scan(origin, 1.2), origin)
        monkeypatch.undo()
        assert calls == [1]
        assert rm.occupied_voxels().shape[0] > 100  # the whole scan went in
        assert_sound(rm._map.grid)
        keys = rm.dirty_chunks()
    assert FileChunkStore(tmp_path / "map").keys() >= set(keys)


# ---------------------------------------------------------------- every bytecode


@pytest.fixture
def fast_dir(tmp_path: Path) -> Iterator[Path]:
    """A tmpfs (fsync costs nothing there) when we may mount one, else ``tmp_path``."""
    if os.geteuid() != 0:
        yield tmp_path
        return
    with mounted_tmpfs(tmp_path, "256m", "fast") as mnt:
        yield mnt


def store_files(root: Path) -> dict[tuple[int, int, int], bytes]:
    """Every chunk file's bytes (cells are written in a canonical order: bit-identical)."""
    store = FileChunkStore(root)
    return {key: store.read(key, 0) for key in sorted(store.keys())}


HERE, AWAY = np.array([0.0, 0.05, 0.05]), np.array([3.3, 0.05, 0.05])


def _scan(rm: RollingOccupancyMap, origin: np.ndarray, seed: int) -> None:
    rm.insert_point_cloud(ring_scan(origin, 1.2, n=200, seed=seed), origin)


def _evict_prefix(rm: RollingOccupancyMap) -> None:
    """Map a room, move two chunks away: 18 chunks (dirty and clean) wait to be taken out."""
    for seed in range(2):
        _scan(rm, HERE, seed)
    _scan(rm, AWAY, 5)
    assert rm.stats().evicting_chunks >= 9


def _evict_target(rm: RollingOccupancyMap) -> None:
    _scan(rm, AWAY, 8)  # integrates, then takes 3 chunks out (one of them clean)


def _load_prefix(rm: RollingOccupancyMap) -> None:
    """Map a room, go away until it is on disk, come back: finished loads wait to merge."""
    _evict_prefix(rm)
    assert rm.flush(timeout_s=60)  # takes every deactivated chunk out and saves it
    assert rm._io is not None
    _scan(rm, HERE, 7)
    assert rm._io.wait_for_loads(timeout_s=60) and len(rm._pending) >= 3


def _load_target(rm: RollingOccupancyMap) -> None:
    rm.wait_for_loads(timeout_s=60)  # merges every finished load


SCENARIOS = {
    "_drain_evictions": (_evict_prefix, _evict_target),
    "_merge_finished_loads": (_load_prefix, _load_target),
}
# The functions each target's exceptions are raised in: the target and its steps.
STEPPED = {
    "_drain_evictions": ["_drain_evictions", "_evict_oldest"],
    "_merge_finished_loads": ["_merge_finished_loads"],
}


def _stepped(target: str) -> list[Callable[..., object]]:
    return [getattr(RollingOccupancyMap, name) for name in STEPPED[target]]


def _map(root: Path, target: str) -> RollingOccupancyMap:
    """The map of a scenario; for evictions one whose scans take their whole share.

    Deterministic mode has no eviction time budget, so every run executes the same
    bytecodes of ``_drain_evictions`` (a live map may take fewer chunks when a scan runs
    long, and the step counted in one run would not exist in the next). The load scenario
    needs a live map (its loads must wait, unmerged) and merges them without a budget.
    The idle-maintenance thread is off: it would take that waiting work between the steps.
    """
    params = rolling_params(root, overrides={"rolling.asyncio.idle_maintenance": False})
    return RollingOccupancyMap(params, deterministic=target == "_drain_evictions")


def _run(root: Path, target: str, step: int) -> bool:
    """Prefix; the target step with an exception at its ``step``-th bytecode; redo; close.

    The target is idempotent once it succeeded (a second eviction scan or merge), so the
    store must equal a clean run's. Returns whether the injection fired.
    """
    prefix, action = SCENARIOS[target]
    with _map(root, target) as rm:
        prefix(rm)
        if step < 0:
            action(rm)
        else:
            with raise_at_step(_stepped(target), step) as steps, contextlib.suppress(Injected):
                action(rm)
            grid = rm._map.grid
            assert_sound(grid)
            assert not set(rm._active) & set(rm._evicting)
            voxels, _ = grid.cells()
            chunks = rm.coordinate_system.chunk_from_voxel(voxels).reshape(-1, 3)
            in_grid = {(int(c[0]), int(c[1]), int(c[2])) for c in np.unique(chunks, axis=0)}
            tracked = set(rm._active) | set(rm._evicting)
            assert in_grid <= tracked, f"cells of untracked chunks: {in_grid - tracked}"
        if target == "_drain_evictions":
            _scan(rm, AWAY, 9)  # also takes the next chunks out
        else:
            action(rm)  # merges what is left
            _scan(rm, HERE, 9)
    return step >= 0 and steps.fired


def _check_every_step(root: Path, target: str, *, every_round: bool) -> None:
    prefix, action = SCENARIOS[target]
    with _map(root / "count", target) as rm:
        prefix(rm)
        if every_round:
            steps = list(range(count_steps(_stepped(target), lambda: action(rm))))
        else:
            steps = first_steps(_stepped(target), lambda: action(rm))
    _run(root / "reference", target, -1)
    reference = store_files(root / "reference")
    assert len(steps) > 30 and len(reference) >= 9
    for step in steps:
        run_root = root / f"run{step}"
        assert _run(run_root, target, step)
        assert store_files(run_root) == reference, f"exception at bytecode {step} of {target}"


@pytest.mark.parametrize("target", sorted(SCENARIOS))
def test_exception_at_every_bytecode_loses_nothing(fast_dir: Path, target: str) -> None:
    """An exception at each instruction of an eviction / a load merge (each one the first
    time it runs): once the step is redone and the map closed, every chunk file is
    bit-identical to a clean run's, and the grid and chunk bookkeeping stay consistent."""
    _check_every_step(fast_dir, target, every_round=False)


@pytest.mark.slow
@pytest.mark.parametrize("target", sorted(SCENARIOS))
def test_exception_at_every_executed_bytecode_loses_nothing(fast_dir: Path, target: str) -> None:
    """The same at every bytecode executed, in every round of the loops."""
    _check_every_step(fast_dir, target, every_round=True)
