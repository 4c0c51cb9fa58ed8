"""Convert the HKU Livox Avia keyframe folder into a ROS 2 bag, for bag-replay benchmarks.

Usage:
    .venv/bin/python benchmarks/make_hku_bag.py     # writes /tmp/hku_avia_main_building_bag
    .venv/bin/python benchmarks/make_hku_bag.py OUT --storage sqlite3 --sensor-offset identity

What the bag holds (a ROS 2 bag folder, version 9, mcap storage by default):

- ``/livox/points`` (sensor_msgs/PointCloud2): each ``Scans/%06d.pcd`` as x, y, z,
  intensity float32 (point_step 16, little-endian), frame ``livox``;
- ``/tf`` (tf2_msgs/TFMessage): one ``map -> body`` transform per scan at the scan's stamp,
  from ``optimized_poses.txt`` (``--poses odom`` for the raw odometry);
- ``/tf_static``: ``body -> livox``. With ``--sensor-offset readme`` (the default) it is the
  LiDAR position in the body frame that the data README gives, t = (0.04165, 0.02326,
  -0.0284) m, identity rotation, and the points (stored in the body frame) are moved into the
  livox frame (p_livox = p_body - t), so ``map <- livox`` puts them back where they were and
  rays start at the LiDAR. ``identity`` keeps the points as stored and the offset at zero.

Stamps: ``times.txt`` (seconds on the bag's clock, 19.3 ... 278.7) added to ``--t0``, by
default 2020-09-20 05:34:51 UTC (the recording ``HKU_MB_2020-09-20-13-34-51``, Hong Kong time).
Each scan's ``/tf`` message is logged at its stamp, then the cloud at the same log time.
The output must be outside the repository (the data may not be redistributed).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import AVIA_DIR

from rolling_bonxai.adapters.pcd import ScanDataset, read_pcd_fields
from rolling_bonxai.adapters.ros_interfaces import stamp_msg, typestore

REPO = Path(__file__).resolve().parents[1]
README_OFFSET_M = (0.04165, 0.02326, -0.0284)
T0_S = 1_600_580_091  # 2020-09-20 05:34:51 UTC
CLOUD_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
TOPIC = "/livox/points"


def quaternion_xyzw(rotation: NDArray[np.float64]) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of a 3x3 rotation matrix (largest-component branch)."""
    m = rotation
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = (s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s)
    v = np.asarray(q, dtype=np.float64)
    v /= np.linalg.norm(v)
    return (float(v[0]), float(v[1]), float(v[2]), float(v[3]))


def _tf_message(
    store: object,
    stamp_ns: int,
    parent: str,
    child: str,
    t: NDArray[np.float64],
    q: tuple[float, ...],
) -> object:
    types = store.types  # type: ignore[attr-defined]
    stamped = types["geometry_msgs/msg/TransformStamped"](
        header=types["std_msgs/msg/Header"](stamp=stamp_msg(stamp_ns), frame_id=parent),
        child_frame_id=child,
        transform=types["geometry_msgs/msg/Transform"](
            translation=types["geometry_msgs/msg/Vector3"](*map(float, t)),
            rotation=types["geometry_msgs/msg/Quaternion"](*q),
        ),
    )
    return types["tf2_msgs/msg/TFMessage"](transforms=[stamped])


def _cloud_message(store: object, stamp_ns: int, records: NDArray[np.void]) -> object:
    types = store.types  # type: ignore[attr-defined]
    fields = [
        types["sensor_msgs/msg/PointField"](name=n, offset=4 * j, datatype=7, count=1)
        for j, n in enumerate(("x", "y", "z", "intensity"))
    ]
    return types["sensor_msgs/msg/PointCloud2"](
        header=types["std_msgs/msg/Header"](stamp=stamp_msg(stamp_ns), frame_id="livox"),
        height=1,
        width=len(records),
        fields=fields,
        is_bigendian=False,
        point_step=CLOUD_DTYPE.itemsize,
        row_step=CLOUD_DTYPE.itemsize * len(records),
        data=records.view(np.uint8).reshape(-1),
        is_dense=True,
    )


def convert(
    data: Path, out: Path, *, storage: str, poses: str, offset: str, t0_s: int
) -> dict[str, object]:
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )
    from rosbags.rosbag2 import StoragePlugin, Writer

    dataset = ScanDataset(data, poses=poses, frame="body")  # type: ignore[arg-type]
    if dataset.stamps_s is None:
        raise SystemExit(f"{data}: no times.txt with one stamp per scan")
    store = typestore()
    sensor_t = np.asarray(README_OFFSET_M if offset == "readme" else (0.0, 0.0, 0.0))
    infinite = QosTime(9223372036, 854775807)

    def qos(depth: int, latched: bool) -> Qos:
        return Qos(
            QosHistory.KEEP_LAST,
            depth,
            QosReliability.RELIABLE,
            QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
            infinite,
            infinite,
            QosLiveliness.AUTOMATIC,
            infinite,
            False,
        )

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    stamps_ns = [t0_s * 1_000_000_000 + round(float(s) * 1e9) for s in dataset.stamps_s]
    points = 0
    with Writer(out, version=9, storage_plugin=plugin) as writer:
        c_static = writer.add_connection(
            "/tf_static",
            "tf2_msgs/msg/TFMessage",
            typestore=store,
            offered_qos_profiles=[qos(1, True)],
        )
        c_tf = writer.add_connection(
            "/tf", "tf2_msgs/msg/TFMessage", typestore=store, offered_qos_profiles=[qos(100, False)]
        )
        c_cloud = writer.add_connection(
            TOPIC,
            "sensor_msgs/msg/PointCloud2",
            typestore=store,
            offered_qos_profiles=[qos(5, False)],
        )
        static = _tf_message(store, stamps_ns[0], "body", "livox", sensor_t, (0.0, 0.0, 0.0, 1.0))
        writer.write(c_static, stamps_ns[0], store.serialize_cdr(static, "tf2_msgs/msg/TFMessage"))
        for i, stamp in enumerate(stamps_ns):
            pose = dataset.poses[i]
            tf = _tf_message(
                store, stamp, "map", "body", pose[:3, 3], quaternion_xyzw(pose[:3, :3])
            )
            writer.write(c_tf, stamp, store.serialize_cdr(tf, "tf2_msgs/msg/TFMessage"))
            fields = read_pcd_fields(dataset.scan_paths[i])
            records = np.zeros(len(fields["x"]), dtype=CLOUD_DTYPE)
            for j, name in enumerate(("x", "y", "z")):
                records[name] = (fields[name].astype(np.float64) - sensor_t[j]).astype(np.float32)
            records["intensity"] = fields["intensity"]
            cloud = _cloud_message(store, stamp, records)
            writer.write(c_cloud, stamp, store.serialize_cdr(cloud, "sensor_msgs/msg/PointCloud2"))
            points += len(records)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return {
        "bag": str(out),
        "storage": storage,
        "clouds": len(stamps_ns),
        "points": points,
        "tf_messages": len(stamps_ns) + 1,
        "bytes": size,
        "duration_s": (stamps_ns[-1] - stamps_ns[0]) / 1e9,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "out", nargs="?", type=Path, default=Path("/tmp/hku_avia_main_building_bag")
    )
    parser.add_argument("--data", type=Path, default=AVIA_DIR)
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    parser.add_argument("--poses", choices=("optimized", "odom"), default="optimized")
    parser.add_argument("--sensor-offset", choices=("readme", "identity"), default="readme")
    parser.add_argument("--t0", type=int, default=T0_S, help="epoch seconds of times.txt's 0")
    args = parser.parse_args()
    out = args.out.resolve()
    if out == REPO or REPO in out.parents:
        raise SystemExit(f"{out} is inside the repository; the data must stay out of it")
    if out.exists():
        raise SystemExit(f"{out} exists; remove it or choose another path")
    began = time.perf_counter()
    report = convert(
        args.data,
        out,
        storage=args.storage,
        poses=args.poses,
        offset=args.sensor_offset,
        t0_s=args.t0,
    )
    report["seconds"] = round(time.perf_counter() - began, 2)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
