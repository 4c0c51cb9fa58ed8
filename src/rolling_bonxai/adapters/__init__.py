"""Edges of the library: file formats and transports that bring scans in.

``pcd`` reads PCD v0.7 files, KITTI-style pose files and folders of keyframe scans with
numpy alone. Adapters that need an extra import it lazily and name the extra to install.
"""

from __future__ import annotations

from rolling_bonxai.adapters.pcd import (
    PcdHeader,
    Scan,
    ScanDataset,
    read_kitti_poses,
    read_pcd,
    read_pcd_fields,
    read_pcd_header,
)

__all__ = [
    "PcdHeader",
    "Scan",
    "ScanDataset",
    "read_kitti_poses",
    "read_pcd",
    "read_pcd_fields",
    "read_pcd_header",
]
