"""ROS 2 wrapper package: the node lives in ``rolling_bonxai.adapters.ros2.rclpy_node``."""
