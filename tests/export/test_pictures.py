"""Pictures: a top-down map drawn from a real chunk store, and the run plots.

The store is written by a real rolling map from a synthetic scan of a floor with one solid
box on it, so which columns are ground and which are an obstacle is known exactly.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from rolling_bonxai.errors import StorageError
from rolling_bonxai.export import draw_run_plots, draw_store_map
from rolling_bonxai.export.pictures import column_map, ground_levels
from rolling_bonxai.rolling_map import RollingOccupancyMap
from tests.conftest import rolling_params

RES = 0.1
FLOOR = np.arange(-2.45, 2.5, RES)  # 50 voxel centres per axis
BOX = np.arange(1.05, 1.5, RES)  # 5 x 5 columns, 1.2 m tall


def _scene() -> NDArray[np.float64]:
    fx, fy = np.meshgrid(FLOOR, FLOOR, indexing="ij")
    floor = np.stack([fx.ravel(), fy.ravel(), np.full(fx.size, 0.05)], axis=1)
    bx, by, bz = np.meshgrid(BOX, BOX, np.arange(0.15, 1.2, RES), indexing="ij")
    box = np.stack([bx.ravel(), by.ravel(), bz.ravel()], axis=1)
    return np.concatenate([floor, box])


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("pictures") / "chunks"
    params = rolling_params(root, resolution=RES, chunk_size=1.6, radius=2)
    with RollingOccupancyMap(params, deterministic=True) as rm:
        for _ in range(3):  # a few hits make every endpoint surely occupied
            rm.insert_point_cloud(_scene(), (0.0, 0.0, 2.0))
    return root


def _png(path: Path) -> NDArray[np.float32]:
    import matplotlib.image

    image: NDArray[np.float32] = matplotlib.image.imread(str(path))
    return image


def _distinct_colours(image: NDArray[np.float32]) -> int:
    rgb = np.round(image[..., :3] * 255).astype(np.int64).reshape(-1, 3)
    return int(np.unique(rgb[:, 0] << 16 | rgb[:, 1] << 8 | rgb[:, 2]).size)


def _non_white_share(image: NDArray[np.float32]) -> float:
    return float(np.mean(np.any(image[..., :3] < 0.95, axis=-1)))


def test_columns_tell_ground_from_the_obstacle(store: Path) -> None:
    columns = column_map(store)
    assert columns.cell_m == pytest.approx(RES)
    assert columns.chunk_voxels == 16  # 1.6 m chunks of 0.1 m voxels, from keys alone
    assert columns.unreadable == 0
    assert columns.occupied == 50 * 50 + 25 * 11
    ground = ground_levels(columns, window_m=3.0)
    filled = ~np.isnan(columns.z_max_m)
    assert int(filled.sum()) == 50 * 50
    np.testing.assert_allclose(ground[filled], 0.05)
    tall = filled & (columns.z_max_m - ground > 0.3)
    x0, _, y0, _ = columns.extent_m
    ij = np.argwhere(tall)  # rows = y, cols = x
    xs = np.unique(np.round(x0 + (ij[:, 1] + 0.5) * columns.cell_m, 2))
    ys = np.unique(np.round(y0 + (ij[:, 0] + 0.5) * columns.cell_m, 2))
    np.testing.assert_allclose(xs, BOX)
    np.testing.assert_allclose(ys, BOX)
    np.testing.assert_allclose(columns.z_max_m[tall], 1.15)


def test_store_map_png(store: Path, tmp_path: Path) -> None:
    out = tmp_path / "map.png"
    path = np.stack([np.linspace(-2, 2, 20), np.linspace(-1, 1, 20), np.full(20, 2.0)], 1)
    summary = draw_store_map(store, out, trajectory=path)
    assert summary.size_px == (1200, 1000)
    assert summary.obstacle_columns == 25
    assert summary.ground_columns == 50 * 50 - 25
    assert summary.chunk_size_m == pytest.approx(1.6)
    assert summary.occupied == 50 * 50 + 25 * 11
    image = _png(out)
    assert image.shape[:2] == (1000, 1200)
    assert _distinct_colours(image) > 50  # colour bar, grey ground, coloured box, lines
    assert _non_white_share(image) > 0.2


def test_store_map_with_a_corrupt_chunk_still_draws(store: Path, tmp_path: Path) -> None:
    import shutil

    copy = tmp_path / "chunks"
    shutil.copytree(store, copy)
    victim = sorted(copy.glob("*/*.chunk"))[0]
    victim.write_bytes(b"not a bonxai grid\n")
    summary = draw_store_map(copy, tmp_path / "map.png", chunk_size_m=1.6, size_px=(640, 480))
    assert summary.unreadable == 1
    assert any("could not be read" in note for note in summary.notes)
    assert _png(tmp_path / "map.png").shape[:2] == (480, 640)
    assert victim.read_bytes() == b"not a bonxai grid\n"  # the picture changes nothing


def test_store_map_of_an_empty_store(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    summary = draw_store_map(tmp_path / "empty", tmp_path / "map.png")
    assert summary.occupied == 0 and summary.obstacle_columns == 0
    assert _png(tmp_path / "map.png").shape[:2] == (1000, 1200)
    with pytest.raises(StorageError, match="not a folder"):
        draw_store_map(tmp_path / "nowhere", tmp_path / "x.png")
    with pytest.raises(ValueError, match="trajectory must be"):
        draw_store_map(tmp_path / "empty", tmp_path / "x.png", trajectory=np.zeros(3))


def test_run_plots_png(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    n = 200
    distance = np.cumsum(rng.uniform(0.5, 1.5, n))
    insert = rng.uniform(0.01, 0.05, n)
    memory = np.minimum(np.arange(n), 80) * 2_000_000
    rss = memory + 300_000_000
    out = tmp_path / "run.png"
    draw_run_plots(distance, insert, memory, rss, out)
    image = _png(out)
    assert image.shape[:2] == (800, 1200)
    assert _distinct_colours(image) > 30
    assert _non_white_share(image) > 0.02
    with pytest.raises(ValueError, match="one value per scan"):
        draw_run_plots(distance, insert[:-1], memory, None, out)
