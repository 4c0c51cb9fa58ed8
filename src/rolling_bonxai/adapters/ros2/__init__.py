"""The live ROS 2 node without a ROS install: Cyclone DDS with ROS 2 conventions [ros].

* :mod:`.idl`: IDL classes of the ROS 2 messages the node uses (imports cyclonedds).
* :mod:`.wire`: ROS 2 ↔ DDS names, QoS profiles and type hashes.
* :mod:`.convert`: server outputs → IDL messages, IDL messages → plain inputs.
* :mod:`.node`: :class:`~.node.RollingBonxaiNode`, :func:`~.node.run_node`,
  :func:`~.node.node_command`.
* :mod:`.rclpy_node`: the same server on rclpy, for ROS 2 workspaces.

Nothing here is imported by ``import rolling_bonxai``; the submodules import cyclonedds (the
``ros`` extra) when they are first imported.
"""
