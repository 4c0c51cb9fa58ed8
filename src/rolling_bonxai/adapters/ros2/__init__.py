"""The live ROS 2 node, with or without a ROS install [ros].

* :mod:`.idl`: Cyclone DDS IDL classes of the ROS 2 messages the node uses.
* :mod:`.wire`: ROS 2 ↔ DDS names, QoS profiles, type hashes, GUIDs.
* :mod:`.convert`: server outputs → IDL messages.
* :mod:`.live`: the transport-neutral part (mailbox, mapping and output threads).
* :mod:`.node`: :class:`~.node.RollingBonxaiNode` on Cyclone DDS, :func:`~.node.run_node`.
* :mod:`.command`: :func:`~.command.node_command`, what ``rolling-bonxai node`` runs.
* :mod:`.rclpy_node`: the same server on rclpy, for ROS 2 workspaces.

``import rolling_bonxai`` imports none of this. The submodules import cyclonedds (the
``ros`` extra) or rclpy only when they are used.
"""
