"""The DDS node against a real ROS 2 peer (rclpy on Fast DDS), inside a network namespace."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rolling_bonxai.adapters.ros2.wire import type_hash
from rolling_bonxai.config import RollingParams
from rolling_bonxai.grid import logodds
from tests.ros2.conftest import HERE, REPO, NetNs
from tests.ros2.scene import RESOLUTION, expected_voxels, scene_params, voxel_set

AMENT = REPO / "ros2_ws" / "rolling_bonxai_ros"
PARAMS_FILE = "rolling_bonxai_params.yaml"
N_CLOUDS = 4
POINTS = 3000


def test_rclpy_peer_publishes_clouds_and_receives_the_map(
    netns: NetNs, peer_python: Path, tmp_path: Path
) -> None:
    result = netns.scenario(
        "scenario_peer.py",
        {
            "n": N_CLOUDS,
            "points": POINTS,
            "domain": 17,
            "peer_python": str(peer_python),
            "peer_script": str(HERE / "peer_rclpy.py"),
            "bad": True,
            "clean": True,
            "service": True,
        },
        tmp_path,
        timeout_s=120,
    )
    peer = __import__("json").loads((tmp_path / "peer.json").read_text())
    assert result["peer_rc"] == 0
    # the malformed cloud was counted, the node kept running and mapped every good cloud
    core = result["core"]
    assert core["bad_clouds"] == 1
    assert core["clouds_mapped"] == N_CLOUDS
    assert core["tf_failures"] == 0
    # what the rclpy peer decoded equals a ServerCore fed the same clouds and TF directly
    assert peer["voxels_frame"] == "map"
    received = voxel_set(peer["voxels"], RESOLUTION)
    assert received == expected_voxels(scene_params(), N_CLOUDS, POINTS)
    # the peer sees the node by name, and every output topic with its ROS type
    assert ["rolling_bonxai_server_node", "/"] in peer["nodes"]
    # ... as the owner of its endpoints (ros_discovery_info GIDs), with the right type hash
    digest = type_hash("sensor_msgs/msg/PointCloud2")
    assert digest is not None
    assert peer["voxel_publishers"] == [
        {"node": "rolling_bonxai_server_node", "version": 1, "hash": digest.removeprefix("RIHS01_")}
    ]
    topics = peer["topics"]
    assert topics["/rolling_bonxai/occupied_voxels"] == ["sensor_msgs/msg/PointCloud2"]
    assert topics["/rolling_bonxai/chunk_stats"] == ["rolling_bonxai_msgs/msg/ChunkStats"]
    assert topics["/rolling_bonxai/transition_state"] == ["rolling_bonxai_msgs/msg/RollingState"]
    # markers: DELETEALL, then one cube per active chunk with ids 0..n-1
    markers = peer["markers"]
    assert markers[0]["action"] == 3
    cubes = markers[1:]
    assert [m["id"] for m in cubes] == list(range(len(cubes)))
    assert {m["type"] for m in cubes} == {1}
    assert {m["scale"] for m in cubes} == {1.6}
    # statistics (rolling_bonxai_msgs: decoded by a cyclonedds subscriber, the PyPI peer
    # has no such types)
    chunk_stats = result["stats"]["/rolling_bonxai/chunk_stats"]
    assert chunk_stats["active_chunk_count"] == len(cubes)
    assert chunk_stats["dirty_chunk_count"] + chunk_stats["clean_chunk_count"] == len(cubes)
    quick = result["stats"]["/rolling_bonxai/quick_occupancy_stats"]
    assert quick["has_data"] is True
    assert quick["total_insertions"] == N_CLOUDS * POINTS
    # clean memory through the topic ran and marked no chunk dirty
    assert result["dirty_before_clean"] == [result["dirty_after_clean"]]
    # ... through the std_srvs/Trigger service called by the rclpy (Fast DDS) client: the
    # request is served (whether Fast DDS delivers the reply is recorded, not required) ...
    assert "service_reply" in peer
    # ... and called by a bare DDS client, which gets the reply
    reply = result["service_reply"]
    assert reply is not None, "no reply from /rolling_bonxai/clean_memory"
    assert reply["success"] is True
    assert "memory cleanup completed" in reply["message"]
    node = result["node"]
    # one request from the topic, then the rclpy client's (retried until served), then one
    # from the bare DDS client
    assert node["clean_requests_by_topic"] >= 1
    assert node["clean_requests_before_bare_client"] > node["clean_requests_by_topic"]
    assert node["clean_requests"] == node["clean_requests_before_bare_client"] + 1


def _disk_voxels(root: Path, params: RollingParams) -> set[tuple[int, ...]]:
    from rolling_bonxai.folder_tools import chunk_files
    from rolling_bonxai.grid.bonxai_format import decode_cells

    threshold = int(logodds(params.occupancy.occupancy_threshold))
    found: set[tuple[int, ...]] = set()
    for _, path in chunk_files(root):
        cells = decode_cells(path.read_bytes(), source=str(path))
        occupied = cells.voxels[cells.logodds > threshold]
        found |= {tuple(int(v) for v in row) for row in np.asarray(occupied)}
    return found


def test_sigterm_saves_every_chunk(netns: NetNs, tmp_path: Path) -> None:
    store = tmp_path / "chunks"
    result = netns.scenario(
        "scenario_sigterm.py",
        {"n": N_CLOUDS, "points": POINTS, "domain": 3, "store": str(store)},
        tmp_path,
        timeout_s=150,
    )
    assert result["rc"] == 128 + 15
    final = voxel_set(result["final_voxels"], RESOLUTION)
    assert final, "the node published no final snapshot"
    # every occupied voxel the node held at SIGTERM is in the chunk files, and nothing else
    assert _disk_voxels(store, scene_params(store)) == final


def test_cli_node_stops_on_sigterm_saving_every_chunk_and_records_the_view(
    netns: NetNs, tmp_path: Path
) -> None:
    pytest.importorskip("foxglove")
    from mcap.reader import make_reader

    store, view = tmp_path / "chunks", tmp_path / "view.mcap"
    result = netns.scenario(
        "scenario_sigterm.py",
        {
            "n": N_CLOUDS,
            "points": POINTS,
            "domain": 4,
            "store": str(store),
            "cli": ["--mcap", str(view)],
        },
        tmp_path,
        timeout_s=150,
    )
    assert result["rc"] == 128 + 15
    final = voxel_set(result["final_voxels"], RESOLUTION)
    assert final and _disk_voxels(store, scene_params(store)) == final
    with view.open("rb") as f:
        topics = {c.topic for _, c, _ in make_reader(f).iter_messages()}
    assert {"/rolling_bonxai/occupied_voxels", "/rolling_bonxai/chunk_markers"} <= topics


def test_rclpy_backend_maps_clouds_in_frame_id_and_serves_the_trigger(
    netns: NetNs, peer_python: Path, tmp_path: Path
) -> None:
    result = netns.scenario(
        "scenario_rclpy_backend.py",
        {"n": N_CLOUDS, "points": POINTS, "params_file": str(AMENT / "params" / PARAMS_FILE)},
        tmp_path,
        timeout_s=120,
        python=peer_python,
    )
    # the original's parameter file, given as --params-file, is read like load_params reads it
    assert result["params_file_equal"] is True
    assert result["clouds_mapped"] == N_CLOUDS
    assert result["frame"] == "map"
    assert voxel_set(result["voxels"], RESOLUTION) == expected_in_map_frame(N_CLOUDS, POINTS)
    # the std_srvs/Trigger service works between rclpy nodes
    assert result["reply"] is not None
    assert result["reply"]["success"] is True
    assert result["clean_requests"] == 1


def expected_in_map_frame(n: int, points: int) -> set[tuple[int, ...]]:
    from rolling_bonxai.adapters.pointcloud2 import encode_xyz
    from rolling_bonxai.pipeline import ServerCore
    from tests.ros2.scene import MAP_FRAME, scene_clouds

    params = scene_params()
    with ServerCore(params) as core:
        for pts, stamp in scene_clouds(n, points):
            result = core.on_pointcloud2(encode_xyz(pts, frame_id=MAP_FRAME, stamp_ns=stamp))
            assert result.status == "mapped", result.message
        return voxel_set(core.occupied_voxels(0).points_m, params.occupancy.resolution)
