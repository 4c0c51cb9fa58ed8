"""A tf2-like transform buffer in numpy: static and dynamic edges of a tree of frames.

Every edge is ``parent_from_child`` (a ``geometry_msgs/TransformStamped`` with
``header.frame_id = parent`` and ``child_frame_id = child``): it maps coordinates in the
child frame into the parent frame. Each frame has at most one parent, and the frames form
a forest; a transform that would give a child a second parent or close a cycle is refused.

Static edges are timeless. Dynamic edges keep a time-sorted history per edge, pruned to the
newest ``cache_time_s`` seconds, so memory stays bounded however long the bag. A lookup at
``stamp_ns`` evaluates every edge on the path at that stamp, interpolating between the two
samples around it (linear translation, slerp rotation) and never extrapolating;
``stamp_ns == 0`` means the latest time at which every dynamic edge on the path has data
(tf2's "latest common time"). Frame names lose a leading ``/``, as in tf2.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rolling_bonxai.errors import RollingBonxaiError
from rolling_bonxai.types import FloatArray

__all__ = [
    "ConnectivityError",
    "CycleError",
    "ExtrapolationError",
    "FrameLookupError",
    "LookupError_",
    "TfBuffer",
    "TfError",
    "Transform",
]

log = logging.getLogger(__name__)

_NS_PER_S = 1_000_000_000
_MIN_CAPACITY = 16


class TfError(RollingBonxaiError):
    """Base of every TF error: a transform that cannot be stored or looked up."""


class FrameLookupError(TfError, LookupError):
    """A frame that the buffer has never seen (also a builtin ``LookupError``)."""


LookupError_ = FrameLookupError
"""The tf2-style name of :class:`FrameLookupError` (the ``_`` avoids the builtin)."""


class ConnectivityError(TfError):
    """The two frames are in different trees; no chain of transforms joins them."""


class ExtrapolationError(TfError):
    """A lookup stamp outside the history held for one dynamic edge.

    Attributes:
        parent: Parent frame of the edge.
        child: Child frame of the edge.
        stamp_ns: The stamp asked for, ns.
        oldest_ns: Oldest sample held for the edge, ns.
        newest_ns: Newest sample held for the edge, ns.
    """

    def __init__(
        self,
        message: str,
        *,
        parent: str,
        child: str,
        stamp_ns: int,
        oldest_ns: int,
        newest_ns: int,
    ) -> None:
        super().__init__(message)
        self.parent = parent
        self.child = child
        self.stamp_ns = stamp_ns
        self.oldest_ns = oldest_ns
        self.newest_ns = newest_ns


class CycleError(TfError):
    """A transform that would break the tree.

    Raised when it would close a cycle, give a child a second parent, link a frame to
    itself, or turn a static edge dynamic (or back).
    """


# --- quaternion helpers, (x, y, z, w) order ------------------------------------------------


def _quat_mul(a: FloatArray, b: FloatArray) -> FloatArray:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def _quat_matrix(q: FloatArray) -> FloatArray:
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _quat_from_matrix(m: FloatArray) -> FloatArray:
    """Unit quaternion of a rotation matrix (Shepperd's method, largest pivot first)."""
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    diag = (trace, m[0, 0], m[1, 1], m[2, 2])
    k = int(np.argmax(diag))
    if k == 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    elif k == 1:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif k == 2:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
    out = np.array(q, dtype=np.float64)
    return out / np.linalg.norm(out)


def _slerp(q0: FloatArray, q1: FloatArray, t: float) -> FloatArray:
    """Shortest-path spherical interpolation between unit quaternions, ``t`` in [0, 1]."""
    dot = float(q0 @ q1)
    if dot < 0.0:
        q1 = -q1
        dot = -dot
    if dot > 0.9995:  # nearly parallel: lerp is exact to ~1e-7 and avoids 0/0
        q = q0 + t * (q1 - q0)
    else:
        theta = math.acos(dot)
        sin_theta = math.sin(theta)
        q = (math.sin((1.0 - t) * theta) * q0 + math.sin(t * theta) * q1) / sin_theta
    return q / np.linalg.norm(q)


def _readonly(a: FloatArray) -> FloatArray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True, slots=True, eq=False)
class Transform:
    """A rigid transform ``parent_from_child``: ``p_parent = R @ p_child + t``.

    Built from any array-likes; the quaternion is normalised. Both arrays are read-only.

    Attributes:
        translation: (3,) float64 ``t``, metres, in the parent frame.
        rotation_xyzw: (4,) float64 unit quaternion ``(x, y, z, w)`` of ``R``.

    Raises:
        TfError: A non-finite value, or a zero quaternion.
        ValueError: Wrong shapes.
    """

    translation: FloatArray
    rotation_xyzw: FloatArray

    def __post_init__(self) -> None:
        t = np.array(self.translation, dtype=np.float64).reshape(-1)
        q = np.array(self.rotation_xyzw, dtype=np.float64).reshape(-1)
        if t.shape != (3,) or q.shape != (4,):
            raise ValueError(
                f"translation must have 3 values and rotation_xyzw 4; got {t.shape[0]} and "
                f"{q.shape[0]}"
            )
        tx, ty, tz = t.tolist()
        qx, qy, qz, qw = q.tolist()
        norm = math.hypot(qx, qy, qz, qw)
        if not math.isfinite(tx + ty + tz + norm):  # any NaN or inf makes the sum non-finite
            raise TfError(
                f"transform has non-finite values: translation {t.tolist()}, "
                f"rotation_xyzw {q.tolist()}"
            )
        if norm < 1e-12:
            raise TfError(f"rotation_xyzw {q.tolist()} has zero length; it is not a rotation")
        object.__setattr__(self, "translation", _readonly(t))
        if norm != 1.0:
            q /= norm
        object.__setattr__(self, "rotation_xyzw", _readonly(q))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Transform):
            return NotImplemented
        return bool(
            np.array_equal(self.translation, other.translation)
            and np.array_equal(self.rotation_xyzw, other.rotation_xyzw)
        )

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return (
            f"Transform(translation={self.translation.tolist()}, "
            f"rotation_xyzw={self.rotation_xyzw.tolist()})"
        )

    @staticmethod
    def identity() -> Transform:
        """The identity transform."""
        return _trusted(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))

    @staticmethod
    def from_xyz_xyzw(
        translation: ArrayLike, rotation_xyzw: ArrayLike = (0.0, 0.0, 0.0, 1.0)
    ) -> Transform:
        """A transform from any array-likes: (3,) metres and an (x, y, z, w) quaternion."""
        return Transform(
            np.asarray(translation, dtype=np.float64), np.asarray(rotation_xyzw, dtype=np.float64)
        )

    @staticmethod
    def from_matrix(matrix: NDArray[Any]) -> Transform:
        """The transform of a (4, 4) homogeneous matrix (its rotation block must be proper)."""
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"matrix must have shape (4, 4); got {m.shape}")
        return Transform(m[:3, 3].copy(), _quat_from_matrix(m[:3, :3]))

    def rotation_matrix(self) -> FloatArray:
        """(3, 3) float64 ``R``."""
        return _quat_matrix(self.rotation_xyzw)

    def as_matrix(self) -> FloatArray:
        """(4, 4) float64 homogeneous matrix ``[[R, t], [0, 1]]``."""
        m = np.eye(4)
        m[:3, :3] = _quat_matrix(self.rotation_xyzw)
        m[:3, 3] = self.translation
        return m

    def compose(self, other: Transform) -> Transform:
        """``self ∘ other``: with ``self = a_from_b`` and ``other = b_from_c``, ``a_from_c``."""
        t = self.translation + _quat_matrix(self.rotation_xyzw) @ other.translation
        q = _quat_mul(self.rotation_xyzw, other.rotation_xyzw)
        return _trusted(t, q / math.sqrt(float(q @ q)))

    def __matmul__(self, other: Transform) -> Transform:
        return self.compose(other)

    def inverse(self) -> Transform:
        """``child_from_parent``."""
        qx, qy, qz, qw = self.rotation_xyzw
        q_inv = np.array([-qx, -qy, -qz, qw])
        return _trusted(-(_quat_matrix(q_inv) @ self.translation), q_inv)

    def apply(self, points: NDArray[Any]) -> FloatArray:
        """Map (N, 3) points from the child frame into the parent frame (float64, metres)."""
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3); got {p.shape}")
        return p @ _quat_matrix(self.rotation_xyzw).T + self.translation


def _trusted(translation: FloatArray, rotation_xyzw: FloatArray) -> Transform:
    """A Transform from arrays already checked: fresh float64 (3,) and unit (4,) arrays."""
    out = object.__new__(Transform)
    object.__setattr__(out, "translation", _readonly(translation))
    object.__setattr__(out, "rotation_xyzw", _readonly(rotation_xyzw))
    return out


def _chain(edges: list[Transform]) -> Transform:
    """``edges[-1] ∘ ... ∘ edges[0]``; the identity for no edges."""
    if not edges:
        return Transform.identity()
    out = edges[0]
    for edge in edges[1:]:
        out = edge.compose(out)
    return out


class _History:
    """Time-sorted samples of one dynamic edge in growable numpy arrays.

    Live samples are ``[start, end)``; pruning advances ``start`` and the live part is moved
    to the front when it would otherwise run off the end, so capacity stays within a
    factor of two of the live count.
    """

    __slots__ = ("end", "quats", "stamps", "start", "trans")

    def __init__(self) -> None:
        self.stamps = np.zeros(_MIN_CAPACITY, dtype=np.int64)
        self.trans = np.zeros((_MIN_CAPACITY, 3), dtype=np.float64)
        self.quats = np.zeros((_MIN_CAPACITY, 4), dtype=np.float64)
        self.start = 0
        self.end = 0

    def __len__(self) -> int:
        return self.end - self.start

    @property
    def capacity(self) -> int:
        return int(self.stamps.shape[0])

    @property
    def oldest_ns(self) -> int:
        return int(self.stamps[self.start])

    @property
    def newest_ns(self) -> int:
        return int(self.stamps[self.end - 1])

    def _make_room(self) -> None:
        live = len(self)
        capacity = self.capacity
        if live + 1 > capacity // 2:
            capacity = max(_MIN_CAPACITY, 2 * (live + 1))
        stamps = np.zeros(capacity, dtype=np.int64)
        trans = np.zeros((capacity, 3), dtype=np.float64)
        quats = np.zeros((capacity, 4), dtype=np.float64)
        stamps[:live] = self.stamps[self.start : self.end]
        trans[:live] = self.trans[self.start : self.end]
        quats[:live] = self.quats[self.start : self.end]
        self.stamps, self.trans, self.quats = stamps, trans, quats
        self.start, self.end = 0, live

    def insert(self, stamp_ns: int, t: FloatArray, q: FloatArray) -> None:
        """Insert a sample, keeping stamps sorted; an equal stamp replaces its sample."""
        if self.end > self.start and stamp_ns <= self.newest_ns:
            live = self.stamps[self.start : self.end]
            i = self.start + int(np.searchsorted(live, stamp_ns))
            if self.stamps[i] == stamp_ns:
                self.trans[i], self.quats[i] = t, q
                return
            if self.end == self.capacity:
                self._make_room()
                i = int(np.searchsorted(self.stamps[: self.end], stamp_ns))
            self.stamps[i + 1 : self.end + 1] = self.stamps[i : self.end].copy()
            self.trans[i + 1 : self.end + 1] = self.trans[i : self.end].copy()
            self.quats[i + 1 : self.end + 1] = self.quats[i : self.end].copy()
        else:
            if self.end == self.capacity:
                self._make_room()
            i = self.end
        self.stamps[i], self.trans[i], self.quats[i] = stamp_ns, t, q
        self.end += 1

    def prune_before(self, oldest_kept_ns: int) -> None:
        """Drop samples older than ``oldest_kept_ns``; the newest sample is always kept."""
        live = self.stamps[self.start : self.end - 1]
        self.start += int(np.searchsorted(live, oldest_kept_ns))

    def at(self, stamp_ns: int) -> tuple[FloatArray, FloatArray] | None:
        """Interpolated ``(t, q)`` at ``stamp_ns``, or None outside ``[oldest, newest]``."""
        if stamp_ns < self.oldest_ns or stamp_ns > self.newest_ns:
            return None
        live = self.stamps[self.start : self.end]
        i = self.start + int(np.searchsorted(live, stamp_ns))
        s1 = int(self.stamps[i])
        if s1 == stamp_ns:
            return self.trans[i].copy(), self.quats[i].copy()
        s0 = int(self.stamps[i - 1])
        w = (stamp_ns - s0) / (s1 - s0)
        t = self.trans[i - 1] + w * (self.trans[i] - self.trans[i - 1])
        return t, _slerp(self.quats[i - 1], self.quats[i], w)


@dataclass(slots=True)
class _Edge:
    parent: str
    static: Transform | None
    history: _History | None


def _strip(frame: str) -> str:
    return frame[1:] if frame.startswith("/") else frame


def _format_ns(stamp_ns: int) -> str:
    return f"{stamp_ns} ns ({stamp_ns / _NS_PER_S:.9f} s)"


class TfBuffer:
    """Static and dynamic transforms between named frames, with tf2 lookup semantics.

    Thread-safe: one lock guards the tree, so TF callbacks and lookups may run on
    different threads.

    Args:
        cache_time_s: Dynamic samples older than the edge's newest sample minus this are
            pruned (tf2's cache time). Samples that arrive already older than that are
            dropped and counted in :attr:`dropped_old`.

    Example:
        >>> buf = TfBuffer()
        >>> buf.set_transform("map", "base", 10, Transform.from_xyz_xyzw([1, 0, 0]))
        >>> buf.lookup_transform("map", "base", 10).translation.tolist()
        [1.0, 0.0, 0.0]
    """

    def __init__(self, cache_time_s: float = 10.0) -> None:
        if not (math.isfinite(cache_time_s) and cache_time_s > 0):
            raise ValueError(
                f"cache_time_s must be a positive number of seconds; got {cache_time_s}"
            )
        self._cache_ns = int(cache_time_s * _NS_PER_S)
        self._edges: dict[str, _Edge] = {}  # child -> edge to its parent
        self._frames: set[str] = set()
        self._lock = threading.Lock()
        self._warned: set[tuple[str, str, str]] = set()
        self.dropped_old = 0
        """Dynamic samples dropped because they were older than the cache window on arrival."""
        self.rejected = 0
        """Transforms that :meth:`ingest_tf_message` skipped (NaN, cycle, empty frame...)."""

    @property
    def cache_time_s(self) -> float:
        """The cache window, seconds."""
        return self._cache_ns / _NS_PER_S

    # --- storing -------------------------------------------------------------------------

    def set_transform(
        self,
        parent: str,
        child: str,
        stamp_ns: int,
        transform: Transform,
        *,
        static: bool = False,
    ) -> None:
        """Store ``parent_from_child`` at ``stamp_ns`` (ignored when ``static``).

        Out-of-order stamps are inserted in order; an existing stamp is overwritten; a
        dynamic sample older than the edge's newest minus the cache time is dropped.

        Raises:
            ValueError: An empty frame name.
            CycleError: The edge would close a cycle, give ``child`` a second parent, link
                a frame to itself, or switch between static and dynamic.
        """
        parent, child = _strip(parent), _strip(child)
        if not parent or not child:
            raise ValueError(
                f"frame names must not be empty; got parent {parent!r}, child {child!r}"
            )
        if parent == child:
            raise CycleError(f"transform from frame {parent!r} to itself refused")
        with self._lock:
            self._store(parent, child, int(stamp_ns), transform, static)

    def _store(
        self, parent: str, child: str, stamp: int, transform: Transform, static: bool
    ) -> None:
        edge = self._edges.get(child)
        if edge is None:
            self._check_no_cycle(parent, child)
            edge = _Edge(parent, None, None if static else _History())
            self._edges[child] = edge
            self._frames.update((parent, child))
        elif edge.parent != parent:
            raise CycleError(
                f"frame {child!r} already has parent {edge.parent!r}; refusing a second parent "
                f"{parent!r} (each frame has one parent in a TF tree)"
            )
        elif (edge.history is None) != static:
            kind = "static" if edge.history is None else "dynamic"
            raise CycleError(
                f"edge {parent!r} -> {child!r} is {kind}; refusing a "
                f"{'static' if static else 'dynamic'} transform for it"
            )
        if static:
            edge.static = transform
            return
        history = edge.history
        assert history is not None
        if len(history) and stamp < history.newest_ns - self._cache_ns:
            self.dropped_old += 1
            if self.dropped_old == 1:
                log.warning(
                    "dropping a transform %r -> %r at %s, older than the cache window "
                    "(newest %s, cache %.3f s); further drops are only counted",
                    parent,
                    child,
                    _format_ns(stamp),
                    _format_ns(history.newest_ns),
                    self.cache_time_s,
                )
            return
        history.insert(stamp, transform.translation, transform.rotation_xyzw)
        history.prune_before(history.newest_ns - self._cache_ns)

    def _check_no_cycle(self, parent: str, child: str) -> None:
        frame: str | None = parent
        chain = [parent]
        while frame is not None:
            if frame == child:
                raise CycleError(
                    f"transform {parent!r} -> {child!r} would close a cycle: {child!r} is already "
                    f"an ancestor of {parent!r} ({' <- '.join(reversed(chain))})"
                )
            edge = self._edges.get(frame)
            frame = edge.parent if edge is not None else None
            if frame is not None:
                chain.append(frame)

    def ingest_tf_message(self, msg: Any, *, static: bool) -> int:
        """Store every transform of a ``tf2_msgs/TFMessage``-shaped message.

        Duck-typed: ``msg.transforms[i].header.frame_id/.stamp.sec/.nanosec``,
        ``.child_frame_id``, ``.transform.translation.x/y/z`` and
        ``.transform.rotation.x/y/z/w``, as rosbags and DDS IDL bindings give them.
        Transforms that cannot be stored (non-finite values, empty names, a cycle or second
        parent) are skipped, counted in :attr:`rejected` and logged once per kind and edge.

        Returns:
            The number of transforms stored (dropped old samples count as stored).
        """
        stored = 0
        for ts in msg.transforms:
            stamp = ts.header.stamp
            tr = ts.transform.translation
            rot = ts.transform.rotation
            try:
                transform = Transform(
                    np.array([tr.x, tr.y, tr.z], dtype=np.float64),
                    np.array([rot.x, rot.y, rot.z, rot.w], dtype=np.float64),
                )
                self.set_transform(
                    str(ts.header.frame_id),
                    str(ts.child_frame_id),
                    int(stamp.sec) * _NS_PER_S + int(stamp.nanosec),
                    transform,
                    static=static,
                )
            except (TfError, ValueError) as err:
                self.rejected += 1
                key = (type(err).__name__, str(ts.header.frame_id), str(ts.child_frame_id))
                if key not in self._warned and len(self._warned) < 1000:
                    self._warned.add(key)
                    log.warning(
                        "skipping transform %r -> %r: %s (further ones like it are only counted "
                        "in TfBuffer.rejected)",
                        ts.header.frame_id,
                        ts.child_frame_id,
                        err,
                    )
                continue
            stored += 1
        return stored

    # --- looking up ----------------------------------------------------------------------

    def frames(self) -> list[str]:
        """Every frame seen, sorted."""
        with self._lock:
            return sorted(self._frames)

    def clear(self) -> None:
        """Forget every frame and transform (the counters are kept)."""
        with self._lock:
            self._edges.clear()
            self._frames.clear()

    def describe(self) -> str:
        """The tree as text, one edge per line (``parent -> child: static`` or the span held).

        For error messages and logs, like tf2's ``allFramesAsString``.
        """
        with self._lock:
            lines = []
            for child, edge in sorted(self._edges.items(), key=lambda kv: (kv[1].parent, kv[0])):
                h = edge.history
                if h is None:
                    lines.append(f"{edge.parent} -> {child}: static")
                else:
                    lines.append(
                        f"{edge.parent} -> {child}: {len(h)} samples from "
                        f"{h.oldest_ns / _NS_PER_S:.3f} s to {h.newest_ns / _NS_PER_S:.3f} s"
                    )
            return "\n".join(lines)

    def sample_count(self) -> int:
        """Dynamic samples held over all edges (bounded by the cache window)."""
        with self._lock:
            return sum(len(e.history) for e in self._edges.values() if e.history is not None)

    def capacity(self) -> int:
        """Dynamic sample slots allocated over all edges (at most about twice the count)."""
        with self._lock:
            return sum(e.history.capacity for e in self._edges.values() if e.history is not None)

    def _check_frame(self, frame: str, role: str) -> None:
        if frame not in self._frames:
            known = sorted(self._frames)
            listed = ", ".join(repr(f) for f in known[:20]) + (" ..." if len(known) > 20 else "")
            raise LookupError_(
                f"{role} frame {frame!r} does not exist in the TF buffer; known frames: "
                f"{listed or 'none'}"
            )

    def _path_to_root(self, frame: str) -> list[str]:
        path = [frame]
        edge = self._edges.get(frame)
        while edge is not None:
            path.append(edge.parent)
            edge = self._edges.get(edge.parent)
        return path

    def _chains(self, target: str, source: str) -> tuple[list[str], list[str]]:
        """Children below the common ancestor on the source side and the target side."""
        self._check_frame(target, "target")
        self._check_frame(source, "source")
        up_source = self._path_to_root(source)
        up_target = self._path_to_root(target)
        if up_source[-1] != up_target[-1]:
            raise ConnectivityError(
                f"cannot transform {source!r} into {target!r}: they are in disconnected TF "
                f"trees (the root of {source!r} is {up_source[-1]!r}, the root of {target!r} "
                f"is {up_target[-1]!r})"
            )
        on_target = set(up_target)
        k = next(i for i, f in enumerate(up_source) if f in on_target)
        ancestor = up_source[k]
        return up_source[:k], up_target[: up_target.index(ancestor)]

    def _latest_common_ns(self, children: list[str]) -> int:
        newest = [
            h.newest_ns for c in children if (h := self._edges[c].history) is not None and len(h)
        ]
        return min(newest) if newest else 0

    def latest_common_time(self, target: str, source: str) -> int:
        """The newest stamp, ns, at which every dynamic edge between the frames has data.

        0 when the path is all static (or the frames are equal).
        """
        target, source = _strip(target), _strip(source)
        if target == source:
            return 0
        with self._lock:
            up, down = self._chains(target, source)
            return self._latest_common_ns(up + down)

    def _edge_at(self, child: str, stamp_ns: int) -> Transform:
        edge = self._edges[child]
        if edge.history is None:
            assert edge.static is not None
            return edge.static
        h = edge.history
        sample = h.at(stamp_ns)
        if sample is None:
            direction = "past" if stamp_ns < h.oldest_ns else "future"
            raise ExtrapolationError(
                f"lookup would require extrapolation into the {direction}: edge "
                f"{edge.parent!r} -> {child!r} asked at {_format_ns(stamp_ns)}, data held from "
                f"{_format_ns(h.oldest_ns)} to {_format_ns(h.newest_ns)} ({len(h)} samples)",
                parent=edge.parent,
                child=child,
                stamp_ns=stamp_ns,
                oldest_ns=h.oldest_ns,
                newest_ns=h.newest_ns,
            )
        return _trusted(sample[0], sample[1])

    def lookup_transform(self, target: str, source: str, stamp_ns: int) -> Transform:
        """``target_from_source`` at ``stamp_ns`` (0: the latest common time).

        Equal frame names give the identity, even for frames never seen (as tf2 does).

        Raises:
            LookupError_: A frame the buffer has never seen.
            ConnectivityError: The frames are in disconnected trees.
            ExtrapolationError: ``stamp_ns`` lies outside the data of an edge on the path.
        """
        target, source = _strip(target), _strip(source)
        if target == source:
            return Transform.identity()
        with self._lock:
            up, down = self._chains(target, source)
            stamp = int(stamp_ns)
            if stamp == 0:
                stamp = self._latest_common_ns(up + down)
            up_edges = [self._edge_at(child, stamp) for child in up]
            down_edges = [self._edge_at(child, stamp) for child in down]
        # edges run from the frame's own edge up to just below the common ancestor
        ancestor_from_source = _chain(up_edges)
        if not down_edges:
            return ancestor_from_source
        return _chain(down_edges).inverse().compose(ancestor_from_source)

    def can_transform(self, target: str, source: str, stamp_ns: int) -> bool:
        """Whether :meth:`lookup_transform` would succeed."""
        try:
            self.lookup_transform(target, source, stamp_ns)
        except TfError:
            return False
        return True
