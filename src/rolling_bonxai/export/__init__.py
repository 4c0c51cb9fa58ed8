"""Maps out to other tools, saved maps queried in place, and ways to look at the map.

* :func:`export_store`: a store as one PLY or PCD point cloud, streamed chunk by chunk.
* :func:`export_upstream` / :func:`import_upstream`: upstream C++ Bonxai ``ProbabilisticMap``
  grid files (only the Rolling-Bonxai fork reads our chunk files; upstream Bonxai reads these).
* :func:`import_cpp_folder`: a C++ Rolling-Bonxai folder, every voxel moved to the chunk that
  owns it.
* :class:`StoreView`: read-only queries over a whole store with a bounded chunk cache.
* :class:`LiveView`: a Foxglove WebSocket server and/or MCAP recorder fed from a server core
  (``viz`` extra: foxglove-sdk); :mod:`.endpoint` parses ``--foxglove [HOST:PORT]``.
* :func:`draw_store_map` / :func:`draw_run_plots`: pictures as PNG files (``plot`` extra).

Nothing here writes to the store it reads; optional packages are imported only when used.
"""

from __future__ import annotations

from rolling_bonxai.export._store_reader import BadChunk
from rolling_bonxai.export.cpp_import import ImportReport, import_cpp_folder
from rolling_bonxai.export.endpoint import DEFAULT_ENDPOINT, parse_endpoint, with_default_endpoint
from rolling_bonxai.export.foxglove import LiveView, ViewRates, ViewStats
from rolling_bonxai.export.pictures import draw_run_plots, draw_store_map
from rolling_bonxai.export.pointcloud_files import ExportReport, export_store
from rolling_bonxai.export.store_view import CacheInfo, StoreView
from rolling_bonxai.export.upstream_bonxai import (
    UPSTREAM_CELL_TYPE_NAME,
    UpstreamExportReport,
    UpstreamImportReport,
    export_upstream,
    import_upstream,
    import_upstream_to_store,
)

__all__ = [
    "DEFAULT_ENDPOINT",
    "UPSTREAM_CELL_TYPE_NAME",
    "BadChunk",
    "CacheInfo",
    "ExportReport",
    "ImportReport",
    "LiveView",
    "StoreView",
    "UpstreamExportReport",
    "UpstreamImportReport",
    "ViewRates",
    "ViewStats",
    "draw_run_plots",
    "draw_store_map",
    "export_store",
    "export_upstream",
    "import_cpp_folder",
    "import_upstream",
    "import_upstream_to_store",
    "parse_endpoint",
    "with_default_endpoint",
]
