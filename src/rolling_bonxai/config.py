"""Parameters of the rolling map and its node, read from a ROS 2 parameters YAML file.

The tree mirrors the parameters declared by the original C++ node (SPEC C10.1)::

    rolling_bonxai_server_node:
      ros__parameters:
        frame_id, base_frame_id, topic_in
        occupancy:     resolution, occupancy_min_z, occupancy_max_z, occupancy_threshold
        sensor_model:  max_range, hit, miss, min, max
        rolling:
          coordinate_system:  chunk_size
          transition_manager: hysteresis_ratio
          loading_policy:     name, neighborhood.radius,
                              planar.{radius, z_min, z_max, use_relative},
                              temporal.{radius, age_weightage, max_age_s}
          storage:            full_save_folder_path, url (this port: a database store)
          asyncio:            enable_io, num_load_threads, num_save_threads,
                              max_save_backlog_mib (this port: the save backlog bound),
                              save_backlog_limit_mib (this port: where mapping waits),
                              idle_maintenance (this port: transition work between scans)
        server:        cleanup_interval_sec
        stats:         enable_stats, quick_stats, publish_occupied_voxels, publish_rate

Every section is a frozen, slotted dataclass that checks its own values in ``__post_init__``
and raises :class:`~rolling_bonxai.errors.ConfigError` naming the full dotted key, the value
and the allowed range. ``RollingParams()`` gives the defaults; :func:`load_params` reads a
file, :func:`params_from_dict` a ``ros__parameters`` mapping (nested, dotted or mixed), and
:func:`dump_params` writes a file that :func:`load_params` reads back to an equal object.

Defaults follow the original README's parameter tables (SPEC A12). Where the README and the
original's code disagree we take the README:

* ``topic_in`` ``"/points"`` and ``base_frame_id`` ``"base_footprint"`` (README = code; the
  shipped YAML has ZED values).
* ``sensor_model.max_range`` 30.0 and ``rolling.coordinate_system.chunk_size`` 5.0 (README =
  code; the shipped YAML has 10.0 and 2.0).
* ``rolling.loading_policy.planar.z_min`` **0** and ``z_max`` **2** (code: 1 and 3).
* ``rolling.loading_policy.planar.use_relative`` false (README = code; YAML: true).
* ``rolling.loading_policy.planar.radius`` 1 and ``temporal.radius`` 2: the README documents
  them, the code never declares them (all policies used ``neighborhood.radius``, D18); here
  each policy reads its own radius (SPEC A8).
* ``rolling.asyncio.enable_io`` **false** (code: true).
* ``server.cleanup_interval_sec`` 300.0 (README = code; YAML: 120.0).
* ``stats.publish_rate`` **3.0** Hz (code: 1.0).
* ``rolling.storage.full_save_folder_path`` ``""``; unlike the original (which then wrote chunk
  folders into the process's working directory, D17) an empty path with ``enable_io: true`` is
  a configuration error.

Value rules (stricter than the original, which validated almost nothing, D20):

* Floats must not be NaN; they must be finite except ``occupancy.occupancy_min_z`` /
  ``occupancy_max_z``, which may be ``-.inf`` / ``.inf`` (no height filter).
* Probabilities lie strictly inside (0, 1), also after rounding to float32 (the precision
  log-odds are computed in, SPEC A2); ``hit`` > 0.5 > ``miss``; ``min`` < ``max``; and
  ``min`` < ``occupancy_threshold`` < ``max`` (otherwise no cell could ever be occupied, or
  every cell would be).
* ``rolling.coordinate_system.chunk_size`` must hold a whole number of voxels:
  n = chunk_size / resolution within 1e-6 of an integer ≥ 1 (SPEC A6); the error names both
  keys and the nearest valid chunk sizes.
* ``hysteresis_ratio`` in [0.01, 1.0] (the original clamped silently; we reject).
* Every parameter has a range that fits memory and int32/int64 arithmetic (:data:`LIMITS`):
  ``resolution`` in [1e-4, 1e4] m, ``chunk_size`` and ``max_range`` in (0, 1e4] m, and
  n = chunk_size / resolution ≤ 1290 (n^3 voxels fit int32 indexing).
* Radii are ints in [0, 16] (the window holds (2r+1)^3 chunks: 35,937 at r = 16); with
  ``use_relative`` the planar ``z_min``/``z_max`` are in [0, 16], without it
  ``z_min`` ≤ ``z_max``, both within ±1e6 and at most 32 apart; ``age_weightage`` in [0, 1];
  ``max_age_s`` an int in [1, 1e9].
* Thread counts in [1, 64]; ``publish_rate`` and ``cleanup_interval_sec`` > 0;
  ``occupancy_min_z`` ≤ ``occupancy_max_z``; ``frame_id`` and ``topic_in`` non-empty.
* ``rolling.loading_policy.name`` is one of ``neighbourhood``, ``neighborhood`` (the shipped
  YAML's spelling), ``planar``, ``temporal`` (exact, case-sensitive).

Type rules (applied by the dataclasses themselves, so direct construction,
:func:`params_from_dict` and :meth:`RollingParams.with_overrides` all behave the same):

* A float parameter accepts an int (ROS YAML files often write ``300`` for a double; real ROS 2
  would reject that, we convert it to float).
* An int parameter accepts a float only if it is integral (``2.0`` → ``2``); ``2.5`` is an
  error.
* A bool parameter accepts only a bool (YAML ``true``/``false``); ``0``/``1`` and strings are
  errors, and a bool is never accepted as a number.
* A string parameter accepts only a string; a quoted number such as ``"0.05"`` is not a number.

File rules (:func:`load_params`): the file is read with the bounded YAML reader
(``rolling_bonxai._safe_yaml``): at most 64 kB, 12 levels and 4000 values, no aliases, anchors,
tags or repeated keys, and only plain decimal numbers are numbers (YAML 1.1's ``1:30``,
``0o17``, ``0x1F``, ``1_000`` and dates stay strings, which a numeric parameter refuses). The
top level holds one or more of the node keys
``rolling_bonxai_server_node`` (the launch file's name), ``rolling_bonxai_server`` (the
standalone executable's name, D19) and ``/**``, optionally with a leading ``/``; each holds only
``ros__parameters``. When several are present they are merged like ROS 2 does: ``/**`` first,
then the node names, later entries overriding earlier ones. Any other top-level key is an
error, as is any unknown parameter key (with the closest valid key suggested). A section
written with no value (``stats:``) counts as empty; missing keys take their defaults.
"""

from __future__ import annotations

import dataclasses
import difflib
import logging
import math
import numbers
import struct
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, TypeVar, get_type_hints

from rolling_bonxai._safe_yaml import dump_yaml, load_bounded_yaml, short_repr
from rolling_bonxai.errors import ConfigError
from rolling_bonxai.grid.bonxai_format import MAX_RESOLUTION_M, MIN_RESOLUTION_M

__all__ = [
    "LIMITS",
    "NODE_KEYS",
    "NODE_NAME",
    "PARAMETER_KEYS",
    "POLICY_NAMES",
    "AsyncIOParams",
    "CoordinateSystemParams",
    "LoadingPolicyParams",
    "NeighborhoodParams",
    "OccupancyParams",
    "PlanarParams",
    "RollingParams",
    "RollingSectionParams",
    "SensorModelParams",
    "ServerParams",
    "StatsParams",
    "StorageParams",
    "TemporalParams",
    "TransitionManagerParams",
    "dump_params",
    "load_params",
    "params_from_dict",
    "params_to_dict",
]

log = logging.getLogger(__name__)

NODE_NAME = "rolling_bonxai_server_node"
"""The node key :func:`dump_params` writes (the name the original's launch file gives)."""

NODE_KEYS: tuple[str, ...] = ("/**", "rolling_bonxai_server", NODE_NAME)
"""Top-level keys :func:`load_params` accepts, in merge order (a leading ``/`` is allowed)."""

POLICY_NAMES: tuple[str, ...] = ("neighbourhood", "neighborhood", "planar", "temporal")
"""Valid values of ``rolling.loading_policy.name``."""

_CHUNK_TOLERANCE = 1e-6
"""How close chunk_size / resolution must be to an integer (SPEC A6)."""

MAX_PARAMS_FILE_BYTES = 64 * 1024
"""Larger parameter files are refused before parsing (the original's file is 1.5 kB)."""
_MAX_PARAMS_DEPTH = 12  # node / ros__parameters / rolling / loading_policy / planar / radius
_MAX_PARAMS_NODES = 4000

MAX_RADIUS_CHUNKS = 16
"""Largest loading-policy radius: the window is (2r+1)^3 = 35,937 chunks at r = 16, each
evaluated by the policy at every transition and each a dictionary entry; r = 1000 would be
8e9 chunks and exhaust memory."""
MAX_Z_SPAN_CHUNKS = 2 * MAX_RADIUS_CHUNKS
"""Largest planar z band (z_max - z_min, chunks), the same bound as a window's height."""
MAX_CHUNK_Z = 1_000_000
"""Largest absolute planar z_min / z_max (chunk index)."""
MAX_VOXELS_PER_CHUNK_EDGE = 1290
"""Largest n = chunk_size / resolution: n^3 = 2.15e9 voxels still fits int32 indexing."""
MAX_CHUNK_SIZE_M = 1e4
"""Largest chunk edge, metres."""
MAX_RANGE_M = 1e4
"""Largest sensor range, metres."""
MAX_THREADS = 64
"""Most load or save worker threads."""
MAX_SAVE_BACKLOG_MIB = 65_536
"""Largest bound of the snapshots waiting for the disk, MiB (64 GiB)."""
MAX_AGE_S = 10**9
"""Largest temporal max_age_s (about 31 years; in ns it still fits int64)."""
MAX_Z_M = 1e7
"""Largest finite |occupancy_min_z| / |occupancy_max_z|, metres."""

LIMITS: dict[str, tuple[float, float]] = {
    "occupancy.resolution": (MIN_RESOLUTION_M, MAX_RESOLUTION_M),
    "sensor_model.max_range": (0.0, MAX_RANGE_M),
    "rolling.coordinate_system.chunk_size": (0.0, MAX_CHUNK_SIZE_M),
    "rolling.loading_policy.neighborhood.radius": (0, MAX_RADIUS_CHUNKS),
    "rolling.loading_policy.planar.radius": (0, MAX_RADIUS_CHUNKS),
    "rolling.loading_policy.temporal.radius": (0, MAX_RADIUS_CHUNKS),
    "rolling.loading_policy.temporal.max_age_s": (1, MAX_AGE_S),
    "rolling.asyncio.num_load_threads": (1, MAX_THREADS),
    "rolling.asyncio.num_save_threads": (1, MAX_THREADS),
    "rolling.asyncio.max_save_backlog_mib": (0, MAX_SAVE_BACKLOG_MIB),
    "rolling.asyncio.save_backlog_limit_mib": (0, MAX_SAVE_BACKLOG_MIB),
}
"""Ranges of the bounded parameters, by dotted key (documentation and tests; the sections
check them). Beyond these, n = chunk_size / resolution is at most
``MAX_VOXELS_PER_CHUNK_EDGE`` and planar z values are bounded by ``MAX_CHUNK_Z`` and
``MAX_Z_SPAN_CHUNKS``."""


# --------------------------------------------------------------------------------------------
# value checks


def _fail(key: str, value: object, allowed: str) -> ConfigError:
    """Build the standard error for a value out of range."""
    return ConfigError(f"{key} = {short_repr(value)} is invalid: {allowed}")


def _type_name(value: object) -> str:
    if value is None:
        return "null"
    if isinstance(value, Mapping):
        return "mapping"
    if isinstance(value, list | tuple):
        return "list"
    return type(value).__name__


def _coerce(key: str, value: object, expected: type) -> object:
    """Check ``value`` against the parameter type ``expected`` and convert what we accept.

    Args:
        key: Full dotted key, for the message.
        value: The value as given.
        expected: One of ``float``, ``int``, ``bool``, ``str``.

    Returns:
        The value converted to ``expected``.

    Raises:
        ConfigError: If the value has the wrong type.
    """

    def wrong(what: str) -> ConfigError:
        hint = ""
        if isinstance(value, str) and expected in (int, float):
            hint = (
                "; write a plain decimal number (YAML 1.1 forms such as 1:30, 0o17, 0x1F or "
                "1_000 are not numbers here)"
            )
        return ConfigError(
            f"{key}: expected {what}, got {short_repr(value)} ({_type_name(value)}){hint}",
        )

    if expected is bool:
        if isinstance(value, bool):
            return value
        raise wrong("a bool (YAML true/false)")
    if expected is str:
        if isinstance(value, str):
            return value
        raise wrong("a string")
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise wrong("an int" if expected is int else "a float")
    if isinstance(value, numbers.Integral):
        if expected is int:
            return int(value)
        try:
            return float(value)
        except OverflowError:
            raise wrong("a float within the float64 range") from None
    as_float = float(value)
    if expected is float:
        return as_float
    if math.isfinite(as_float) and as_float.is_integer():
        return int(as_float)
    raise wrong("an int (a float is accepted only if it is integral)")


def _float32(value: float) -> float:
    """Round a float to float32 precision, as the log-odds conversion does (SPEC A2)."""
    return float(struct.unpack("<f", struct.pack("<f", value))[0])


def _check_finite(key: str, value: float) -> None:
    if not math.isfinite(value):
        raise _fail(key, value, "must be a finite number")


def _check_positive(key: str, value: float, why: str = "", high: float | None = None) -> None:
    _check_finite(key, value)
    if value <= 0.0 or (high is not None and value > high):
        allowed = f"must be > 0{why}" if high is None else f"must be in (0, {high:g}]{why}"
        raise _fail(key, value, allowed)


def _check_between(key: str, value: float, low: float, high: float, why: str = "") -> None:
    _check_finite(key, value)
    if not low <= value <= high:
        raise _fail(key, value, f"must be in [{low:g}, {high:g}]{why}")


def _check_probability(key: str, value: float) -> None:
    if not (0.0 < value < 1.0) or not (0.0 < _float32(value) < 1.0):
        raise _fail(key, value, "must be a probability strictly inside (0, 1)")


def _check_at_least(key: str, value: int, low: int, why: str = "") -> None:
    if value < low:
        raise _fail(key, value, f"must be an integer >= {low}{why}")


_RADIUS_WHY = (
    " (chunks; the window holds (2r+1)^3 chunks, 35,937 at r = 16, and larger windows "
    "exhaust memory)"
)


def _check_int_range(key: str, value: int, low: int, high: int, why: str = "") -> None:
    if not low <= value <= high:
        raise _fail(key, value, f"must be an integer in [{low}, {high}]{why}")


class _Section:
    """Mixin: type checking and coercion of a section's fields in ``__post_init__``.

    Subclasses are frozen dataclasses with a ``_PREFIX`` class variable holding their dotted
    position in the tree ("" for the root).
    """

    __slots__ = ()
    _PREFIX: ClassVar[str] = ""

    @classmethod
    def _key(cls, name: str) -> str:
        return f"{cls._PREFIX}.{name}" if cls._PREFIX else name

    def _check_types(self) -> None:
        hints = _hints(type(self))
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            expected = hints[f.name]
            value = getattr(self, f.name)
            key = self._key(f.name)
            if isinstance(expected, type) and issubclass(expected, _Section):
                if not isinstance(value, expected):
                    raise ConfigError(
                        f"{key}: expected a section ({expected.__name__}), got {short_repr(value)}"
                    )
                continue
            coerced = _coerce(key, value, expected)
            if coerced is not value:
                object.__setattr__(self, f.name, coerced)
            if isinstance(coerced, float) and math.isnan(coerced):
                raise _fail(key, coerced, "must be a number, not NaN")


_S = TypeVar("_S", bound=_Section)

_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    """Resolved field annotations of a section class (cached)."""
    hints = _HINTS.get(cls)
    if hints is None:
        hints = get_type_hints(cls)
        _HINTS[cls] = hints
    return hints


# --------------------------------------------------------------------------------------------
# sections


@dataclass(frozen=True, slots=True)
class OccupancyParams(_Section):
    """``occupancy.*``: voxel size, height filter and occupancy threshold.

    Attributes:
        resolution: Voxel side length in metres, > 0.
        occupancy_min_z: Map-frame points with z below this (metres) are discarded.
        occupancy_max_z: Map-frame points with z above this (metres) are discarded.
        occupancy_threshold: Probability separating free from occupied, in (0, 1).
    """

    _PREFIX: ClassVar[str] = "occupancy"

    resolution: float = 0.05
    occupancy_min_z: float = -100.0
    occupancy_max_z: float = 100.0
    occupancy_threshold: float = 0.5

    def __post_init__(self) -> None:
        self._check_types()
        _check_between(
            self._key("resolution"), self.resolution, MIN_RESOLUTION_M, MAX_RESOLUTION_M, " (m)"
        )
        for name in ("occupancy_min_z", "occupancy_max_z"):
            value = getattr(self, name)
            if math.isfinite(value) and abs(value) > MAX_Z_M:
                raise _fail(
                    self._key(name), value, f"must be in [-{MAX_Z_M:g}, {MAX_Z_M:g}] m or +-.inf"
                )
        _check_probability(self._key("occupancy_threshold"), self.occupancy_threshold)
        if self.occupancy_min_z > self.occupancy_max_z:
            raise ConfigError(
                f"{self._key('occupancy_min_z')} = {self.occupancy_min_z!r} is invalid: must be "
                f"<= {self._key('occupancy_max_z')} = {self.occupancy_max_z!r}"
            )


@dataclass(frozen=True, slots=True)
class SensorModelParams(_Section):
    """``sensor_model.*``: range limit and the Bayesian update probabilities.

    Attributes:
        max_range: Metres; farther points are clipped to this range and count as misses.
        hit: Occupancy probability given a return, in (0.5, 1).
        miss: Occupancy probability given a pass-through, in (0, 0.5).
        min: Lower clamp probability, in (0, 1).
        max: Upper clamp probability, in (0, 1), > ``min``.
    """

    _PREFIX: ClassVar[str] = "sensor_model"

    max_range: float = 30.0
    hit: float = 0.7
    miss: float = 0.4
    min: float = 0.12
    max: float = 0.97

    def __post_init__(self) -> None:
        self._check_types()
        _check_positive(self._key("max_range"), self.max_range, " (metres)", MAX_RANGE_M)
        for name in ("hit", "miss", "min", "max"):
            _check_probability(self._key(name), getattr(self, name))
        if self.hit <= 0.5:
            raise _fail(
                self._key("hit"),
                self.hit,
                "must be inside (0.5, 1): a hit probability <= 0.5 would make returns "
                "clear cells instead of marking them occupied",
            )
        if self.miss >= 0.5:
            raise _fail(
                self._key("miss"),
                self.miss,
                "must be inside (0, 0.5): a miss probability >= 0.5 would make rays "
                "mark free space as occupied",
            )
        if self.min >= self.max:
            raise ConfigError(
                f"{self._key('min')} = {self.min!r} is invalid: the lower clamp must be < "
                f"{self._key('max')} = {self.max!r}"
            )


@dataclass(frozen=True, slots=True)
class CoordinateSystemParams(_Section):
    """``rolling.coordinate_system.*``.

    Attributes:
        chunk_size: Side length of a cubic chunk in metres; a whole number of voxels.
    """

    _PREFIX: ClassVar[str] = "rolling.coordinate_system"

    chunk_size: float = 5.0

    def __post_init__(self) -> None:
        self._check_types()
        _check_positive(self._key("chunk_size"), self.chunk_size, " (metres)", MAX_CHUNK_SIZE_M)


@dataclass(frozen=True, slots=True)
class TransitionManagerParams(_Section):
    """``rolling.transition_manager.*``.

    Attributes:
        hysteresis_ratio: Fraction of ``chunk_size`` the robot must penetrate into a new chunk
            before a transition is confirmed, in [0.01, 1.0].
    """

    _PREFIX: ClassVar[str] = "rolling.transition_manager"

    hysteresis_ratio: float = 0.2

    def __post_init__(self) -> None:
        self._check_types()
        key = self._key("hysteresis_ratio")
        _check_finite(key, self.hysteresis_ratio)
        if not (0.01 <= self.hysteresis_ratio <= 1.0):
            raise _fail(key, self.hysteresis_ratio, "must be in [0.01, 1.0]")


@dataclass(frozen=True, slots=True)
class NeighborhoodParams(_Section):
    """``rolling.loading_policy.neighborhood.*``.

    Attributes:
        radius: Chebyshev radius in chunks, >= 0.
    """

    _PREFIX: ClassVar[str] = "rolling.loading_policy.neighborhood"

    radius: int = 2

    def __post_init__(self) -> None:
        self._check_types()
        _check_int_range(self._key("radius"), self.radius, 0, MAX_RADIUS_CHUNKS, _RADIUS_WHY)


@dataclass(frozen=True, slots=True)
class PlanarParams(_Section):
    """``rolling.loading_policy.planar.*``.

    Attributes:
        radius: Horizontal (x, y) Chebyshev radius in chunks, >= 0.
        z_min: Lowest chunk z kept (absolute), or chunks below the robot's (relative, >= 0).
        z_max: Highest chunk z kept (absolute), or chunks above the robot's (relative, >= 0).
        use_relative: Whether ``z_min``/``z_max`` are offsets from the robot's chunk z.
    """

    _PREFIX: ClassVar[str] = "rolling.loading_policy.planar"

    radius: int = 1
    z_min: int = 0
    z_max: int = 2
    use_relative: bool = False

    def __post_init__(self) -> None:
        self._check_types()
        _check_int_range(self._key("radius"), self.radius, 0, MAX_RADIUS_CHUNKS, _RADIUS_WHY)
        if self.use_relative:
            why = f" (chunks; with {self._key('use_relative')} true it is an offset)"
            _check_int_range(self._key("z_min"), self.z_min, 0, MAX_RADIUS_CHUNKS, why)
            _check_int_range(self._key("z_max"), self.z_max, 0, MAX_RADIUS_CHUNKS, why)
        else:
            for name in ("z_min", "z_max"):
                _check_int_range(
                    self._key(name), getattr(self, name), -MAX_CHUNK_Z, MAX_CHUNK_Z, " (chunk z)"
                )
            if self.z_min > self.z_max:
                raise ConfigError(
                    f"{self._key('z_min')} = {self.z_min!r} is invalid: with "
                    f"{self._key('use_relative')} false it must be <= {self._key('z_max')} = "
                    f"{self.z_max!r} (absolute chunk z range)"
                )
            if self.z_max - self.z_min > MAX_Z_SPAN_CHUNKS:
                raise ConfigError(
                    f"{self._key('z_min')} = {self.z_min} and {self._key('z_max')} = "
                    f"{self.z_max} are invalid: the band may span at most {MAX_Z_SPAN_CHUNKS} "
                    "chunks"
                )


@dataclass(frozen=True, slots=True)
class TemporalParams(_Section):
    """``rolling.loading_policy.temporal.*``.

    Attributes:
        radius: Chebyshev radius in chunks, >= 0.
        age_weightage: Blend between distance (0) and freshness (1) priority, in [0, 1].
        max_age_s: Chunks last modified longer ago than this (seconds) are stale, > 0.
    """

    _PREFIX: ClassVar[str] = "rolling.loading_policy.temporal"

    radius: int = 2
    age_weightage: float = 0.3
    max_age_s: int = 300

    def __post_init__(self) -> None:
        self._check_types()
        _check_int_range(self._key("radius"), self.radius, 0, MAX_RADIUS_CHUNKS, _RADIUS_WHY)
        key = self._key("age_weightage")
        _check_finite(key, self.age_weightage)
        if not (0.0 <= self.age_weightage <= 1.0):
            raise _fail(key, self.age_weightage, "must be in [0.0, 1.0]")
        _check_int_range(self._key("max_age_s"), self.max_age_s, 1, MAX_AGE_S, " (seconds)")


@dataclass(frozen=True, slots=True)
class LoadingPolicyParams(_Section):
    """``rolling.loading_policy.*``: which policy runs, and each policy's own settings.

    Attributes:
        name: One of :data:`POLICY_NAMES`.
        neighborhood: Settings of the neighbourhood policy.
        planar: Settings of the planar policy.
        temporal: Settings of the temporal policy.
    """

    _PREFIX: ClassVar[str] = "rolling.loading_policy"

    name: str = "neighbourhood"
    neighborhood: NeighborhoodParams = field(default_factory=NeighborhoodParams)
    planar: PlanarParams = field(default_factory=PlanarParams)
    temporal: TemporalParams = field(default_factory=TemporalParams)

    def __post_init__(self) -> None:
        self._check_types()
        if self.name not in POLICY_NAMES:
            valid = ", ".join(repr(n) for n in POLICY_NAMES)
            raise _fail(self._key("name"), self.name, f"must be one of {valid}")

    @property
    def canonical_name(self) -> str:
        """``"neighbourhood"`` (for either spelling), ``"planar"`` or ``"temporal"``."""
        return "neighbourhood" if self.name == "neighborhood" else self.name

    @property
    def radius(self) -> int:
        """The radius of the selected policy (each policy reads its own, SPEC A8)."""
        if self.canonical_name == "planar":
            return self.planar.radius
        if self.canonical_name == "temporal":
            return self.temporal.radius
        return self.neighborhood.radius


@dataclass(frozen=True, slots=True)
class StorageParams(_Section):
    """``rolling.storage.*``.

    Attributes:
        full_save_folder_path: Folder holding the chunk folders; required when I/O is on
            and ``url`` is empty.
        url: Where chunks go instead of the folder: ``postgresql://user@host:port/db?map=name``
            (a database several robots share, extra ``pg``) or ``file:///path``; empty = the
            folder ``full_save_folder_path``. Never put a password here: libpq reads it from
            ``PGPASSWORD``, ``~/.pgpass`` / ``PGPASSFILE`` or a service file.
    """

    _PREFIX: ClassVar[str] = "rolling.storage"

    full_save_folder_path: str = ""
    url: str = ""

    def __post_init__(self) -> None:
        self._check_types()
        url = self.url.strip()
        if not url:
            return
        scheme, sep, _ = url.partition("://")
        if not sep or scheme.lower() not in ("postgresql", "postgres", "file"):
            raise ConfigError(
                f"{self._key('url')} = {short_repr(self.url)} is not a store URL: use "
                "postgresql://user@host:port/db?map=name, file:///path, or leave it empty to "
                f"use {self._key('full_save_folder_path')}"
            )
        if scheme.lower() != "file":
            from urllib.parse import urlsplit

            if urlsplit(url).password is not None:
                raise ConfigError(
                    f"{self._key('url')} holds a password: remove it and put it in "
                    "PGPASSWORD, ~/.pgpass (PGPASSFILE) or a pg_service.conf entry instead"
                )

    @property
    def target(self) -> str:
        """The store to open: ``url`` if set, else ``full_save_folder_path``."""
        return self.url.strip() or self.full_save_folder_path


@dataclass(frozen=True, slots=True)
class AsyncIOParams(_Section):
    """``rolling.asyncio.*``.

    Attributes:
        enable_io: Save evicted chunks to disk and load them back; false = forgetful window.
        num_load_threads: Load workers, >= 1.
        num_save_threads: Save workers, >= 1. They run at the lowest CPU priority (nice 19).
        max_save_backlog_mib: MiB of snapshots waiting for the disk beyond which one more
            saver at nice 5 writes the oldest ones, until the backlog is back under it; in
            [0, 65536] (this port; 0: it helps whenever anything waits). It bounds the
            memory of saves when mapping keeps every core busy.
        save_backlog_limit_mib: MiB of snapshots waiting for the disk beyond which the
            mapping waits for saves to finish: the hard bound of their memory when the disk
            is slower than the evictions (this port; in [0, 65536], default 256; taken as
            ``max_save_backlog_mib`` where lower). Failed saves held for a retry do not
            count, and a disk on which no save finishes for a while is not waited for.
        idle_maintenance: Do the pending transition work (take deactivated chunks out of
            memory, merge finished loads) on a background thread between scans, one chunk
            at a time, so the next scan finds little left (this port; default true). Off:
            only each scan's own share is done, inside the scan. Never used in
            deterministic (offline) runs.
    """

    _PREFIX: ClassVar[str] = "rolling.asyncio"

    enable_io: bool = False
    num_load_threads: int = 3
    num_save_threads: int = 1
    max_save_backlog_mib: int = 64
    save_backlog_limit_mib: int = 256
    idle_maintenance: bool = True

    def __post_init__(self) -> None:
        self._check_types()
        _check_int_range(
            self._key("num_load_threads"),
            self.num_load_threads,
            1,
            MAX_THREADS,
            " (with no load thread no load would ever finish)",
        )
        _check_int_range(
            self._key("num_save_threads"),
            self.num_save_threads,
            1,
            MAX_THREADS,
            " (with no save thread no save would ever finish)",
        )
        _check_int_range(
            self._key("max_save_backlog_mib"),
            self.max_save_backlog_mib,
            0,
            MAX_SAVE_BACKLOG_MIB,
            " (MiB of snapshots waiting for the disk before a saver at normal priority helps; "
            "the default 64 suits most robots, lower it to bound memory more tightly)",
        )
        _check_int_range(
            self._key("save_backlog_limit_mib"),
            self.save_backlog_limit_mib,
            0,
            MAX_SAVE_BACKLOG_MIB,
            " (MiB of snapshots waiting for the disk before mapping waits for it; the default "
            "256 lets bursts of evictions pass, lower it to bound memory more tightly)",
        )

    @property
    def max_save_backlog_bytes(self) -> int:
        """``max_save_backlog_mib`` in bytes."""
        return self.max_save_backlog_mib * 2**20

    @property
    def save_backlog_limit_bytes(self) -> int:
        """``save_backlog_limit_mib`` in bytes, or ``max_save_backlog_mib``'s if that is higher.

        Mapping waits only once the urgent saver could not keep the lower bound.
        """
        return max(self.save_backlog_limit_mib, self.max_save_backlog_mib) * 2**20


@dataclass(frozen=True, slots=True)
class RollingSectionParams(_Section):
    """``rolling.*``: the chunking engine.

    Attributes:
        coordinate_system: Chunk geometry.
        transition_manager: Hysteresis of chunk transitions.
        loading_policy: Which chunks stay loaded.
        storage: Where chunks go on disk.
        asyncio: Disk I/O switch and worker counts.
    """

    _PREFIX: ClassVar[str] = "rolling"

    coordinate_system: CoordinateSystemParams = field(default_factory=CoordinateSystemParams)
    transition_manager: TransitionManagerParams = field(default_factory=TransitionManagerParams)
    loading_policy: LoadingPolicyParams = field(default_factory=LoadingPolicyParams)
    storage: StorageParams = field(default_factory=StorageParams)
    asyncio: AsyncIOParams = field(default_factory=AsyncIOParams)

    def __post_init__(self) -> None:
        self._check_types()
        if self.asyncio.enable_io and not self.storage.target.strip():
            raise ConfigError(
                f"{AsyncIOParams._PREFIX}.enable_io is true but "
                f"{StorageParams._PREFIX}.full_save_folder_path is empty: set "
                f"rolling.storage.full_save_folder_path to the folder where chunks are saved, or "
                f"rolling.storage.url to a database "
                f"(or set rolling.asyncio.enable_io to false for an in-memory sliding map)"
            )


@dataclass(frozen=True, slots=True)
class ServerParams(_Section):
    """``server.*``.

    Attributes:
        cleanup_interval_sec: Seconds between memory clean-ups offered, > 0 (kept for the
            original's parameter tree; clean-up is triggered by a service call).
    """

    _PREFIX: ClassVar[str] = "server"

    cleanup_interval_sec: float = 300.0

    def __post_init__(self) -> None:
        self._check_types()
        _check_positive(self._key("cleanup_interval_sec"), self.cleanup_interval_sec, " (s)")


@dataclass(frozen=True, slots=True)
class StatsParams(_Section):
    """``stats.*``: statistics and occupied-voxel publishing.

    Attributes:
        enable_stats: Publish statistics.
        quick_stats: Only cheap statistics (false: full per-cell statistics).
        publish_occupied_voxels: Publish the occupied voxels as a point cloud.
        publish_rate: Statistics rate in Hz, > 0.
    """

    _PREFIX: ClassVar[str] = "stats"

    enable_stats: bool = True
    quick_stats: bool = True
    publish_occupied_voxels: bool = True
    publish_rate: float = 3.0

    def __post_init__(self) -> None:
        self._check_types()
        _check_positive(self._key("publish_rate"), self.publish_rate, " (Hz)")


def _nearest_chunk_sizes(resolution: float, n: float) -> str:
    if not math.isfinite(n):
        return "none (resolution too small)"
    sizes = sorted({max(1, math.floor(n)), max(1, math.ceil(n))})
    return " or ".join(f"{k * resolution:.10g}" for k in sizes)


@dataclass(frozen=True, slots=True)
class RollingParams(_Section):
    """All parameters of the rolling map and its node (the ``ros__parameters`` tree).

    ``RollingParams()`` holds the defaults of the original README's tables.

    Attributes:
        frame_id: Global fixed frame all map data is stored in; non-empty.
        base_frame_id: Robot base frame (declared by the original, unused).
        topic_in: ``sensor_msgs/PointCloud2`` input topic; non-empty.
        occupancy: ``occupancy.*``.
        sensor_model: ``sensor_model.*``.
        rolling: ``rolling.*``.
        server: ``server.*``.
        stats: ``stats.*``.
    """

    _PREFIX: ClassVar[str] = ""

    frame_id: str = "map"
    base_frame_id: str = "base_footprint"
    topic_in: str = "/points"
    occupancy: OccupancyParams = field(default_factory=OccupancyParams)
    sensor_model: SensorModelParams = field(default_factory=SensorModelParams)
    rolling: RollingSectionParams = field(default_factory=RollingSectionParams)
    server: ServerParams = field(default_factory=ServerParams)
    stats: StatsParams = field(default_factory=StatsParams)

    def __post_init__(self) -> None:
        self._check_types()
        for name in ("frame_id", "topic_in"):
            if not getattr(self, name).strip():
                raise _fail(name, getattr(self, name), "must be a non-empty string")
        occupancy, sensor = self.occupancy, self.sensor_model
        threshold = occupancy.occupancy_threshold
        if not (sensor.min < threshold < sensor.max):
            raise ConfigError(
                f"occupancy.occupancy_threshold = {threshold!r} is invalid: must lie strictly "
                f"between sensor_model.min = {sensor.min!r} and sensor_model.max = "
                f"{sensor.max!r} (otherwise no cell could be occupied, or every cell would be)"
            )
        resolution = occupancy.resolution
        chunk_size = self.rolling.coordinate_system.chunk_size
        n = chunk_size / resolution
        if math.isfinite(n) and round(n) > MAX_VOXELS_PER_CHUNK_EDGE:
            raise ConfigError(
                f"rolling.coordinate_system.chunk_size = {chunk_size!r} is invalid with "
                f"occupancy.resolution = {resolution!r}: a chunk would be {round(n)} voxels "
                f"wide, more than the {MAX_VOXELS_PER_CHUNK_EDGE} allowed (n^3 voxels must fit "
                f"int32 indexing); use chunk_size <= "
                f"{MAX_VOXELS_PER_CHUNK_EDGE * resolution:.10g} or a coarser resolution"
            )
        if not math.isfinite(n) or round(n) < 1 or abs(n - round(n)) > _CHUNK_TOLERANCE:
            raise ConfigError(
                f"rolling.coordinate_system.chunk_size = {chunk_size!r} is invalid: it must be "
                f"a whole number of voxels of occupancy.resolution = {resolution!r} "
                f"(chunk_size / resolution = {n:.9g}); nearest valid chunk sizes: "
                f"{_nearest_chunk_sizes(resolution, n)}"
            )

    @property
    def voxels_per_chunk(self) -> int:
        """Voxels along one chunk edge, n = chunk_size / resolution (a whole number)."""
        return round(self.rolling.coordinate_system.chunk_size / self.occupancy.resolution)

    def flat_items(self) -> dict[str, object]:
        """Every parameter by its dotted key, in declaration order.

        Returns:
            ``{"frame_id": "map", ..., "occupancy.resolution": 0.05, ...}``.
        """
        return dict(_walk(self))

    def with_overrides(self, **dotted: object) -> RollingParams:
        """Return a copy with some parameters replaced, validated like a loaded file.

        Args:
            **dotted: New values by dotted key, e.g.
                ``**{"rolling.storage.full_save_folder_path": "/tmp/x"}``.

        Returns:
            The new parameters.

        Raises:
            ConfigError: If a key is unknown or a value is invalid.
        """
        flat = self.flat_items()
        for key, value in dotted.items():
            if key not in flat:
                raise _unknown_key(key)
            flat[key] = value
        return params_from_dict(flat)


def _walk(section: _Section) -> Iterator[tuple[str, object]]:
    for f in dataclasses.fields(section):  # type: ignore[arg-type]
        value = getattr(section, f.name)
        if isinstance(value, _Section):
            yield from _walk(value)
        else:
            yield section._key(f.name), value


PARAMETER_KEYS: tuple[str, ...] = tuple(RollingParams().flat_items())
"""Every valid dotted parameter key, in declaration order."""

_SECTION_KEYS: frozenset[str] = frozenset(
    ".".join(key.split(".")[:i]) for key in PARAMETER_KEYS for i in range(1, key.count(".") + 1)
)


def _unknown_key(key: str) -> ConfigError:
    """The error for an unknown dotted key, suggesting the closest parameter or section."""
    sections = sorted(k for k in _SECTION_KEYS if not key.startswith(f"{k}."))
    candidates = [*PARAMETER_KEYS, *sections]
    probe = key[:200]
    close = difflib.get_close_matches(probe, candidates, n=1, cutoff=0.6)
    if not close:
        # A misspelt last component under a valid section: compare the last parts only.
        parent, _, leaf = probe.rpartition(".")
        leaves = [k.rpartition(".")[2] for k in candidates if k.rpartition(".")[0] == parent]
        match = difflib.get_close_matches(leaf, leaves, n=1, cutoff=0.5)
        close = [f"{parent}.{match[0]}" if parent else match[0]] if match else []
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return ConfigError(f"unknown parameter {short_repr(key)}{hint}")


# --------------------------------------------------------------------------------------------
# dict and file conversion


def _flatten(tree: Mapping[Any, Any], prefix: str, out: dict[str, object]) -> None:
    for raw_key, value in tree.items():
        if not isinstance(raw_key, str) or not raw_key:
            where = f" under {short_repr(prefix)}" if prefix else ""
            raise ConfigError(
                f"parameter names must be non-empty strings, got {short_repr(raw_key)}{where}"
            )
        key = f"{prefix}.{raw_key}" if prefix else raw_key
        if key in _SECTION_KEYS:
            if value is None:
                continue
            if not isinstance(value, Mapping):
                raise ConfigError(
                    f"{key} is a section: expected a mapping of parameters, got {short_repr(value)}"
                )
            _flatten(value, key, out)
        elif key in PARAMETER_KEYS:
            if isinstance(value, Mapping):
                raise ConfigError(
                    f"{key} is a parameter, not a section: got a mapping {short_repr(value)}"
                )
            if key in out:
                raise ConfigError(f"{key} is given twice (nested and dotted forms)")
            out[key] = value
        else:
            raise _unknown_key(key)


def _build(cls: type[_S], flat: Mapping[str, object]) -> _S:
    kwargs: dict[str, object] = {}
    hints = _hints(cls)
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        expected = hints[f.name]
        key = cls._key(f.name)
        if isinstance(expected, type) and issubclass(expected, _Section):
            kwargs[f.name] = _build(expected, flat)
        elif key in flat:
            kwargs[f.name] = flat[key]
    return cls(**kwargs)


def params_from_dict(d: Mapping[str, Any]) -> RollingParams:
    """Build parameters from the content of a ``ros__parameters`` mapping.

    Args:
        d: Nested (``{"occupancy": {"resolution": 0.05}}``), dotted
            (``{"occupancy.resolution": 0.05}``) or mixed keys; missing keys take defaults.

    Returns:
        The validated parameters.

    Raises:
        ConfigError: On an unknown key (with a suggestion), a key given twice, a wrong type or
            a value out of range; the message names the dotted key.
    """
    if not isinstance(d, Mapping):
        raise ConfigError(f"ros__parameters: expected a mapping, got {short_repr(d)}")
    flat: dict[str, object] = {}
    _flatten(d, "", flat)
    return _build(RollingParams, flat)


def params_to_dict(params: RollingParams) -> dict[str, Any]:
    """The nested ``ros__parameters`` tree of ``params`` (plain dicts and scalars).

    Args:
        params: The parameters.

    Returns:
        ``{"frame_id": ..., "occupancy": {"resolution": ...}, ...}``.
    """
    return dataclasses.asdict(params)


def dump_params(params: RollingParams | None = None) -> str:
    """Write parameters as a ROS 2 parameters YAML document.

    Args:
        params: The parameters; ``None`` writes the defaults.

    Returns:
        YAML text (``rolling_bonxai_server_node: ros__parameters: ...``) that
        :func:`load_params` reads back to an equal object.
    """
    if params is None:
        params = RollingParams()
    tree = {NODE_NAME: {"ros__parameters": params_to_dict(params)}}
    body = dump_yaml(tree)
    return "# rolling-bonxai parameters (ROS 2 parameters file)\n" + body


def _node_sections(document: object, source: str) -> list[Mapping[str, Any]]:
    """The ``ros__parameters`` mappings of the accepted node keys, in merge order."""
    accepted = ", ".join(repr(k) for k in NODE_KEYS)
    if not isinstance(document, Mapping) or not document:
        raise ConfigError(
            f"{source}: expected a ROS 2 parameters file with a top-level key "
            f"{accepted}, got {_type_name(document)}"
        )
    found: dict[str, Any] = {}
    for raw_key, value in document.items():
        key = raw_key.removeprefix("/") if isinstance(raw_key, str) else raw_key
        if raw_key == "/**":
            key = "/**"
        if key not in NODE_KEYS:
            close = difflib.get_close_matches(str(raw_key), NODE_KEYS, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(
                f"{source}: unknown top-level key {short_repr(raw_key)}: expected one of "
                f"{accepted}{hint}"
            )
        if key in found:
            raise ConfigError(f"{source}: node key {short_repr(raw_key)} is given twice")
        found[key] = value
    sections: list[Mapping[str, Any]] = []
    for key in NODE_KEYS:
        if key not in found:
            continue
        node = found[key]
        if not isinstance(node, Mapping) or set(node) != {"ros__parameters"}:
            got = list(node) if isinstance(node, Mapping) else node
            raise ConfigError(
                f"{source}: {short_repr(key)} must hold exactly one key 'ros__parameters', "
                f"got {short_repr(got)}"
            )
        body = node["ros__parameters"]
        if body is None:
            continue
        if not isinstance(body, Mapping):
            raise ConfigError(
                f"{source}: {key}.ros__parameters must be a mapping, got {short_repr(body)}"
            )
        sections.append(body)
    return sections


def load_params(path: str | Path) -> RollingParams:
    """Read a ROS 2 parameters YAML file.

    Args:
        path: The file, e.g. the original's ``rolling_bonxai_params.yaml``.

    Returns:
        The validated parameters (defaults for keys the file does not set).

    Raises:
        ConfigError: If the file cannot be read, is not valid YAML (the message gives file,
            line and column), has an unexpected top-level layout, or holds an unknown,
            mistyped or out-of-range parameter (the message names the dotted key).
    """
    file = Path(path)
    try:
        with file.open("rb") as stream:
            data = stream.read(MAX_PARAMS_FILE_BYTES + 1)
    except OSError as err:
        raise ConfigError(f"cannot read parameters file {str(file)!r}: {err}") from err
    document = load_bounded_yaml(
        data,
        source=str(file),
        error=ConfigError,
        max_bytes=MAX_PARAMS_FILE_BYTES,
        max_depth=_MAX_PARAMS_DEPTH,
        max_nodes=_MAX_PARAMS_NODES,
    )
    merged: dict[str, object] = {}
    for body in _node_sections(document, str(file)):
        flat: dict[str, object] = {}
        try:
            _flatten(body, "", flat)
        except ConfigError as err:
            raise ConfigError(f"{file}: {err}") from err
        merged.update(flat)
    try:
        params = params_from_dict(merged)
    except ConfigError as err:
        raise ConfigError(f"{file}: {err}") from err
    log.debug("loaded parameters from %s", file)
    return params
