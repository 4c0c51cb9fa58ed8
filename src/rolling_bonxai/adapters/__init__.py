"""Edges of the library: file formats and transports that bring scans in.

``pcd`` reads PCD v0.7 files, KITTI-style pose files and folders of keyframe scans with
numpy alone. ``pointcloud2`` decodes and encodes ``sensor_msgs/PointCloud2`` data and ``tf``
holds a tf2-like transform buffer, both pure numpy (no ROS). Adapters that need an extra
import it lazily and name the extra to install.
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
from rolling_bonxai.adapters.pointcloud2 import (
    PointCloud2,
    PointCloudLayoutError,
    PointField,
    decode_field,
    decode_rgb,
    decode_xyz,
    encode_xyz,
    encode_xyzrgb,
    from_ros_message,
    height_colors,
)
from rolling_bonxai.adapters.tf import (
    ConnectivityError,
    CycleError,
    ExtrapolationError,
    FrameLookupError,
    LookupError_,
    TfBuffer,
    TfError,
    Transform,
)

__all__ = [
    "ConnectivityError",
    "CycleError",
    "ExtrapolationError",
    "FrameLookupError",
    "LookupError_",
    "PcdHeader",
    "PointCloud2",
    "PointCloudLayoutError",
    "PointField",
    "Scan",
    "ScanDataset",
    "TfBuffer",
    "TfError",
    "Transform",
    "decode_field",
    "decode_rgb",
    "decode_xyz",
    "encode_xyz",
    "encode_xyzrgb",
    "from_ros_message",
    "height_colors",
    "read_kitti_poses",
    "read_pcd",
    "read_pcd_fields",
    "read_pcd_header",
]
