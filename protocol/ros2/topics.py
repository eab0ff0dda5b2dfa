"""The table of natnav's ROS 2 topics (pure): one row per presented topic.

Relative names are put in the presentation's namespace (``ros2_namespace``, default
``/natnav``: ``pose`` -> ``/natnav/pose``); absolute ones (``/tf``, ``/diagnostics``,
``/initialpose``) are ROS conventions that tools (RViz, tf2, rqt_robot_monitor) use by
default. Each output row names the natnav stream it presents; the node that publishes
that stream publishes the topic (docs/ros2.md has the table for users).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from rosbags.interfaces import Qos

from protocol.ros2.rmw_zenoh import qos


class Direction(StrEnum):
    """Whether natnav publishes the topic or subscribes to it."""

    OUT = "out"
    IN = "in"


@dataclass(frozen=True)
class Topic:
    """One ROS 2 topic of the presentation.

    Attributes:
        name: topic name, relative to the namespace or absolute.
        msgtype: ROS 2 type (``geometry_msgs/msg/PoseWithCovarianceStamped``).
        stream: the natnav stream presented (``pose``), or the one fed for an input.
        direction: natnav publishes (out) or subscribes (in).
        qos: QoS advertised in the liveliness token and the recording.
        description: one line for docs and ``--help``.
    """

    name: str
    msgtype: str
    stream: str
    direction: Direction
    qos: Qos
    description: str


#: Keep-last depth of the sensor and pose topics (rclcpp's default depth).
DEPTH = 10
#: tf2's TransformBroadcaster depth.
TF_DEPTH = 100

POSE = Topic("pose", "geometry_msgs/msg/PoseWithCovarianceStamped", "pose", Direction.OUT,
             qos(DEPTH), "EKF pose of base_link (the laser point) in map, x/y/yaw covariance")
TF = Topic("/tf", "tf2_msgs/msg/TFMessage", "pose", Direction.OUT, qos(TF_DEPTH),
           "map -> base_link (the pose) and base_link -> laser (identity), per pose")
SCAN = Topic("scan", "sensor_msgs/msg/LaserScan", "scan", Direction.OUT, qos(DEPTH),
             "laser scans in frame laser; NaN = no valid return")
ODOMETRY = Topic("odometry", "geometry_msgs/msg/TwistStamped", "odometry", Direction.OUT,
                 qos(DEPTH), "velocity of base_link in base_link from wheel speed and "
                 "steering (vehicle model)")
LANDMARKS = Topic("landmarks", "visualization_msgs/msg/MarkerArray", "landmarks",
                  Direction.OUT, qos(DEPTH),
                  "CSS landmarks of each scan in frame laser: 2-sigma covariance ellipses")
DIAGNOSTICS = Topic("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", "health",
                    Direction.OUT, qos(DEPTH), "each service's health at 1 Hz")
INITIAL_POSE = Topic("/initialpose", "geometry_msgs/msg/PoseWithCovarianceStamped",
                     "set_pose", Direction.IN, qos(DEPTH),
                     "RViz's 2D Pose Estimate: (re)initialises the localizer (frame map)")

#: Every topic, outputs first.
TOPICS: tuple[Topic, ...] = (POSE, TF, SCAN, ODOMETRY, LANDMARKS, DIAGNOSTICS, INITIAL_POSE)


def outputs_of(stream: str) -> tuple[Topic, ...]:
    """The topics presenting natnav stream ``stream`` (empty if none)."""
    return tuple(t for t in TOPICS if t.direction is Direction.OUT and t.stream == stream)
