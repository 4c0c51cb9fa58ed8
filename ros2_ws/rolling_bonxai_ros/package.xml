<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>rolling_bonxai_ros</name>
  <version>0.1.0</version>
  <description>
    Rolling, chunked, disk-backed occupancy mapping (rolling-bonxai, Python) as a ROS 2 node:
    PointCloud2 and TF in, the original Rolling-Bonxai topics, QoS and clean-memory service out.
    The mapping library is the pip package rolling-bonxai (pip install "rolling-bonxai[ros]").
  </description>
  <maintainer email="rolling-bonxai@example.invalid">rolling-bonxai maintainers</maintainer>
  <license>MIT</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <!-- Build the original's rolling_bonxai_msgs in the same workspace to get the three
       statistics topics; without it they are skipped with a warning. foxglove_bridge is
       only started by the launch file when use_foxglove is true. -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
