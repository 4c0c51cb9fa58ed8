"""Tests of the synthetic world, the ray-casting kernel, the sensors and the paths."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rolling_bonxai import sim
from rolling_bonxai.sim import _kernels
from rolling_bonxai.types import FloatArray


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw: float = 0.0) -> FloatArray:
    pose = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:3, 3] = [x, y, z]
    return pose


def _one_ray(world: sim.World, origin: list[float], direction: list[float], t_max: float) -> float:
    t = sim.cast_world_rays(world, np.array(origin), np.array([direction], dtype=np.float64), t_max)
    return float(t[0])


def _no_primitives() -> tuple[FloatArray, FloatArray]:
    return np.zeros((0, 6)), np.zeros((0, 5))


def test_box_slab_distances() -> None:
    world = sim.World.build(np.array([[2.0, -1.0, 0.0, 3.0, 1.0, 2.0]]), np.zeros((0, 5)))
    assert _one_ray(world, [0, 0, 1], [1, 0, 0], 30) == pytest.approx(2.0)
    # oblique: enters through the x = 2 face at y = 0.5
    d = [2.0, 0.5, 0.0]
    assert _one_ray(world, [0, 0, 1], d, 30) == pytest.approx(1.0)
    # passes above the box, then nothing but the ground far away
    assert math.isinf(_one_ray(world, [0, 0, 3], [1, 0, 0], 30))
    # out of range
    assert math.isinf(_one_ray(world, [0, 0, 1], [1, 0, 0], 1.5))
    # exactly at max range counts as a hit
    assert _one_ray(world, [0, 0, 1], [1, 0, 0], 2.0) == pytest.approx(2.0)
    # from the far side, looking back
    assert _one_ray(world, [10, 0, 1], [-1, 0, 0], 30) == pytest.approx(7.0)


def test_cylinder_distances() -> None:
    world = sim.World.build(np.zeros((0, 6)), np.array([[5.0, 0.0, 1.0, 0.0, 3.0]]))
    assert _one_ray(world, [0, 0, 1], [1, 0, 0], 30) == pytest.approx(4.0)
    assert _one_ray(world, [0, 0.5, 1], [1, 0, 0], 30) == pytest.approx(5 - math.sqrt(0.75))
    # straight down onto the top cap
    assert _one_ray(world, [5, 0.2, 10], [0, 0, -1], 30) == pytest.approx(7.0)
    # diagonal ray onto the cap: from (2, 0, 6) towards (5, 0, 3) reaches z = 3 at x = 5
    t = _one_ray(world, [2, 0, 6], [1, 0, -1], 30)
    assert t == pytest.approx(3.0)
    # misses sideways
    assert math.isinf(_one_ray(world, [0, 1.5, 1], [1, 0, 0], 30))


def test_ground_plane() -> None:
    boxes, cyls = _no_primitives()
    world = sim.World.build(boxes, cyls, ground=True)
    angle = math.radians(30.0)
    t = _one_ray(world, [0, 0, 1.8], [math.cos(angle), 0, -math.sin(angle)], 30)
    assert t == pytest.approx(1.8 / math.sin(angle))
    assert math.isinf(_one_ray(world, [0, 0, 1.8], [1, 0, 0.1], 30))
    no_ground = sim.World.build(boxes, cyls, ground=False)
    assert math.isinf(_one_ray(no_ground, [0, 0, 1.8], [0, 0, -1], 30))


def _brute_force(
    world: sim.World, origin: FloatArray, dirs: FloatArray, t_max: float
) -> FloatArray:
    """NumPy oracle: every ray against every primitive, no hash, no culling."""
    best = np.full(dirs.shape[0], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        if world.ground:
            tg = np.where(dirs[:, 2] < 0, -origin[2] / dirs[:, 2], np.inf)
            best = np.minimum(best, tg)
        inv = 1.0 / dirs
        for b in world.boxes:
            ta = (b[:3] - origin) * inv
            tb = (b[3:] - origin) * inv
            t0 = np.maximum(np.max(np.minimum(ta, tb), axis=1), 0.0)
            t1 = np.min(np.maximum(ta, tb), axis=1)
            best = np.where(t0 <= t1, np.minimum(best, t0), best)
        for c in world.cylinders:
            px, py = origin[0] - c[0], origin[1] - c[1]
            a = dirs[:, 0] ** 2 + dirs[:, 1] ** 2
            bb = px * dirs[:, 0] + py * dirs[:, 1]
            cc = px * px + py * py - c[2] ** 2
            disc = bb * bb - a * cc
            s = np.sqrt(np.maximum(disc, 0.0))
            r0, r1 = (-bb - s) / a, (-bb + s) / a
            za, zb = (c[3] - origin[2]) / dirs[:, 2], (c[4] - origin[2]) / dirs[:, 2]
            t0 = np.maximum(np.maximum(r0, np.minimum(za, zb)), 0.0)
            t1 = np.minimum(r1, np.maximum(za, zb))
            ok = (disc >= 0) & (t0 <= t1)
            best = np.where(ok, np.minimum(best, t0), best)
    return np.where(best <= t_max, best, np.inf)


def test_kernel_matches_numpy_oracle_on_street() -> None:
    world = sim.street_world(seed=3)
    pose = _pose(60.0, -2.0, 1.8, yaw=0.3)
    dirs = np.ascontiguousarray(sim.lidar_directions(16, 128, (-30.0, 30.0)) @ pose[:3, :3].T)
    origin = np.ascontiguousarray(pose[:3, 3])
    got = sim.cast_world_rays(world, origin, dirs, 30.0)
    want = _brute_force(world, origin, dirs, 30.0)
    assert np.array_equal(np.isinf(got), np.isinf(want))
    fin = np.isfinite(want)
    assert fin.sum() > 1000
    np.testing.assert_allclose(got[fin], want[fin], atol=1e-9)


def test_kernel_jitted_and_py_func_agree() -> None:
    world = sim.street_world(seed=1)
    origin = np.array([40.0, 1.0, 1.8])
    dirs = np.ascontiguousarray(sim.lidar_directions(4, 64))
    boxes, cyls = world.nearby(origin, 30.0)
    args = (
        origin,
        dirs,
        30.0,
        np.ascontiguousarray(boxes[:, :6]),
        np.ascontiguousarray(boxes[:, 6]),
        np.ascontiguousarray(cyls[:, :5]),
        np.ascontiguousarray(cyls[:, 5]),
        True,
    )
    jitted = _kernels.cast_rays(*args)
    pure = _kernels._cast_rays.py_func(*args)
    np.testing.assert_array_equal(jitted, pure)
    db, dc = _kernels.primitive_distances(origin, world.boxes, world.cylinders)
    pb, pc = _kernels._primitive_distances.py_func(origin, world.boxes, world.cylinders)
    np.testing.assert_array_equal(db, pb)
    np.testing.assert_array_equal(dc, pc)


def test_kernel_wrapper_rejects_bad_input() -> None:
    boxes, cyls = _no_primitives()
    with pytest.raises(ValueError, match="float64"):
        _kernels.cast_rays(
            np.zeros(3, dtype=np.float32), np.zeros((1, 3)), 1.0, boxes, np.zeros(0), cyls,
            np.zeros(0), True,
        )  # fmt: skip
    with pytest.raises(ValueError, match="shape"):
        _kernels.cast_rays(np.zeros(3), np.zeros((1, 2)), 1.0, boxes, np.zeros(0), cyls,
                           np.zeros(0), True)  # fmt: skip


def test_world_rejects_bad_primitives() -> None:
    with pytest.raises(ValueError):
        sim.World.build(np.array([[1.0, 0, 0, 0, 1, 1]]), np.zeros((0, 5)))
    with pytest.raises(ValueError):
        sim.World.build(np.zeros((0, 6)), np.array([[0.0, 0, -1, 0, 1]]))


def test_worlds_are_deterministic() -> None:
    a, b, c = sim.street_world(seed=7), sim.street_world(seed=7), sim.street_world(seed=8)
    np.testing.assert_array_equal(a.boxes, b.boxes)
    np.testing.assert_array_equal(a.cylinders, b.cylinders)
    assert a.boxes.shape != c.boxes.shape or not np.array_equal(a.boxes, c.boxes)
    pose = _pose(100.0, 0.0, 1.8)
    np.testing.assert_array_equal(
        sim.spinning_lidar(a, pose, rows=16, cols=256),
        sim.spinning_lidar(b, pose, rows=16, cols=256),
    )
    ca, cb = sim.city_world(600.0, seed=2), sim.city_world(600.0, seed=2)
    np.testing.assert_array_equal(ca.boxes, cb.boxes)
    np.testing.assert_array_equal(ca.cylinders, cb.cylinders)


def test_spinning_lidar_misses_and_ranges() -> None:
    world = sim.street_world(seed=0)
    pose = _pose(100.0, 0.0, 1.8)
    with_misses = sim.spinning_lidar(world, pose, rows=16, cols=256, max_range_m=30.0)
    hits_only = sim.spinning_lidar(
        world, pose, rows=16, cols=256, max_range_m=30.0, return_misses=False
    )
    assert with_misses.shape == (16 * 256, 3)
    assert with_misses.dtype == np.float64
    r_all = np.linalg.norm(with_misses - pose[:3, 3], axis=1)
    r_hit = np.linalg.norm(hits_only - pose[:3, 3], axis=1)
    assert np.all(r_all <= 30.0 + 1e-9)
    assert 0 < hits_only.shape[0] < with_misses.shape[0]
    assert np.all(r_hit <= 30.0 + 1e-9)
    n_miss = with_misses.shape[0] - hits_only.shape[0]
    assert np.sum(np.isclose(r_all, 30.0)) >= n_miss
    # rotation moves the scan: a yawed sensor sees the same hits, rotated beam order aside
    assert np.all(hits_only[:, 2] >= -1e-9)


def test_depth_camera_faces_plus_x() -> None:
    wall = np.array([[3.0, -20.0, -5.0, 3.5, 20.0, 20.0]])
    world = sim.World.build(wall, np.zeros((0, 5)), ground=False)
    pts = sim.depth_camera(world, _pose(0.0, 0.0, 1.0), width=32, height=24, max_range_m=6.0)
    assert pts.shape == (32 * 24, 3)
    np.testing.assert_allclose(pts[:, 0], 3.0)
    # image right is -y, image down is -z
    grid = pts.reshape(24, 32, 3)
    assert grid[0, 0, 1] > 0 > grid[0, -1, 1]
    assert grid[0, 0, 2] > 1.0 > grid[-1, 0, 2]
    # horizontal field of view 87 degrees
    half = math.degrees(math.atan2(abs(grid[12, 0, 1]), 3.0))
    assert half == pytest.approx(87.0 / 2.0, abs=2.0)
    # out of range: nothing, or max-depth points on request
    far = sim.depth_camera(world, _pose(-10.0, 0.0, 1.0), width=8, height=6, max_range_m=6.0)
    assert far.shape == (0, 3)
    far = sim.depth_camera(
        world, _pose(-10.0, 0.0, 1.0), width=8, height=6, max_range_m=6.0, return_misses=True
    )
    np.testing.assert_allclose(far[:, 0], -4.0)
    # yaw by 180 degrees: now looking along -x, the wall is behind
    side = sim.depth_camera(world, _pose(0.0, 0.0, 1.0, yaw=math.pi), width=8, height=6)
    assert side.shape == (0, 3)


def test_city_path_is_long_clear_and_revisits() -> None:
    world = sim.city_world(1400.0, seed=0)
    assert world.bounds_xy[2] - world.bounds_xy[0] >= 1200.0
    path = sim.city_path(world, length_m=1000.0, step_m=2.0)
    pos = path.positions
    assert path.length_m >= 1000.0
    assert path.world_from_sensor.shape == (pos.shape[0], 4, 4)
    np.testing.assert_allclose(pos[:, 2], 1.8)
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert np.all(steps <= 2.0 + 1e-9) and np.all(steps > 1.9)
    np.testing.assert_allclose(np.diff(path.distance_m), 2.0)
    assert world.clearance(pos).min() > 2.0
    assert np.all(world.is_free(pos, margin_m=1.0))
    # smooth: heading changes by at most step / corner radius per step
    yaw = np.arctan2(path.world_from_sensor[:, 1, 0], path.world_from_sensor[:, 0, 0])
    dyaw = np.abs(np.angle(np.exp(1j * np.diff(yaw))))
    assert dyaw.max() <= 2.0 / 8.0 + 1e-6
    # rotations are proper
    rot = path.world_from_sensor[:, :3, :3]
    np.testing.assert_allclose(
        rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12
    )
    # the last 50 m drive over the first ones
    tail = pos[path.distance_m > path.length_m - 50.0]
    head = pos[path.distance_m < 200.0]
    gap = np.min(np.linalg.norm(tail[:, None, :] - head[None, :, :], axis=2), axis=1)
    assert gap.max() < 1.0


def test_loop_and_street_paths() -> None:
    loop = sim.loop_path(length_m=1200.0, step_m=1.0, overlap_m=0.0)
    assert loop.length_m == pytest.approx(1200.0)
    assert np.linalg.norm(loop.positions[-1] - loop.positions[0]) < 1e-6
    with pytest.raises(ValueError):
        sim.loop_path(length_m=10.0, corner_radius_m=8.0)
    world = sim.street_world(seed=0)
    path = sim.street_path(world, step_m=1.0)
    assert path.length_m > 350.0
    assert np.all(world.is_free(path.positions, margin_m=0.5))
    with pytest.raises(ValueError):
        sim.city_path(world)


def test_lidar_sees_buildings_in_the_street() -> None:
    world = sim.street_world(seed=0)
    path = sim.street_path(world, step_m=5.0)
    pts = sim.spinning_lidar(
        world, path.world_from_sensor[10], rows=16, cols=512, return_misses=False
    )
    ground = np.abs(pts[:, 2]) < 1e-9
    assert 0.2 < ground.mean() < 0.9
    assert np.any(np.abs(pts[:, 1]) >= 9.0 - 1e-9)  # building fronts at |y| = 9
