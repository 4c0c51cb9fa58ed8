"""The ament_python package for ROS 2 workspaces: metadata, entry point, launch, parameters."""

from __future__ import annotations

import ast
import xml.etree.ElementTree as ET
from pathlib import Path

from rolling_bonxai.config import load_params
from tests.conftest import SHARED
from tests.ros2.conftest import REPO

AMENT = REPO / "ros2_ws" / "rolling_bonxai_ros"


def test_package_xml_is_an_ament_python_package() -> None:
    root = ET.parse(AMENT / "package.xml").getroot()
    assert root.get("format") == "3"
    assert root.findtext("name") == "rolling_bonxai_ros"
    assert root.findtext("export/build_type") == "ament_python"
    depends = {e.text for e in root.findall("exec_depend")}
    assert {"rclpy", "sensor_msgs", "std_srvs", "visualization_msgs"} <= depends
    assert (AMENT / "resource" / "rolling_bonxai_ros").is_file()


def _setup_call() -> ast.Call:
    tree = ast.parse((AMENT / "setup.py").read_text())
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call)]
    return next(c for c in calls if isinstance(c.func, ast.Name) and c.func.id == "setup")


def test_executable_runs_the_rclpy_backend() -> None:
    setup = _setup_call()
    entry_points = next(k.value for k in setup.keywords if k.arg == "entry_points")
    scripts = ast.literal_eval(entry_points)["console_scripts"]
    assert scripts == ["rolling_bonxai_server_node = rolling_bonxai_ros.server:main"]
    server = ast.parse((AMENT / "rolling_bonxai_ros" / "server.py").read_text())
    imports = [n for n in ast.walk(server) if isinstance(n, ast.ImportFrom)]
    assert any(i.module == "rolling_bonxai.adapters.ros2.rclpy_node" for i in imports)
    from rolling_bonxai.adapters.ros2 import rclpy_node

    assert callable(rclpy_node.main)


def test_launch_file_declares_the_original_arguments() -> None:
    tree = ast.parse((AMENT / "launch" / "rolling_bonxai_mapping.launch.py").read_text())
    declared = {
        c.args[0].value
        for c in ast.walk(tree)
        if isinstance(c, ast.Call)
        and isinstance(c.func, ast.Name)
        and c.func.id == "DeclareLaunchArgument"
        and isinstance(c.args[0], ast.Constant)
    }
    assert declared == {"params_file", "foxglove_port", "use_foxglove"}
    names = {
        k.value.value
        for c in ast.walk(tree)
        if isinstance(c, ast.Call)
        for k in c.keywords
        if k.arg == "name" and isinstance(k.value, ast.Constant)
    }
    assert "rolling_bonxai_server_node" in names  # the key of the parameter file


def test_params_file_is_the_original_and_loads() -> None:
    ours = AMENT / "params" / "rolling_bonxai_params.yaml"
    original = SHARED / "seed" / "rolling_bonxai_params.yaml"
    if original.is_file():
        assert ours.read_bytes() == original.read_bytes()
    params = load_params(ours)
    assert params.topic_in == "/zed/zed_node/point_cloud/cloud_registered"
    assert Path(ours).name in {p.name for p in (AMENT / "params").iterdir()}
