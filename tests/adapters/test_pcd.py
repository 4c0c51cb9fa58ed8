"""Tests of the PCD, KITTI pose and scan-folder readers (files written here, by hand)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rolling_bonxai.adapters import (
    ScanDataset,
    read_kitti_poses,
    read_pcd,
    read_pcd_fields,
    read_pcd_header,
)
from rolling_bonxai.adapters.pcd import ScanFolderSource
from rolling_bonxai.types import FloatArray
from tests.conftest import SHARED

DATA = SHARED / "data" / "hku_avia_main_building"


def _header(n: int, data: str, fields: str = "x y z intensity", size: str = "4 4 4 4",
            types: str = "F F F F", count: str = "1 1 1 1") -> bytes:  # fmt: skip
    return (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\n"
        f"FIELDS {fields}\nSIZE {size}\nTYPE {types}\nCOUNT {count}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    ).encode("ascii")


def _cloud(n: int = 50) -> FloatArray:
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(n, 4)).astype(np.float32).astype(np.float64)
    pts[3, :3] = np.nan
    return pts


def _write_binary(path: Path, pts: FloatArray) -> Path:
    path.write_bytes(_header(len(pts), "binary") + pts.astype("<f4").tobytes())
    return path


def test_binary_pcd(tmp_path: Path) -> None:
    pts = _cloud()
    path = _write_binary(tmp_path / "a.pcd", pts)
    xyz = read_pcd(path)
    assert xyz.shape == (50, 3) and xyz.dtype == np.float32 and xyz.flags.c_contiguous
    np.testing.assert_array_equal(xyz, pts[:, :3].astype(np.float32))  # NaN row kept
    assert np.isnan(xyz[3]).all()
    fields = read_pcd_fields(path)
    np.testing.assert_array_equal(fields["intensity"], pts[:, 3].astype(np.float32))
    header = read_pcd_header(path)
    assert header.fields == ("x", "y", "z", "intensity") and header.points == 50
    assert header.data == "binary" and header.version == "0.7"


def test_ascii_pcd(tmp_path: Path) -> None:
    pts = _cloud(7)
    body = "\n".join(" ".join(repr(float(v)) for v in row) for row in pts) + "\n"
    path = tmp_path / "a.pcd"
    path.write_bytes(_header(7, "ascii") + body.encode("ascii"))
    xyz = read_pcd(path)
    assert xyz.dtype == np.float32
    np.testing.assert_array_equal(xyz, pts[:, :3].astype(np.float32))


def test_mixed_types_and_counts(tmp_path: Path) -> None:
    n = 5
    rec = np.zeros(n, dtype=[("rgb", "<u1", (3,)), ("x", "<f8"), ("y", "<f8"), ("z", "<f8"),
                             ("ring", "<u2")])  # fmt: skip
    rec["x"] = np.arange(n) + 0.1
    rec["y"] = -np.arange(n)
    rec["z"] = 2.0
    rec["rgb"] = [[1, 2, 3]] * n
    rec["ring"] = 7
    head = _header(n, "binary", "rgb x y z ring", "1 8 8 8 2", "U F F F U", "3 1 1 1 1")
    path = tmp_path / "m.pcd"
    path.write_bytes(head + rec.tobytes())
    xyz = read_pcd(path)
    assert xyz.dtype == np.float64
    np.testing.assert_array_equal(xyz, np.stack([rec["x"], rec["y"], rec["z"]], axis=1))
    fields = read_pcd_fields(path)
    assert fields["rgb"].shape == (n, 3) and fields["ring"].dtype == np.uint16


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda h, p: h + p[:-4], "payload has"),
        (
            lambda h, p: h.replace(b"DATA binary", b"DATA binary_compressed") + p,
            "binary_compressed",
        ),
        (lambda h, p: h.replace(b"DATA binary", b"DATA zip") + p, "unknown DATA"),
        (lambda h, p: h.replace(b"DATA binary\n", b"") + p, "no DATA"),
        (lambda h, p: h.replace(b"POINTS 50", b"POINTS 51") + p, "POINTS 51"),
        (lambda h, p: h.replace(b"SIZE 4 4 4 4", b"SIZE 4 4 4") + p, "lengths differ"),
        (lambda h, p: h.replace(b"TYPE F F F F", b"TYPE F F F Q") + p, "unsupported TYPE"),
        (lambda h, p: h.replace(b"WIDTH 50", b"WIDTH fifty") + p, "WIDTH must be integers"),
        (lambda h, p: h.replace(b"FIELDS x y z", b"FIELDS a b c") + p, "no field"),
        (lambda h, p: h.replace(b"VERSION 0.7", b"COLOR red") + p, "unknown header line"),
    ],
)
def test_malformed_pcd_is_rejected(tmp_path: Path, mutate: object, reason: str) -> None:
    pts = _cloud()
    head, payload = _header(50, "binary"), pts.astype("<f4").tobytes()
    path = tmp_path / "bad.pcd"
    assert callable(mutate)
    path.write_bytes(mutate(head, payload))
    with pytest.raises(ValueError, match=reason) as info:
        read_pcd(path)
    assert str(path) in str(info.value)


def test_malformed_ascii_rows(tmp_path: Path) -> None:
    path = tmp_path / "bad.pcd"
    path.write_bytes(_header(2, "ascii") + b"1 2 3 4\n1 2 3\n")
    with pytest.raises(ValueError, match="row 1 has 3 values"):
        read_pcd(path)
    path.write_bytes(_header(2, "ascii") + b"1 2 3 4\n")
    with pytest.raises(ValueError, match="1 rows"):
        read_pcd(path)
    path.write_bytes(_header(1, "ascii") + b"1 2 x 4\n")
    with pytest.raises(ValueError, match="not numeric"):
        read_pcd(path)


def _write_poses(path: Path, poses: FloatArray) -> Path:
    lines = [" ".join(f"{v:.12f}" for v in pose[:3].ravel()) for pose in poses]
    path.write_text("\n".join(lines) + "\n", encoding="ascii")
    return path


def _poses(m: int) -> FloatArray:
    poses = np.tile(np.eye(4), (m, 1, 1))
    for i in range(m):
        a = 0.3 * i
        poses[i, :2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        poses[i, :3, 3] = [i, 2.0 * i, 0.5]
    return poses


def test_kitti_poses(tmp_path: Path) -> None:
    poses = _poses(4)
    got = read_kitti_poses(_write_poses(tmp_path / "p.txt", poses))
    np.testing.assert_allclose(got, poses, atol=1e-12)
    bad = tmp_path / "bad.txt"
    bad.write_text("1 0 0 0 0 1 0 0 0 0 1\n", encoding="ascii")
    with pytest.raises(ValueError, match=":1: expected 12"):
        read_kitti_poses(bad)


def test_scan_dataset_transforms_to_world(tmp_path: Path) -> None:
    (tmp_path / "Scans").mkdir()
    poses = _poses(3)
    clouds = [_cloud(10 + i) for i in range(3)]
    for i, c in enumerate(clouds):
        _write_binary(tmp_path / "Scans" / f"{i:06d}.pcd", c)
    _write_poses(tmp_path / "optimized_poses.txt", poses)
    (tmp_path / "times.txt").write_text("0.5\n1.0\n1.5\n", encoding="ascii")
    ds = ScanDataset(tmp_path)
    assert len(ds) == 3
    scan = ds[2]
    body = clouds[2][:, :3].astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(scan.points, body @ poses[2, :3, :3].T + poses[2, :3, 3])
    np.testing.assert_allclose(scan.origin, poses[2, :3, 3])
    assert scan.stamp_s == 1.5 and scan.index == 2
    body_ds = ScanDataset(tmp_path, frame="body")
    np.testing.assert_array_equal(body_ds[-1].points, body)
    assert [s.index for s in body_ds] == [0, 1, 2]
    with pytest.raises(ValueError, match="odom_poses"):
        ScanDataset(tmp_path, poses="odom")
    _write_poses(tmp_path / "odom_poses.txt", poses[:2])
    with pytest.raises(ValueError, match="3 scans but 2 poses"):
        ScanDataset(tmp_path, poses="odom")


@pytest.mark.skipif(not DATA.is_dir(), reason="real Livox Avia data not present")
def test_real_avia_scan() -> None:
    ds = ScanDataset(DATA)
    assert len(ds) == 457
    scan = ds[0]
    xyz = read_pcd(ds.scan_paths[0])
    assert xyz.dtype == np.float32 and 3000 < xyz.shape[0] < 6000
    assert np.all(np.isfinite(xyz))
    assert scan.points.shape == xyz.shape
    # the first pose is about identity; the Avia looks along +x
    assert np.linalg.norm(scan.world_from_body - np.eye(4)) < 0.1
    assert np.median(xyz[:, 0]) > 1.0


def test_a_start_past_the_last_scan_is_refused_with_the_scan_count(tmp_path: Path) -> None:
    """A resumed run with a mistyped ``--start`` maps nothing: it must say so, not report an
    empty run as a success. ``start`` equal to the count (a finished run resumed) is fine."""
    (tmp_path / "Scans").mkdir()
    for i in range(3):
        _write_binary(tmp_path / "Scans" / f"{i:06d}.pcd", _cloud(10 + i))
    _write_poses(tmp_path / "optimized_poses.txt", _poses(3))
    dataset = ScanDataset(tmp_path, frame="body")
    assert ScanFolderSource(dataset, start=3).total_frames == 0
    assert ScanFolderSource(dataset, start=1).total_frames == 2
    for start in (4, 1000, -1):
        with pytest.raises(ValueError, match=r"which has 3 scans: give 0 \.\. 3"):
            ScanFolderSource(dataset, start=start)
