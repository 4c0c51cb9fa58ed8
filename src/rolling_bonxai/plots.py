"""Pictures of a mapping run (PNG files), drawn with matplotlib, the ``plot`` extra.

matplotlib is imported only when a picture is drawn, with the non-interactive ``Agg``
backend; without it :func:`require_matplotlib` raises :class:`MissingExtraError` saying
what to install. The functions take plain arrays, so they know nothing about chunk files.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai.errors import MissingExtraError

__all__ = ["MissingExtraError", "plot_memory", "plot_saved_map", "require_matplotlib"]

_MAX_GRID_LINES = 200  # above this many chunk lines per axis the grid is left out


def require_matplotlib() -> Any:
    """Import ``matplotlib.pyplot`` with the ``Agg`` backend.

    Returns:
        The ``matplotlib.pyplot`` module.

    Raises:
        MissingExtraError: if matplotlib is not installed.
    """
    try:
        import matplotlib
    except ImportError as err:
        raise MissingExtraError(
            "matplotlib is not installed: install rolling-bonxai[plot] to draw pictures"
        ) from err
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_saved_map(
    heat: NDArray[np.int64],
    extent_m: tuple[float, float, float, float],
    path_xy_m: NDArray[np.float64],
    chunk_size_m: float,
    out: Path,
    *,
    title: str = "saved map",
) -> None:
    """Top-down heat map of occupied voxels, with the path and the chunk grid on top.

    Args:
        heat: (H, W) counts of occupied voxels per x, y column (row index = y).
        extent_m: (x0, x1, y0, y1) of ``heat`` in the world frame, metres.
        path_xy_m: (M, 2) sensor positions, world frame, metres.
        chunk_size_m: Chunk edge, metres; grid lines at c·s − s/2 (chunk (0,0,0) is
            centred on the origin).
        out: PNG file to write.
        title: Figure title.

    Raises:
        MissingExtraError: if matplotlib is not installed.
    """
    plt = require_matplotlib()
    from matplotlib.colors import LogNorm

    x0, x1, y0, y1 = extent_m
    width, height = x1 - x0, y1 - y0
    aspect = height / width if width > 0 else 1.0
    fig, ax = plt.subplots(figsize=(10.0, max(3.0, min(10.0, 10.0 * aspect)) + 0.8), dpi=120)
    try:
        shown = np.ma.masked_equal(heat, 0)
        vmax = max(2, int(heat.max()))
        image = ax.imshow(
            shown,
            origin="lower",
            extent=extent_m,
            cmap="viridis",
            norm=LogNorm(vmin=1, vmax=vmax),
            interpolation="nearest",
        )
        fig.colorbar(image, ax=ax, label="occupied voxels per column", shrink=0.8)
        half = chunk_size_m / 2.0
        lines_x = np.arange(
            math.floor((x0 + half) / chunk_size_m), math.ceil((x1 + half) / chunk_size_m) + 1
        )
        lines_y = np.arange(
            math.floor((y0 + half) / chunk_size_m), math.ceil((y1 + half) / chunk_size_m) + 1
        )
        if max(lines_x.size, lines_y.size) <= _MAX_GRID_LINES:
            grid = {"color": "0.6", "linewidth": 0.3, "alpha": 0.5}
            for c in lines_x:
                ax.axvline(c * chunk_size_m - half, **grid)
            for c in lines_y:
                ax.axhline(c * chunk_size_m - half, **grid)
        if path_xy_m.shape[0]:
            ax.plot(path_xy_m[:, 0], path_xy_m[:, 1], color="tab:red", linewidth=1.0, label="path")
            ax.plot(*path_xy_m[0], marker="o", color="tab:red", label="start")
            ax.legend(loc="upper right", fontsize="small")
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"{title} (chunk grid {chunk_size_m:g} m)")
        fig.tight_layout()
        fig.savefig(out)
    finally:
        plt.close(fig)


def plot_memory(
    distance_m: NDArray[np.float64],
    map_memory_bytes: NDArray[np.int64],
    rss_bytes: NDArray[np.int64],
    out: Path,
) -> None:
    """Map memory and process RSS against the distance travelled.

    Args:
        distance_m: (M,) cumulative distance at each scan, metres.
        map_memory_bytes: (M,) the map's own memory after each scan, bytes.
        rss_bytes: (M,) resident set size of the process after each scan, bytes.
        out: PNG file to write.

    Raises:
        MissingExtraError: if matplotlib is not installed.
    """
    plt = require_matplotlib()
    fig, ax = plt.subplots(figsize=(9.0, 4.5), dpi=120)
    try:
        mib = float(1 << 20)
        ax.plot(distance_m, np.asarray(rss_bytes) / mib, label="process RSS", color="tab:blue")
        ax.plot(
            distance_m, np.asarray(map_memory_bytes) / mib, label="map memory", color="tab:orange"
        )
        ax.set_xlabel("distance travelled (m)")
        ax.set_ylabel("memory (MiB)")
        ax.set_ylim(bottom=0)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left")
        ax.set_title("memory stays bounded while the map grows on disk")
        fig.tight_layout()
        fig.savefig(out)
    finally:
        plt.close(fig)
