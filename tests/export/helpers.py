"""Test helpers for the export package: stores, C++-style folders and tiny PLY/PCD parsers.

The parsers are written here from the file format descriptions, independent of the code
under test, so a round trip proves what another tool would read.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rolling_bonxai.chunks.coordinates import ChunkCoordinateSystem
from rolling_bonxai.chunks.timestamp import ChunkTimestamp
from rolling_bonxai.grid.bonxai_format import DecodedCells, decode_cells, encode_cells
from rolling_bonxai.grid.occupancy import OccupancyMap
from rolling_bonxai.storage.filesystem import FileChunkStore
from rolling_bonxai.storage.timestamp_file import format_timestamp
from tests.conftest import ring_scan

Key = tuple[int, int, int]


def random_cells(n: int, span: int, seed: int = 0) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
    """``n`` unique voxels in [-span, span)^3 with log-odds in ±3.4e6 (some exactly 0)."""
    rng = np.random.default_rng(seed)
    vox: NDArray[np.int32] = np.unique(rng.integers(-span, span, (n, 3)).astype(np.int32), axis=0)
    lo = np.asarray(rng.integers(-3_400_000, 3_400_000, (vox.shape[0],)), dtype=np.int32)
    lo[::17] = 0  # cells at the threshold: unknown, never exported
    return vox, lo


def mapped_room(resolution: float = 0.1) -> OccupancyMap:
    """An OccupancyMap of a few ring scans from three positions (real inserts)."""
    m = OccupancyMap(resolution)
    for i, origin in enumerate(([0.0, 0.0, 0.0], [1.3, -0.4, 0.2], [-0.9, 1.1, -0.1])):
        o = np.array(origin)
        m.insert_point_cloud(ring_scan(o, 2.2, n=400, seed=i), o, 10.0)
    return m


def write_store(
    root: Path,
    voxels: NDArray[np.int32],
    logodds: NDArray[np.int32],
    *,
    resolution: float,
    chunk_size: float,
    manifest: bool = False,
) -> dict[Key, tuple[NDArray[np.int32], NDArray[np.int32]]]:
    """Split cells into their A6 chunks and write them with FileChunkStore (our store)."""
    cs = ChunkCoordinateSystem(resolution, chunk_size)
    keys = cs.chunk_from_voxel(voxels)
    out: dict[Key, tuple[NDArray[np.int32], NDArray[np.int32]]] = {}
    with open_store(root) as store:
        for k in np.unique(keys, axis=0):
            sel = np.all(keys == k, axis=1)
            key = (int(k[0]), int(k[1]), int(k[2]))
            store.write(key, encode_cells(voxels[sel], logodds[sel], resolution), now_ns=1_000)
            out[key] = (voxels[sel], logodds[sel])
    if manifest:
        write_manifest(root, resolution, chunk_size)
    return out


@contextmanager
def open_store(root: Path) -> Iterator[FileChunkStore]:
    """A writable FileChunkStore, closed afterwards when the store has ``close`` (its lock)."""
    store = FileChunkStore(root)
    try:
        yield store
    finally:
        close = getattr(store, "close", None)
        if callable(close):
            close()


def chunk_dirs(root: Path) -> list[Key]:
    """Keys of the chunk folders under ``root`` (``<x>_<y>_<z>/<x>_<y>_<z>.chunk``), sorted."""
    keys = []
    for child in root.iterdir():
        parts = child.name.split("_")
        if child.is_dir() and len(parts) == 3 and (child / f"{child.name}.chunk").is_file():
            keys.append((int(parts[0]), int(parts[1]), int(parts[2])))
    return sorted(keys)


def chunk_path(root: Path, key: Key) -> Path:
    """``<root>/<x>_<y>_<z>/<x>_<y>_<z>.chunk``."""
    name = f"{key[0]}_{key[1]}_{key[2]}"
    return root / name / f"{name}.chunk"


def read_chunks(root: Path) -> dict[Key, DecodedCells]:
    """Every chunk file of a folder, decoded (without the code under test)."""
    return {key: decode_cells(chunk_path(root, key).read_bytes()) for key in chunk_dirs(root)}


def write_manifest(root: Path, resolution: float, chunk_size: float) -> None:
    """A store manifest as the store writes it (the keys the export reads)."""
    (root / "rolling_bonxai_store.yaml").write_text(
        "format_version: 1\n"
        f"resolution: {resolution}\n"
        f"chunk_size: {chunk_size}\n"
        f"voxels_per_chunk: {round(chunk_size / resolution)}\n"
        "cell_format: Bonxai::Occupancy::CellOcc,2,3\n",
        encoding="ascii",
    )


def write_cpp_folder(
    root: Path, files: dict[Key, list[tuple[tuple[int, int, int], int]]], resolution: float
) -> None:
    """A folder as C++ Rolling-Bonxai writes it: chunk files + 4-line stamps, no integrity."""
    stamp = format_timestamp(ChunkTimestamp(5, 6, 7, 1))
    for key, cells in files.items():
        name = f"{key[0]}_{key[1]}_{key[2]}"
        folder = root / name
        folder.mkdir(parents=True)
        vox = np.array([c[0] for c in cells], dtype=np.int32).reshape(-1, 3)
        lo = np.array([c[1] for c in cells], dtype=np.int32)
        (folder / f"{name}.chunk").write_bytes(encode_cells(vox, lo, resolution))
        (folder / f"{name}.timestamp").write_bytes(stamp)


def snapshot(root: Path) -> dict[str, tuple[bytes, int]]:
    """Every file under ``root``: relative path -> (content, mtime_ns)."""
    return {
        str(p.relative_to(root)): (p.read_bytes(), p.stat().st_mtime_ns)
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


_PLY_TYPES = {"float": "<f4", "float32": "<f4", "uchar": "u1", "uint8": "u1", "double": "<f8"}


def read_ply(path: Path) -> tuple[list[str], NDArray[Any]]:
    """Parse a PLY file with one vertex element (binary_little_endian or ascii)."""
    blob = path.read_bytes()
    end = blob.index(b"end_header\n") + len(b"end_header\n")
    header = blob[:end].decode("ascii").splitlines()
    assert header[0] == "ply"
    fmt = header[1].split()[1]
    count = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
    props = [line.split() for line in header if line.startswith("property")]
    dtype = np.dtype([(p[2], _PLY_TYPES[p[1]]) for p in props])
    if fmt == "binary_little_endian":
        assert len(blob) - end == dtype.itemsize * count, "body size must match the header"
        return header, np.frombuffer(blob, dtype=dtype, count=count, offset=end)
    assert fmt == "ascii"
    rows = [line.split() for line in blob[end:].decode("ascii").splitlines() if line]
    assert len(rows) == count
    out = np.zeros(count, dtype=dtype)
    for j, name in enumerate(dtype.names or ()):
        out[name] = [r[j] for r in rows]
    return header, out


def read_pcd(path: Path) -> tuple[dict[str, list[str]], NDArray[Any]]:
    """Parse a PCD v0.7 file (binary or ascii, packed records)."""
    blob = path.read_bytes()
    fields: dict[str, list[str]] = {}
    pos = 0
    while True:
        nl = blob.index(b"\n", pos)
        line = blob[pos:nl].decode("ascii")
        pos = nl + 1
        if line.startswith("#"):
            continue
        key, *values = line.split()
        fields[key] = values
        if key == "DATA":
            break
    assert fields["VERSION"] == ["0.7"]
    types = {("F", "4"): "<f4", ("U", "1"): "u1"}
    dtype = np.dtype(
        [
            (name, types[(t, s)])
            for name, t, s in zip(fields["FIELDS"], fields["TYPE"], fields["SIZE"], strict=True)
        ]
    )
    count = int(fields["POINTS"][0])
    assert int(fields["WIDTH"][0]) * int(fields["HEIGHT"][0]) == count
    if fields["DATA"] == ["binary"]:
        assert len(blob) - pos == dtype.itemsize * count
        return fields, np.frombuffer(blob, dtype=dtype, count=count, offset=pos)
    rows = [line.split() for line in blob[pos:].decode("ascii").splitlines() if line]
    out = np.zeros(count, dtype=dtype)
    for j, name in enumerate(dtype.names or ()):
        out[name] = [r[j] for r in rows]
    return fields, out


def sorted_rows(a: NDArray[Any]) -> NDArray[Any]:
    """Rows of a 2-D array in lexicographic order."""
    return a[np.lexsort(a.T[::-1])]
