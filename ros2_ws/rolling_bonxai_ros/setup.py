"""ament_python package of the rolling-bonxai ROS 2 node (``colcon build``)."""

from glob import glob

from setuptools import setup

PACKAGE = "rolling_bonxai_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=[PACKAGE],
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/params", glob("params/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools", "rolling-bonxai[ros]"],
    zip_safe=True,
    maintainer="rolling-bonxai maintainers",
    maintainer_email="rolling-bonxai@example.invalid",
    description="rolling-bonxai occupancy mapping as a ROS 2 node (rclpy)",
    license="MIT",
    entry_points={
        "console_scripts": [
            "rolling_bonxai_server_node = rolling_bonxai_ros.server:main",
        ],
    },
)
