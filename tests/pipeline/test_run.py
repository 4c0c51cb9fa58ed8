"""The mapping loop: deterministic offline runs, bad clouds, stop requests."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from rolling_bonxai.pipeline import BadItem, Frame, ServerCore
from rolling_bonxai.pipeline.run import BadCloudError, run_mapping
from rolling_bonxai.rolling_map import RollingOccupancyMap
from rolling_bonxai.storage.filesystem import FileChunkStore
from tests.conftest import rolling_params
from tests.pipeline.scenes import LoopSource, sensor_points

SLOW_READ_S = 0.15


def chunk_bytes(root: Path) -> dict[str, bytes]:
    """Every chunk file of a store by name (the .timestamp files carry wall clocks)."""
    return {p.name: p.read_bytes() for p in sorted(root.glob("*/*.chunk"))}


@pytest.fixture
def slow_reads(monkeypatch: pytest.MonkeyPatch) -> None:
    """A slow disk: every chunk read takes SLOW_READ_S longer (the real read still runs)."""
    real_read = FileChunkStore.read

    def read(self: FileChunkStore, key: tuple[int, int, int], now_ns: int) -> bytes:
        time.sleep(SLOW_READ_S)
        return real_read(self, key, now_ns)

    monkeypatch.setattr(FileChunkStore, "read", read)


def replay(root: Path, *, deterministic: bool) -> tuple[dict[str, bytes], int, int]:
    params = rolling_params(root, radius=1, chunk_size=1.6)
    summary, _ = run_mapping(LoopSource(), ServerCore(params, deterministic=deterministic))
    return chunk_bytes(root), summary.chunks_loaded, summary.dropped_points


def test_two_offline_replays_give_identical_stores_whatever_the_disk_speed(
    tmp_path: Path, slow_reads: None
) -> None:
    slow, loaded, _ = replay(tmp_path / "slow", deterministic=True)
    assert loaded > 0, "the loop must reload chunks it evicted"
    fast_root = tmp_path / "fast"
    params = rolling_params(fast_root, radius=1, chunk_size=1.6)
    with ServerCore(params, deterministic=True) as core:
        for frame in LoopSource():
            core.on_frame(frame)
    assert chunk_bytes(fast_root) == slow
    assert len(slow) > 10


def test_without_waiting_a_slow_disk_changes_the_map(tmp_path: Path, slow_reads: None) -> None:
    """The check above would fail without deterministic waits: live mode drops endpoints."""
    waited, _, dropped_waiting = replay(tmp_path / "a", deterministic=True)
    live, _, dropped_live = replay(tmp_path / "b", deterministic=False)
    assert dropped_live > dropped_waiting
    assert live != waited


def test_a_replay_equals_direct_api_calls_on_the_same_points(tmp_path: Path) -> None:
    replayed, _, _ = replay(tmp_path / "replay", deterministic=True)
    params = rolling_params(tmp_path / "api", radius=1, chunk_size=1.6)
    with RollingOccupancyMap(params, deterministic=True) as rm:
        for frame in LoopSource():
            pose = frame.map_from_cloud
            assert pose is not None
            rm.insert_point_cloud(frame.points @ pose[:3, :3].T + pose[:3, 3], pose[:3, 3])
    assert chunk_bytes(tmp_path / "api") == replayed


class _WithBadCloud:
    offline = True
    total_frames = 3

    def describe(self) -> str:
        return "two clouds around a bad one"

    def __iter__(self):  # type: ignore[no-untyped-def]
        pose = np.eye(4)
        yield Frame(sensor_points(pose, 0), "sensor", 0, pose, index=0)
        yield BadItem(1, 100, "truncated record")
        yield Frame(sensor_points(pose, 2), "sensor", 200, pose, index=2)


def test_a_bad_cloud_stops_the_run_with_a_clear_error_and_saves_what_was_mapped(
    tmp_path: Path,
) -> None:
    root = tmp_path / "store"
    with pytest.raises(BadCloudError, match=r"cloud 1 .*truncated record.*--skip-bad"):
        run_mapping(_WithBadCloud(), ServerCore(rolling_params(root)))
    assert chunk_bytes(root), "the clouds before the bad one are saved"


def test_skip_bad_counts_the_bad_cloud_and_goes_on(tmp_path: Path) -> None:
    notes: list[str] = []
    summary, _ = run_mapping(
        _WithBadCloud(),
        ServerCore(rolling_params(tmp_path / "s")),
        skip_bad=True,
        notify=notes.append,
    )
    assert (summary.scans, summary.clouds, summary.bad_clouds) == (2, 3, 1)
    assert any("truncated record" in n for n in notes)


def test_a_stop_request_ends_between_clouds_and_saves(tmp_path: Path) -> None:
    root = tmp_path / "s"
    calls = {"n": 0}

    def stop_after_five() -> bool:
        calls["n"] += 1
        return calls["n"] > 5

    summary, _ = run_mapping(
        LoopSource(), ServerCore(rolling_params(root)), should_stop=stop_after_five
    )
    assert summary.interrupted
    assert summary.scans == 5
    assert chunk_bytes(root)


def test_a_height_band_that_drops_most_of_the_first_cloud_is_warned_of(tmp_path: Path) -> None:
    """A band meant for another frame leaves the map empty; a count in the summary is easy
    to miss, so the run says so after the first cloud. The default band says nothing."""
    far_band: dict[str, object] = {
        "occupancy.occupancy_min_z": 100.0,
        "occupancy.occupancy_max_z": 101.0,
    }
    no_band: dict[str, object] = {}
    for overrides, warned in ((far_band, True), (no_band, False)):
        notes: list[str] = []
        params = rolling_params(tmp_path / f"s{warned}", overrides=overrides)
        summary, _ = run_mapping(LoopSource(), ServerCore(params), notify=notes.append)
        band = [n for n in notes if "outside the height band" in n]
        assert len(band) == int(warned), notes
        if warned:
            assert "100% of the first cloud's points" in band[0] and "100 .. 101 m" in band[0]
            assert summary.points_outside_z == summary.points > 0
