"""natnav's ROS 2 presentation, pure: rmw_zenoh formats, CDR codecs, message mapping.

- :mod:`protocol.ros2.rmw_zenoh`: the key expressions, liveliness tokens, QoS strings,
  GIDs and attachments of ROS 2's Zenoh middleware (rmw_zenoh_cpp) for the release
  named by :data:`protocol.ros2.rmw_zenoh.ROS_DISTRO`;
- :mod:`protocol.ros2.cdr`: CDR serialization of standard ROS 2 types, their RIHS01 type
  hashes and message definitions, all from ``rosbags``;
- :mod:`protocol.ros2.convert`: natnav messages to ROS 2 messages and back
  (``/initialpose`` to a natnav ``SetPose``);
- :mod:`protocol.ros2.topics`: the table of presented topics.

Nothing here opens a session, reads a clock or the environment (docs/ros2.md).
"""
