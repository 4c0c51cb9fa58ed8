"""The store manifest: what geometry and cell format a chunk store was made with.

A chunk file records its resolution (in its header) but not its chunk size, and nothing in
the C++ layout records either for the store as a whole; reopening a store with another chunk
size silently loses voxels, and another resolution mixes two maps in one folder. The manifest
``<root>/rolling_bonxai_store.yaml`` (C++ Rolling-Bonxai ignores it) fixes that::

    # rolling-bonxai chunk store manifest (C++ Rolling-Bonxai ignores this file)
    format_version: 1
    resolution: 0.05
    chunk_size: 2.0
    voxels_per_chunk: 40
    cell_format: Bonxai::Occupancy::CellOcc,2,3
    created_ns: 1797130007221912289
    created_by: rolling-bonxai 0.1.0

This module is pure (text in, values out) so any store backend can reuse it: the file store
writes the text atomically and calls :meth:`StoreManifest.check` when it is opened.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Final

from rolling_bonxai._safe_yaml import dump_yaml, load_bounded_yaml, short_repr
from rolling_bonxai.errors import StorageError, StoreMismatchError
from rolling_bonxai.grid.bonxai_format import (
    CELL_TYPE_NAME,
    INNER_BITS,
    LEAF_BITS,
    MAX_RESOLUTION_M,
    MIN_RESOLUTION_M,
)

__all__ = [
    "CELL_FORMAT",
    "MANIFEST_FORMAT_VERSION",
    "MANIFEST_NAME",
    "StoreManifest",
    "header_resolution_matches",
]

log = logging.getLogger(__name__)

MANIFEST_NAME: Final = "rolling_bonxai_store.yaml"
"""File name of the manifest in the store's root."""
MANIFEST_FORMAT_VERSION: Final = 1
"""Version of the store layout this package writes (and the newest it reads)."""
CELL_FORMAT: Final = f"{CELL_TYPE_NAME},{INNER_BITS},{LEAF_BITS}"
"""The chunk files' cell type and bit counts, as in their header."""
MAX_MANIFEST_BYTES: Final = 4096

_HEADER_LINE: Final = (
    "# rolling-bonxai chunk store manifest (C++ Rolling-Bonxai ignores this file)\n"
)
_FIELDS: Final = (
    "format_version",
    "resolution",
    "chunk_size",
    "voxels_per_chunk",
    "cell_format",
    "created_ns",
    "created_by",
)


def _same_length(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-9, abs_tol=0.0)


def header_resolution_matches(header_resolution: float, resolution: float) -> bool:
    """Whether a chunk header's resolution (six decimals, C++ ``%lf``) is ``resolution``.

    Args:
        header_resolution: Parsed from a chunk file's header, metres.
        resolution: The resolution asked for, metres.

    Returns:
        True if ``resolution`` printed with six decimals gives the header's value.
    """
    return _same_length(float(f"{resolution:f}"), header_resolution)


@dataclass(frozen=True, slots=True)
class StoreManifest:
    """What a chunk store was made with.

    Attributes:
        resolution: Voxel edge, metres.
        chunk_size: Chunk edge, metres.
        voxels_per_chunk: Voxels along a chunk edge, round(chunk_size / resolution).
        cell_format: ``"Bonxai::Occupancy::CellOcc,2,3"`` (cell type, inner and leaf bits).
        format_version: Store layout version (:data:`MANIFEST_FORMAT_VERSION`).
        created_ns: When the store was created (or adopted), ns since the Unix epoch.
        created_by: Free text naming the writer, e.g. ``"rolling-bonxai 0.1.0"``.
    """

    resolution: float
    chunk_size: float
    voxels_per_chunk: int
    cell_format: str = CELL_FORMAT
    format_version: int = MANIFEST_FORMAT_VERSION
    created_ns: int = 0
    created_by: str = ""

    @classmethod
    def for_geometry(
        cls, resolution: float, chunk_size: float, *, created_ns: int, created_by: str
    ) -> StoreManifest:
        """A manifest for a new store with this geometry.

        Args:
            resolution: Voxel edge, metres.
            chunk_size: Chunk edge, metres (a whole number of voxels).
            created_ns: Wall clock, ns since the Unix epoch.
            created_by: Writer description.

        Returns:
            The manifest, ``voxels_per_chunk`` derived from the two lengths.
        """
        return cls(
            resolution=float(resolution),
            chunk_size=float(chunk_size),
            voxels_per_chunk=round(float(chunk_size) / float(resolution)),
            created_ns=int(created_ns),
            created_by=created_by,
        )

    def to_text(self) -> str:
        """The manifest file's content (YAML, one ``key: value`` per line)."""
        return _HEADER_LINE + dump_yaml({name: getattr(self, name) for name in _FIELDS})

    @classmethod
    def from_text(cls, text: str | bytes, *, source: str) -> StoreManifest:
        """Parse a manifest file (bounded: 4 kB, flat mapping, no aliases).

        Args:
            text: The file's content.
            source: The file's path, for messages.

        Returns:
            The manifest. Unknown keys are ignored (logged at debug level).

        Raises:
            StorageError: If the file is too large, not YAML, misses a key, has a value of
                the wrong type or out of range, or was written by a newer format version.
        """
        doc = load_bounded_yaml(
            text, source=source, error=StorageError, max_bytes=MAX_MANIFEST_BYTES, max_depth=3
        )
        what_to_do = (
            "restore it from a backup, or delete it to have it rebuilt from the chunk files "
            "and the parameters at the next open"
        )
        if not isinstance(doc, dict):
            raise StorageError(f"{source}: a store manifest must be a YAML mapping; {what_to_do}")
        missing = [name for name in _FIELDS if name not in doc]
        if missing:
            raise StorageError(f"{source}: manifest misses {', '.join(missing)}; {what_to_do}")
        extra = sorted(str(k) for k in doc if k not in _FIELDS)
        if extra:
            log.debug("%s: ignoring unknown manifest keys %s", source, extra)

        def get(name: str, kind: type) -> object:
            value = doc[name]
            ok = isinstance(value, kind) and not isinstance(value, bool)
            if kind is float and isinstance(value, int) and not isinstance(value, bool):
                value, ok = float(value), True
            if not ok:
                raise StorageError(
                    f"{source}: manifest key {name} = {short_repr(value)} must be a "
                    f"{kind.__name__}; {what_to_do}"
                )
            return value

        version = get("format_version", int)
        assert isinstance(version, int)
        if version > MANIFEST_FORMAT_VERSION or version < 1:
            raise StorageError(
                f"{source}: store format version {version} is not supported (this "
                f"rolling-bonxai reads versions 1 to {MANIFEST_FORMAT_VERSION}); upgrade "
                "rolling-bonxai or use another folder"
            )
        resolution, chunk_size = get("resolution", float), get("chunk_size", float)
        voxels, created_ns = get("voxels_per_chunk", int), get("created_ns", int)
        cell_format, created_by = get("cell_format", str), get("created_by", str)
        assert isinstance(resolution, float) and isinstance(chunk_size, float)
        assert isinstance(voxels, int) and isinstance(created_ns, int)
        assert isinstance(cell_format, str) and isinstance(created_by, str)
        if not MIN_RESOLUTION_M <= resolution <= MAX_RESOLUTION_M:
            raise StorageError(
                f"{source}: manifest resolution {resolution!r} m is outside "
                f"[{MIN_RESOLUTION_M}, {MAX_RESOLUTION_M}]; {what_to_do}"
            )
        if not (math.isfinite(chunk_size) and chunk_size > 0) or voxels < 1:
            raise StorageError(
                f"{source}: manifest chunk_size {chunk_size!r} m / voxels_per_chunk "
                f"{voxels} must be positive; {what_to_do}"
            )
        if voxels != round(chunk_size / resolution):
            raise StorageError(
                f"{source}: manifest voxels_per_chunk {voxels} does not equal chunk_size / "
                f"resolution = {chunk_size!r} / {resolution!r}; {what_to_do}"
            )
        return cls(
            resolution=resolution,
            chunk_size=chunk_size,
            voxels_per_chunk=voxels,
            cell_format=cell_format,
            format_version=version,
            created_ns=created_ns,
            created_by=created_by,
        )

    def check(self, resolution: float, chunk_size: float, *, store: str) -> None:
        """Refuse to use the store with another geometry or cell format.

        Args:
            resolution: The resolution asked for (``occupancy.resolution``), metres.
            chunk_size: The chunk size asked for (``rolling.coordinate_system.chunk_size``),
                metres.
            store: The store's name for messages (its root folder).

        Raises:
            StoreMismatchError: Naming the store's and the requested value of each field that
                differs, and what to do (a new folder, or the store's values).
        """
        problems: list[str] = []
        if not _same_length(self.resolution, resolution):
            problems.append(
                f"occupancy.resolution {resolution!r} m (the store has {self.resolution!r} m)"
            )
        if not _same_length(self.chunk_size, chunk_size):
            problems.append(
                f"rolling.coordinate_system.chunk_size {chunk_size!r} m (the store has "
                f"{self.chunk_size!r} m)"
            )
        if self.cell_format != CELL_FORMAT:
            problems.append(
                f"cell format {CELL_FORMAT!r} (the store has {short_repr(self.cell_format)})"
            )
        if problems:
            raise StoreMismatchError(
                f"chunk store {store} was made with resolution {self.resolution!r} m and "
                f"chunk size {self.chunk_size!r} m ({MANIFEST_NAME}), but this map asks for "
                f"{' and '.join(problems)}. Using it would lose voxels or mix two maps in one "
                "folder: choose a new folder for rolling.storage.full_save_folder_path, or set "
                "the parameters back to the store's values"
            )
