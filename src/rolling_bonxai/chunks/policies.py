"""Which chunks the map keeps in memory: loading policies (SPEC A8, C6).

A policy answers the original's three questions about a candidate chunk, given a
:class:`PolicyContext` (where the robot is, which chunk is the reference, what time it is and
what the chunk files' ``.timestamp`` entries say):

* ``should_load``: is the chunk wanted in memory? ``should_evict`` is always its negation.
* ``priority``: in [0, 1], higher loads first; 0 for a chunk that is not wanted.
* ``is_stale``: is the copy on disk too old to use? Only the temporal policy says yes; the map
  then keeps the file aside and starts that chunk empty.

Policies are pure values: no clock, no files. ``POLICIES`` maps configuration names to
classes and :func:`make_policy` builds one from the ``rolling.loading_policy`` parameters.
:func:`wanted_chunks` turns a policy into the ordered list of chunks to hold.
"""

from __future__ import annotations

import functools
import inspect
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rolling_bonxai.chunks.coordinates import as_chunk_key, neighbours_within
from rolling_bonxai.chunks.timestamp import ChunkTimestamp
from rolling_bonxai.errors import ConfigError
from rolling_bonxai.types import ChunkKey

__all__ = [
    "POLICIES",
    "LoadingPolicy",
    "NeighborhoodPolicy",
    "PlanarNeighborhoodPolicy",
    "PolicyContext",
    "TemporalNeighborhoodPolicy",
    "make_policy",
    "neighbourhood_window",
    "prepare_window",
    "wanted_chunks",
]

log = logging.getLogger(__name__)

_KEY = "rolling.loading_policy"


@dataclass(frozen=True, slots=True)
class PolicyContext:
    """What a policy may look at when judging a chunk.

    Attributes:
        robot_position: (3,) float robot position in metres, map frame (stored as a tuple).
        current_chunk: the reference chunk (the transition manager's, when the map builds it).
        now_ns: wall-clock time, ns since the Unix epoch (same clock as ``.timestamp`` files).
        metadata: ``.timestamp`` contents of the chunks known on disk; a chunk absent from it
            was never saved.

    Raises:
        ValueError: if a field has the wrong shape or type.
    """

    robot_position: tuple[float, float, float] | ArrayLike
    current_chunk: ChunkKey
    now_ns: int
    metadata: Mapping[ChunkKey, ChunkTimestamp] = field(default_factory=dict)

    def __post_init__(self) -> None:
        p = np.asarray(self.robot_position, dtype=np.float64)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise ValueError(
                f"robot_position must be a finite 3-vector, got {self.robot_position!r}"
            )
        object.__setattr__(self, "robot_position", (float(p[0]), float(p[1]), float(p[2])))
        object.__setattr__(self, "current_chunk", as_chunk_key(self.current_chunk))
        if isinstance(self.now_ns, bool) or not isinstance(self.now_ns, int | np.integer):
            raise ValueError(f"now_ns must be an int (ns since the epoch), got {self.now_ns!r}")
        object.__setattr__(self, "now_ns", int(self.now_ns))

    def timestamp(self, chunk: ChunkKey) -> ChunkTimestamp | None:
        """The ``.timestamp`` entry of ``chunk``, or None if it was never saved."""
        return self.metadata.get(chunk)


class LoadingPolicy(Protocol):
    """What the rolling map asks a loading policy."""

    @property
    def name(self) -> str:
        """Short label with the parameters, e.g. ``NeighborhoodPolicy(radius=2)``."""
        ...

    @property
    def radius(self) -> int:
        """Chebyshev radius in chunks; the map searches at least this far."""
        ...

    def should_load(self, chunk: ChunkKey, ctx: PolicyContext) -> bool:
        """Whether ``chunk`` is wanted in memory."""
        ...

    def should_evict(self, chunk: ChunkKey, ctx: PolicyContext) -> bool:
        """Whether ``chunk`` should leave memory (``not should_load``)."""
        ...

    def priority(self, chunk: ChunkKey, ctx: PolicyContext) -> float:
        """Load priority in [0, 1], higher first; 0 when not wanted."""
        ...

    def is_stale(self, chunk: ChunkKey, ctx: PolicyContext) -> bool:
        """Whether the copy of ``chunk`` on disk is too old to load."""
        ...

    def describe(self) -> str:
        """One sentence for logs and ``--help``."""
        ...


# ---------------------------------------------------------------------------------------------
# Validation helpers (ConfigError: these values come from the parameter file)
# ---------------------------------------------------------------------------------------------


def _check_int(value: Any, key: str, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ConfigError(f"{key}={value!r} must be an int")
    if minimum is not None and value < minimum:
        raise ConfigError(f"{key}={value!r} must be >= {minimum}")
    return int(value)


def _check_float(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ConfigError(f"{key}={value!r} must be a number")
    out = float(value)
    if not math.isfinite(out):
        raise ConfigError(f"{key}={value!r} must be finite")
    return out


def _delta(chunk: ChunkKey, ctx: PolicyContext) -> tuple[int, int, int]:
    c = as_chunk_key(chunk)
    r = ctx.current_chunk
    return (abs(c[0] - r[0]), abs(c[1] - r[1]), abs(c[2] - r[2]))


# ---------------------------------------------------------------------------------------------
# The three policies
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class NeighborhoodPolicy:
    """Keep every chunk within a 3D Chebyshev ball around the reference chunk.

    Attributes:
        radius: Chebyshev radius in chunks, ≥ 0 (1 → 27 chunks, 2 → 125).

    Raises:
        ConfigError: if ``radius`` is not an int ≥ 0.
    """

    radius: int = 2

    _key: ClassVar[str] = f"{_KEY}.neighborhood"

    def __post_init__(self) -> None:
        object.__setattr__(self, "radius", _check_int(self.radius, f"{self._key}.radius", 0))

    @property
    def name(self) -> str:
        """``NeighborhoodPolicy(radius=R)``."""
        return f"NeighborhoodPolicy(radius={self.radius})"

    def should_load(self, chunk: ChunkKey, ctx: PolicyContext) -> bool:
        """Whether ``chunk`` is within Chebyshev distance ``radius`` of ``ctx.current_chunk``."""
        return max(_delta(chunk, ctx)) <= self.radius

    def should_evict(self, chunk: ChunkKey, ctx: PolicyContext) -> bool:
        """``not should_load(chunk, ctx)``."""
        return not self.should_load(chunk, ctx)

    def priority(self, chunk: ChunkKey, ctx: PolicyContext) -> float:
        """``1 / (1 + d)`` for a wanted chunk at Chebyshev distance ``d``; 0 otherwise."""
        d = max(_delta(chunk, ctx))
        return 1.0 / (1.0 + d) if d <= self.radius else 0.0

    def is_stale(self, chunk: ChunkKey, ctx: PolicyContext) -> bool:
        """Always False: this policy does not look at ages."""
        return False

    def describe(self) -> str:
        """Human-readable summary."""
        r = self.radius
        return (
            f"Loads every chunk within Chebyshev distance {r} of the current chunk "
            f"({(2 * r + 1) ** 3 - 1} neighbours)"
        )


@dataclass(frozen=True, slots=True)
class PlanarNeighborhoodPolicy:
    """Keep a horizontal Chebyshev square of chunks over a band of chunk layers.

    A chunk is wanted iff ``max(|dx|, |dy|) ≤ radius`` (x and y only; the original also capped
    dz by the radius, D28) and its z lies in ``[z_min, z_max]`` (absolute chunk z) or, with
    ``use_relative``, in ``[current_z − z_min, current_z + z_max]``.

    Attributes:
        radius: horizontal Chebyshev radius in chunks, ≥ 0.
        z_min: lowest absolute chunk z, or (relative) how many layers below to keep, ≥ 0.
        z_max: highest absolute chunk z, or (relative) how many layers above to keep, ≥ 0.
        use_relative: interpret ``z_min``/``z_max`` relative to the current chunk's z.

    Raises:
        ConfigError: on a negative radius, ``z_min > z_max`` in absolute mode, or a negative
            ``z_min``/``z_max`` in relative mode.
    """

    radius: int = 1
    z_min: int = 0
    z_max: int = 2
    use_relative: bool = False

    _key: ClassVar[str] = f"{_KEY}.planar"

    def __post_init__(self) -> None:
        key = self._key
        object.__setattr__(self, "radius", _check_int(self.radius, f"{key}.radius", 0))
        if not isinstance(self.use_relative, bool | np.bool_):
            raise ConfigError(f"{key}.use_relative={self.use_relative!r} must be a bool")
        object.__setattr__(self, "use_relative", bool(self.use_relative))
        low = 0 if self.use_relative else None
        object.__setattr__(self, "z_min", _check_int(self.z_min, f"{key}.z_min", low))
        object.__setattr__(self, "z_max", _check_int(self.z_max, f"{key}.z_max", low))
        if not self.use_relative and self.z_min > self.z_max:
            raise ConfigError(
                f"{key}.z_min={self.z_min} must not exceed {key}.z_max={self.z_max} "
                "(absolute chunk z range)"
            )

    @property
    def name(self) -> str:
        """``PlanarNeighborhoodPolicy(radius=R, z=[zmin,zmax])`` (plus ``, relative``)."""
        mode = ", relative" if self.use_relative else ""
        return (
            f"PlanarNeighborhoodPolicy(radius={self.radius}, z=[{self.z_min},{self.z_max}]{mode})"
        )

    def z_range(self, current_z: int) -> tuple[int, int]:
        """Inclusive absolute chunk z range wanted when the current chunk has z ``current_z``."""
        if self.use_relative:
            return current_z - self.z_min, current_z + self.z_max
        return self.z_min, self.z_max

    def should_load(self, chunk: ChunkKey, ctx: PolicyContext) -> bool:
        """Horizontal Chebyshev distance ≤ radius and chunk z inside the z range."""
        c = as_chunk_key(chunk)
        lo, hi = self.z_range(ctx.current_chunk[2])
        if not lo <= c[2] <= hi:
            return False
        dx, dy, _ = _delta(c, ctx)
        return max(dx, dy) <= self.radius

    def should_evict(self, chunk: ChunkKey, ctx: PolicyContext) -> bool:
        """``not should_load(chunk, ctx)``."""
        return not self.should_load(chunk, ctx)

    def priority(self, chunk: ChunkKey, ctx: PolicyContext) -> float:
        """``1 / (1 + d)`` with ``d`` the 3D Chebyshev distance, for a wanted chunk; else 0.

        The 3D distance (not the horizontal one) ranks the robot's own layer first.
        """
        if not self.should_load(chunk, ctx):
            return 0.0
        return 1.0 / (1.0 + max(_delta(chunk, ctx)))

    def is_stale(self, chunk: ChunkKey, ctx: PolicyContext) -> bool:
        """Always False: this policy does not look at ages."""
        return False

    def describe(self) -> str:
        """Human-readable summary."""
        if self.use_relative:
            band = f"from {self.z_min} layer(s) below to {self.z_max} above the current chunk"
        else:
            band = f"with chunk z in [{self.z_min}, {self.z_max}]"
        return (
            f"Loads chunks within horizontal (x, y) Chebyshev distance {self.radius} of the "
            f"current chunk, {band}"
        )


@dataclass(frozen=True, slots=True)
class TemporalNeighborhoodPolicy:
    """Neighbourhood policy that also ranks by freshness and flags stale files.

    The age of a chunk is ``now_ns − modified_ns`` of its ``.timestamp`` entry (wall clock;
    a stamp in the future counts as age 0). A chunk within the radius is always wanted; if
    its age is ≥ ``max_age_s`` it is also *stale*: the map should not load the file but start
    the chunk empty and keep the old file aside.

    Attributes:
        radius: Chebyshev radius in chunks, ≥ 0.
        age_weightage: ``w`` in [0, 1]; priority = (1 − w)·1/(1 + d) + w·freshness.
        max_age_s: age in seconds at which a chunk's file becomes stale, > 0.

    Raises:
        ConfigError: on a negative radius, ``age_weightage`` outside [0, 1] or
            ``max_age_s`` ≤ 0.
    """

    radius: int = 2
    age_weightage: float = 0.3
    max_age_s: float = 300.0

    _key: ClassVar[str] = f"{_KEY}.temporal"

    def __post_init__(self) -> None:
        key = self._key
        object.__setattr__(self, "radius", _check_int(self.radius, f"{key}.radius", 0))
        w = _check_float(self.age_weightage, f"{key}.age_weightage")
        if not 0.0 <= w <= 1.0:
            raise ConfigError(f"{key}.age_weightage={self.age_weightage!r} must be in [0.0, 1.0]")
        age = _check_float(self.max_age_s, f"{key}.max_age_s")
        if age <= 0.0:
            raise ConfigError(f"{key}.max_age_s={self.max_age_s!r} must be > 0")
        object.__setattr__(self, "age_weightage", w)
        object.__setattr__(self, "max_age_s", age)

    @property
    def name(self) -> str:
        """``TemporalNeighborhoodPolicy(radius=R, max_age=Ns)``."""
        return f"TemporalNeighborhoodPolicy(radius={self.radius}, max_age={self.max_age_s:g}s)"

    def age_ns(self, chunk: ChunkKey, ctx: PolicyContext) -> int | None:
        """Nanoseconds since ``chunk`` was last saved (≥ 0), or None if it never was."""
        stamp = ctx.metadata.get(as_chunk_key(chunk))
        if stamp is None:
            return None
        return max(0, ctx.now_ns - int(stamp.modified_ns))

    def freshness(self, chunk: ChunkKey, ctx: PolicyContext) -> float:
        """``max(0, 1 − age / max_age)``; 1 for a chunk that was never saved."""
        age = self.age_ns(chunk, ctx)
        if age is None:
            return 1.0
        return max(0.0, 1.0 - (age / 1e9) / self.max_age_s)

    def should_load(self, chunk: ChunkKey, ctx: PolicyContext) -> bool:
        """Whether ``chunk`` is within Chebyshev distance ``radius`` (stale or not)."""
        return max(_delta(chunk, ctx)) <= self.radius

    def should_evict(self, chunk: ChunkKey, ctx: PolicyContext) -> bool:
        """``not should_load(chunk, ctx)``."""
        return not self.should_load(chunk, ctx)

    def priority(self, chunk: ChunkKey, ctx: PolicyContext) -> float:
        """``(1 − w)·1/(1 + d) + w·freshness`` for a wanted chunk; 0 otherwise."""
        d = max(_delta(chunk, ctx))
        if d > self.radius:
            return 0.0
        w = self.age_weightage
        return (1.0 - w) / (1.0 + d) + w * self.freshness(chunk, ctx)

    def is_stale(self, chunk: ChunkKey, ctx: PolicyContext) -> bool:
        """Whether the chunk's file was last modified at least ``max_age_s`` ago."""
        age = self.age_ns(chunk, ctx)
        return age is not None and age >= self.max_age_s * 1e9

    def describe(self) -> str:
        """Human-readable summary."""
        return (
            f"Loads every chunk within Chebyshev distance {self.radius} of the current chunk; "
            f"files older than {self.max_age_s:g} s are stale and replaced by empty chunks; "
            f"priority blends distance ({1.0 - self.age_weightage:g}) and freshness "
            f"({self.age_weightage:g})"
        )


# ---------------------------------------------------------------------------------------------
# Registry and helpers
# ---------------------------------------------------------------------------------------------

POLICIES: dict[str, type[LoadingPolicy]] = {
    "neighbourhood": NeighborhoodPolicy,
    "neighborhood": NeighborhoodPolicy,
    "planar": PlanarNeighborhoodPolicy,
    "temporal": TemporalNeighborhoodPolicy,
}


def make_policy(name: str, **kwargs: Any) -> LoadingPolicy:
    """Build the policy configured as ``rolling.loading_policy.name``.

    Args:
        name: one of the keys of ``POLICIES`` (exact spelling).
        **kwargs: that policy's parameters (e.g. ``radius=2``).

    Returns:
        The policy.

    Raises:
        ConfigError: for an unknown name (listing the valid ones), an unknown parameter or
            an invalid value.
    """
    cls = POLICIES.get(name) if isinstance(name, str) else None
    if cls is None:
        raise ConfigError(
            f"{_KEY}.name={name!r} is not a known policy; valid names: {', '.join(POLICIES)}"
        )
    accepted = list(inspect.signature(cls).parameters)
    unknown = sorted(set(kwargs) - set(accepted))
    if unknown:
        raise ConfigError(
            f"{_KEY}.{name} does not take {', '.join(unknown)}; accepted: {', '.join(accepted)}"
        )
    policy = cls(**kwargs)
    log.debug("loading policy %s", policy.name)
    return policy


def wanted_chunks(
    policy: LoadingPolicy, ctx: PolicyContext, search_radius: int
) -> list[tuple[ChunkKey, float]]:
    """The chunks ``policy`` wants around ``ctx.current_chunk``, most urgent first.

    Args:
        policy: the loading policy.
        ctx: the context to judge in.
        search_radius: Chebyshev radius in chunks to search, ≥ 0 (usually ``policy.radius``).

    Returns:
        ``(chunk, priority)`` pairs: the current chunk first (always, even if the policy would
        not load it, since the robot is in it), then every other chunk within
        ``search_radius`` for which ``should_load`` is True, by descending priority, then
        ascending Chebyshev distance, then key.

    Raises:
        ValueError: if ``search_radius`` is not an int ≥ 0.
    """
    if type(policy) is NeighborhoodPolicy:  # judges offsets only: the same window anywhere
        offsets, priorities = _neighbourhood_window(policy, search_radius)
        keys = offsets + np.asarray(ctx.current_chunk, dtype=np.int64)
        columns = (keys[:, 0].tolist(), keys[:, 1].tolist(), keys[:, 2].tolist())
        return list(zip(zip(*columns, strict=True), priorities, strict=True))
    return judge_each_chunk(policy, ctx, search_radius)


def prepare_window(policy: LoadingPolicy, search_radius: int) -> None:
    """Work out now what ``wanted_chunks`` keeps for ``policy`` (the neighbourhood window).

    The first call of ``wanted_chunks`` judges every offset once: 8 ms at radius 4, 0.2 s
    at radius 16. A map calls this when it is made, so its first scan does not pay it.
    Other policies keep nothing: they are asked chunk by chunk at every call.
    """
    if type(policy) is NeighborhoodPolicy:
        _neighbourhood_window(policy, search_radius)


def neighbourhood_window(
    policy: NeighborhoodPolicy, search_radius: int
) -> tuple[NDArray[np.int64], list[float]]:
    """What ``wanted_chunks`` gives around chunk (0, 0, 0): (K, 3) offsets, K priorities.

    Around any other chunk it gives the same offsets, in the same order, with the same
    priorities. Worked out once per policy and radius (``prepare_window``).
    """
    return _neighbourhood_window(policy, search_radius)


@functools.lru_cache(maxsize=4)
def _neighbourhood_window(
    policy: NeighborhoodPolicy, search_radius: int
) -> tuple[NDArray[np.int64], list[float]]:
    """``wanted_chunks`` around chunk (0, 0, 0): (K, 3) offsets and their K priorities.

    Any translation keeps their order, the key tie-break included.
    """
    ctx = PolicyContext(robot_position=(0.0, 0.0, 0.0), current_chunk=(0, 0, 0), now_ns=0)
    window = judge_each_chunk(policy, ctx, search_radius)
    offsets = np.array([key for key, _ in window], dtype=np.int64).reshape(-1, 3)
    return offsets, [priority for _, priority in window]


def judge_each_chunk(
    policy: LoadingPolicy, ctx: PolicyContext, search_radius: int
) -> list[tuple[ChunkKey, float]]:
    """``wanted_chunks`` by asking ``policy`` about every chunk within ``search_radius``."""
    centre = ctx.current_chunk
    others: list[tuple[float, int, ChunkKey]] = []
    for key in neighbours_within(centre, search_radius):
        if policy.should_load(key, ctx):
            d = max(abs(key[0] - centre[0]), abs(key[1] - centre[1]), abs(key[2] - centre[2]))
            others.append((-policy.priority(key, ctx), d, key))
    others.sort()
    return [(centre, policy.priority(centre, ctx))] + [(k, -p) for p, _, k in others]
