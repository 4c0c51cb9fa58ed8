"""Maps out to other tools, and saved maps queried in place.

* :func:`export_store`: a store as one PLY or PCD point cloud, streamed chunk by chunk.
* :func:`export_upstream` / :func:`import_upstream`: upstream C++ Bonxai ``ProbabilisticMap``
  grid files (only the Rolling-Bonxai fork reads our chunk files; upstream Bonxai reads these).
* :func:`import_cpp_folder`: a C++ Rolling-Bonxai folder, every voxel moved to the chunk that
  owns it.
* :class:`StoreView`: read-only queries over a whole store with a bounded chunk cache.

Nothing here writes to the store it reads.
"""

from __future__ import annotations

from rolling_bonxai.export._store_reader import BadChunk
from rolling_bonxai.export.cpp_import import ImportReport, import_cpp_folder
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
    "UPSTREAM_CELL_TYPE_NAME",
    "BadChunk",
    "CacheInfo",
    "ExportReport",
    "ImportReport",
    "StoreView",
    "UpstreamExportReport",
    "UpstreamImportReport",
    "export_store",
    "export_upstream",
    "import_cpp_folder",
    "import_upstream",
    "import_upstream_to_store",
]
