"""Pictures people want to look at: the saved map from above, and a run's memory and time.

* :func:`draw_store_map` reads every chunk file of a store (never changing it) and draws the
  occupied voxels from above: each x, y column coloured by the height of its highest voxel
  above the local ground, columns that only hold ground in grey, the chunk grid and the
  trajectory on top.
* :func:`draw_run_plots` draws map memory, process memory and insert time against the
  distance travelled.

"Ground" is found per column without any model: the local ground level is the lowest
occupied voxel within ``ground_window_m`` around the column, and a column whose highest
occupied voxel lies within ``ground_band_m`` of it holds only ground. matplotlib (the
``plot`` extra) is imported when a picture is drawn, with the ``Agg`` backend.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai.errors import ChunkFormatError
from rolling_bonxai.plots import require_matplotlib

__all__ = [
    "ColumnMap",
    "StoreMapSummary",
    "column_map",
    "draw_run_plots",
    "draw_store_map",
    "ground_levels",
]

log = logging.getLogger(__name__)

_DPI: Final = 100
_MAX_GRID_LINES: Final = 150  # above this many chunk lines per axis the grid is left out
_EMPTY_RGBA: Final = (1.0, 1.0, 1.0, 1.0)
_GROUND_RGBA: Final = (0.72, 0.72, 0.72, 1.0)
_MIB: Final = float(1 << 20)


@dataclass(frozen=True, slots=True)
class ColumnMap:
    """Occupied voxels of a store reduced to x, y columns on a raster.

    Attributes:
        cell_m: Raster cell edge, metres (the voxel size, or coarser for big maps).
        origin_m: (x, y) of the raster's lower-left corner, metres.
        z_min_m: (H, W) lowest occupied voxel centre per column, metres (NaN: empty).
        z_max_m: (H, W) highest occupied voxel centre per column, metres (NaN: empty).
        resolution_m: Voxel edge of the store, metres (0.0 if nothing was read).
        occupied: Occupied voxels read.
        chunks: Chunk files read.
        unreadable: Chunk files that could not be decoded (logged and skipped).
        chunk_voxels: Voxels per chunk edge inferred from keys and cells (0: unknown).
    """

    cell_m: float
    origin_m: tuple[float, float]
    z_min_m: NDArray[np.float64]
    z_max_m: NDArray[np.float64]
    resolution_m: float
    occupied: int
    chunks: int
    unreadable: int
    chunk_voxels: int

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """(x0, x1, y0, y1) of the raster, metres."""
        h, w = self.z_min_m.shape
        x0, y0 = self.origin_m
        return (x0, x0 + w * self.cell_m, y0, y0 + h * self.cell_m)


@dataclass(frozen=True, slots=True)
class StoreMapSummary:
    """What :func:`draw_store_map` drew.

    Attributes:
        png_path: The PNG written.
        size_px: (width, height) of the image, pixels.
        occupied: Occupied voxels drawn.
        obstacle_columns: Columns drawn as obstacles (coloured).
        ground_columns: Columns drawn as ground (grey).
        chunks: Chunk files read.
        unreadable: Chunk files skipped because they could not be decoded.
        chunk_size_m: Chunk edge used for the grid, metres (0.0: no grid drawn).
        notes: Anything the reader should know (inferred chunk size, skipped files).
    """

    png_path: Path
    size_px: tuple[int, int]
    occupied: int
    obstacle_columns: int
    ground_columns: int
    chunks: int
    unreadable: int
    chunk_size_m: float
    notes: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------------- reading


def _chunk_columns(
    voxels: NDArray[np.int32],
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Unique (ix, iy) columns of ``voxels`` (K, 3) with their lowest and highest iz."""
    order = np.lexsort((voxels[:, 2], voxels[:, 1], voxels[:, 0]))
    v = voxels[order].astype(np.int64)
    xy = v[:, :2]
    new = np.ones(v.shape[0], dtype=bool)
    new[1:] = np.any(xy[1:] != xy[:-1], axis=1)
    starts = np.flatnonzero(new)
    ends = np.append(starts[1:], v.shape[0]) - 1
    return xy[starts], v[starts, 2], v[ends, 2]


def _infer_chunk_voxels(
    keys: list[tuple[int, int, int]], lows: list[NDArray[np.int64]], highs: list[NDArray[np.int64]]
) -> int:
    """Voxels per chunk edge consistent with every chunk's cells (SPEC A6), 0 if unsure.

    Chunk ``c`` owns voxels ``[c·n − ⌊n/2⌋, (c+1)·n − ⌊n/2⌋)`` per axis; the n for which every
    chunk's cells fit are kept, and the answer is given only when they agree within 10 %.
    """
    if not keys:
        return 0
    c = np.asarray(keys, dtype=np.int64)
    lo = np.stack(lows)
    hi = np.stack(highs)
    # the chunks farthest from the origin constrain n the most
    far = np.argsort(-np.abs(c).max(axis=1), kind="stable")[:256]
    c, lo, hi = c[far], lo[far], hi[far]
    n = np.arange(1, 4097, dtype=np.int64)[:, None, None]
    start = c[None] * n - n // 2
    fits = np.all((start <= lo[None]) & (hi[None] < start + n), axis=(1, 2))
    candidates = n[fits, 0, 0]
    if candidates.size == 0 or candidates.max() > 1.1 * candidates.min():
        return 0
    return int(np.median(candidates).round())


def column_map(
    store_root: Path, threshold_logodds: int = 0, max_cells: tuple[int, int] = (1500, 1500)
) -> ColumnMap:
    """Read every chunk file under ``store_root`` and reduce its occupied voxels to columns.

    Args:
        store_root: Chunk store folder (``<root>/<x>_<y>_<z>/<x>_<y>_<z>.chunk``).
        threshold_logodds: A cell is occupied when its log-odds is above this.
        max_cells: (x, y): the raster has at most this many cells along x and y (about the
            pixels it will be drawn on, so thin walls stay visible); the cell grows past the
            voxel size to keep to it.

    Raises:
        StorageError: if ``store_root`` is not a folder.
    """
    from rolling_bonxai.folder_tools import chunk_files
    from rolling_bonxai.grid.bonxai_format import decode_cells

    columns: list[tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]] = []
    keys: list[tuple[int, int, int]] = []
    lows: list[NDArray[np.int64]] = []
    highs: list[NDArray[np.int64]] = []
    resolution = 0.0
    occupied = chunks = unreadable = 0
    for key, chunk_file in chunk_files(store_root):
        try:
            cells = decode_cells(chunk_file.read_bytes(), source=str(chunk_file))
        except (OSError, ChunkFormatError) as err:
            log.warning("cannot read %s for the picture: %s", chunk_file, err)
            unreadable += 1
            continue
        chunks += 1
        resolution = cells.resolution
        if cells.voxels.shape[0]:
            keys.append(key)
            lows.append(cells.voxels.min(axis=0).astype(np.int64))
            highs.append(cells.voxels.max(axis=0).astype(np.int64))
        occ = cells.voxels[cells.logodds > threshold_logodds]
        if occ.shape[0]:
            occupied += int(occ.shape[0])
            columns.append(_chunk_columns(np.ascontiguousarray(occ)))
    chunk_voxels = _infer_chunk_voxels(keys, lows, highs)
    if not columns:
        empty = np.full((1, 1), np.nan)
        return ColumnMap(
            1.0, (0.0, 0.0), empty, empty.copy(), resolution, 0, chunks, unreadable, chunk_voxels
        )
    xy = np.concatenate([c[0] for c in columns])
    zlo = (np.concatenate([c[1] for c in columns]) + 0.5) * resolution
    zhi = (np.concatenate([c[2] for c in columns]) + 0.5) * resolution
    lo_v, hi_v = xy.min(axis=0), xy.max(axis=0) + 1
    span_m = (hi_v - lo_v).astype(np.float64) * resolution
    cell = max(resolution, span_m[0] / max(max_cells[0], 1), span_m[1] / max(max_cells[1], 1))
    origin = lo_v.astype(np.float64) * resolution
    ij = np.floor(((xy.astype(np.float64) + 0.5) * resolution - origin) / cell).astype(np.int64)
    width = int(ij[:, 0].max()) + 1
    height = int(ij[:, 1].max()) + 1
    flat = ij[:, 1] * width + ij[:, 0]
    z_min = np.full(height * width, np.inf)
    z_max = np.full(height * width, -np.inf)
    np.minimum.at(z_min, flat, zlo)
    np.maximum.at(z_max, flat, zhi)
    z_min[~np.isfinite(z_min)] = np.nan
    z_max[~np.isfinite(z_max)] = np.nan
    return ColumnMap(
        cell_m=cell,
        origin_m=(float(origin[0]), float(origin[1])),
        z_min_m=z_min.reshape(height, width),
        z_max_m=z_max.reshape(height, width),
        resolution_m=resolution,
        occupied=occupied,
        chunks=chunks,
        unreadable=unreadable,
        chunk_voxels=chunk_voxels,
    )


def _sliding_min(values: NDArray[np.float64], half: int, axis: int) -> NDArray[np.float64]:
    """Minimum over a window of ``2 * half + 1`` cells along ``axis`` (NaN-free input)."""
    out = values.copy()
    n = values.shape[axis]
    for shift in range(1, min(half, n - 1) + 1):
        ahead = [slice(None)] * values.ndim
        behind = [slice(None)] * values.ndim
        ahead[axis], behind[axis] = slice(shift, None), slice(None, -shift)
        np.minimum(out[tuple(behind)], values[tuple(ahead)], out=out[tuple(behind)])
        np.minimum(out[tuple(ahead)], values[tuple(behind)], out=out[tuple(ahead)])
    return out


def ground_levels(columns: ColumnMap, window_m: float) -> NDArray[np.float64]:
    """(H, W) local ground height per column: the lowest voxel within ``window_m``, metres.

    Empty columns are NaN.
    """
    half = max(0, math.ceil(window_m / (2.0 * columns.cell_m)))
    z = np.where(np.isnan(columns.z_min_m), np.inf, columns.z_min_m)
    ground = _sliding_min(_sliding_min(z, half, 0), half, 1)
    ground[np.isnan(columns.z_min_m)] = np.nan
    return ground


# ---------------------------------------------------------------------------- drawing


def _grid_lines(lo_m: float, hi_m: float, chunk_m: float) -> NDArray[np.float64]:
    """Chunk boundaries c·s − s/2 between ``lo_m`` and ``hi_m`` (chunk 0 centred on 0)."""
    half = chunk_m / 2.0
    first = math.floor((lo_m + half) / chunk_m)
    last = math.ceil((hi_m + half) / chunk_m)
    return np.arange(first, last + 1, dtype=np.float64) * chunk_m - half


def draw_store_map(
    store_root: Path,
    png_path: Path,
    *,
    trajectory: NDArray[Any] | None = None,
    chunk_size_m: float | None = None,
    threshold_logodds: int = 0,
    ground_band_m: float = 0.3,
    ground_window_m: float = 3.0,
    size_px: tuple[int, int] = (1200, 1000),
    title: str | None = None,
) -> StoreMapSummary:
    """Draw the saved map of a chunk store from above as a PNG.

    Args:
        store_root: Chunk store folder; only read.
        png_path: PNG file to write (its folder must exist).
        trajectory: (M, 2+) sensor positions, map frame, metres (x, y used), or None.
        chunk_size_m: Chunk edge for the grid, metres; None infers it from the chunk keys
            and their cells (no grid when that is ambiguous).
        threshold_logodds: A cell is occupied when its log-odds is above this.
        ground_band_m: A column is ground when its highest voxel is at most this far above
            the local ground level, metres.
        ground_window_m: Width of the square the local ground level is looked for in, metres.
        size_px: (width, height) of the image, pixels.
        title: Figure title (a default names the store).

    Returns:
        What was drawn.

    Raises:
        MissingExtraError: if matplotlib is not installed.
        StorageError: if ``store_root`` is not a folder.
        ValueError: on a bad ``trajectory`` shape or ``size_px``.
    """
    if min(size_px) < 100:
        raise ValueError(f"size_px must be at least 100 x 100 pixels, got {size_px}")
    path_xy = _path_xy(trajectory)
    plt = require_matplotlib()
    from matplotlib.colors import Normalize
    from matplotlib.patches import Patch

    # about one raster cell per pixel of the axes (the axes take 78 % x 85 % of the figure)
    cells = (int(0.78 * size_px[0]), int(0.85 * size_px[1]))
    columns = column_map(Path(store_root), threshold_logodds, max_cells=cells)
    ground = ground_levels(columns, ground_window_m)
    filled = ~np.isnan(columns.z_max_m)
    height_m = np.where(filled, columns.z_max_m - np.nan_to_num(ground), 0.0)
    obstacle = filled & (height_m > ground_band_m)
    is_ground = filled & ~obstacle
    top = float(np.percentile(height_m[obstacle], 99)) if obstacle.any() else 1.0
    norm = Normalize(vmin=0.0, vmax=max(top, ground_band_m + 0.1))
    cmap = plt.get_cmap("turbo")
    image = np.zeros((*columns.z_max_m.shape, 4))
    image[:] = _EMPTY_RGBA
    image[is_ground] = _GROUND_RGBA
    image[obstacle] = cmap(norm(height_m[obstacle]))

    notes: list[str] = []
    chunk_m = chunk_size_m or 0.0
    if chunk_size_m is None and columns.chunk_voxels:
        chunk_m = columns.chunk_voxels * columns.resolution_m
        notes.append(f"chunk size {chunk_m:g} m inferred from the chunk keys")
    elif chunk_size_m is None and columns.occupied:
        notes.append("chunk size could not be inferred: no chunk grid (pass chunk_size_m)")
    if columns.unreadable:
        notes.append(f"{columns.unreadable} chunk files could not be read")

    x0, x1, y0, y1 = columns.extent_m
    if path_xy.shape[0]:
        x0, x1 = min(x0, float(path_xy[:, 0].min())), max(x1, float(path_xy[:, 0].max()))
        y0, y1 = min(y0, float(path_xy[:, 1].min())), max(y1, float(path_xy[:, 1].max()))
    pad = 0.02 * max(x1 - x0, y1 - y0, 1.0)
    fig = plt.figure(figsize=(size_px[0] / _DPI, size_px[1] / _DPI), dpi=_DPI)
    try:
        ax = fig.add_axes((0.07, 0.07, 0.78, 0.85))
        ax.imshow(image, origin="lower", extent=columns.extent_m, interpolation="nearest", zorder=1)
        if chunk_m > 0.0:
            gx = _grid_lines(x0 - pad, x1 + pad, chunk_m)
            gy = _grid_lines(y0 - pad, y1 + pad, chunk_m)
            if max(gx.size, gy.size) <= _MAX_GRID_LINES:
                style = {"color": "0.35", "linewidth": 0.4, "alpha": 0.45, "zorder": 2}
                for x in gx:
                    ax.axvline(x, **style)
                for y in gy:
                    ax.axhline(y, **style)
            else:
                notes.append(f"chunk grid left out: more than {_MAX_GRID_LINES} lines per axis")
        handles: list[Any] = [Patch(color=_GROUND_RGBA, label=f"ground (≤ {ground_band_m:g} m)")]
        if path_xy.shape[0]:
            (line,) = ax.plot(path_xy[:, 0], path_xy[:, 1], color="black", linewidth=1.2, zorder=3)
            line.set_label("trajectory")
            (start,) = ax.plot(*path_xy[0], marker="o", color="black", linestyle="", zorder=4)
            start.set_label("start")
            handles += [line, start]
        ax.legend(handles=handles, loc="upper right", fontsize="small", framealpha=0.85)
        ax.set_xlim(x0 - pad, x1 + pad)
        ax.set_ylim(y0 - pad, y1 + pad)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        grid_text = f", chunk grid {chunk_m:g} m" if chunk_m > 0 else ""
        ax.set_title(
            title
            or f"{Path(store_root).name}: {columns.occupied:,} occupied voxels from above"
            f"{grid_text}",
            fontsize="medium",
        )
        cax = fig.add_axes((0.87, 0.15, 0.025, 0.7))
        mappable = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
        fig.colorbar(mappable, cax=cax, label="top of obstacle above local ground (m)")
        fig.savefig(png_path, dpi=_DPI)
    finally:
        plt.close(fig)
    return StoreMapSummary(
        png_path=Path(png_path),
        size_px=(int(size_px[0]), int(size_px[1])),
        occupied=columns.occupied,
        obstacle_columns=int(obstacle.sum()),
        ground_columns=int(is_ground.sum()),
        chunks=columns.chunks,
        unreadable=columns.unreadable,
        chunk_size_m=chunk_m,
        notes=notes,
    )


def _path_xy(trajectory: NDArray[Any] | None) -> NDArray[np.float64]:
    if trajectory is None:
        return np.zeros((0, 2))
    path = np.asarray(trajectory, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] < 2:
        raise ValueError(f"trajectory must be (M, 2) or (M, 3), got shape {path.shape}")
    return path[np.all(np.isfinite(path[:, :2]), axis=1), :2]


def draw_run_plots(
    distance_m: NDArray[Any],
    insert_s: NDArray[Any],
    map_memory_bytes: NDArray[Any],
    rss_bytes: NDArray[Any] | None,
    png_path: Path,
    *,
    size_px: tuple[int, int] = (1200, 800),
    title: str = "memory and insert time against distance travelled",
) -> None:
    """Memory (map and process) and insert time per scan against the distance travelled.

    Args:
        distance_m: (M,) cumulative distance at each scan, metres.
        insert_s: (M,) time of each scan's insert, seconds.
        map_memory_bytes: (M,) the map's own memory after each scan, bytes.
        rss_bytes: (M,) resident set size of the process after each scan, bytes, or None.
        png_path: PNG file to write.
        size_px: (width, height) of the image, pixels.
        title: Figure title.

    Raises:
        MissingExtraError: if matplotlib is not installed.
        ValueError: if the arrays differ in length.
    """
    distance = np.asarray(distance_m, dtype=np.float64)
    insert_ms = np.asarray(insert_s, dtype=np.float64) * 1e3
    map_mib = np.asarray(map_memory_bytes, dtype=np.float64) / _MIB
    lengths = {distance.shape[0], insert_ms.shape[0], map_mib.shape[0]}
    rss_mib = None
    if rss_bytes is not None:
        rss_mib = np.asarray(rss_bytes, dtype=np.float64) / _MIB
        lengths.add(rss_mib.shape[0])
    if len(lengths) != 1:
        raise ValueError(f"every series needs one value per scan, got lengths {sorted(lengths)}")
    plt = require_matplotlib()
    fig, (ax_mem, ax_time) = plt.subplots(
        2, 1, sharex=True, figsize=(size_px[0] / _DPI, size_px[1] / _DPI), dpi=_DPI
    )
    try:
        if rss_mib is not None:
            ax_mem.plot(distance, rss_mib, color="tab:blue", label="process RSS")
        ax_mem.plot(distance, map_mib, color="tab:orange", label="map memory")
        ax_mem.set_ylabel("memory (MiB)")
        ax_mem.set_ylim(bottom=0)
        ax_mem.grid(True, alpha=0.3)
        ax_mem.legend(loc="upper left", fontsize="small")
        ax_mem.set_title(title, fontsize="medium")
        ax_time.plot(
            distance, insert_ms, color="tab:green", linewidth=0.6, alpha=0.6, label="per scan"
        )
        if insert_ms.shape[0] >= 5:
            window = max(5, insert_ms.shape[0] // 50)
            kernel = np.ones(window) / window
            smooth = np.convolve(insert_ms, kernel, mode="valid")
            ax_time.plot(
                distance[window - 1 :],
                smooth,
                color="darkgreen",
                linewidth=1.5,
                label=f"mean of {window} scans",
            )
        ax_time.set_xlabel("distance travelled (m)")
        ax_time.set_ylabel("insert time (ms)")
        ax_time.set_ylim(bottom=0)
        ax_time.grid(True, alpha=0.3)
        ax_time.legend(loc="upper left", fontsize="small")
        fig.tight_layout()
        fig.savefig(png_path, dpi=_DPI)
    finally:
        plt.close(fig)
