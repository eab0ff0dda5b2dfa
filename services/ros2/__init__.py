"""natnav's ROS 2 presentation on Zenoh: rmw_zenoh publishers, tokens and subscriptions.

:class:`services.ros2.presentation.Presentation` is what a service node
(:class:`services.runtime.node.Node`) uses when its config has ``ros2 = true``: every
natnav message it publishes is also put, as CDR, on the rmw_zenoh key of its ROS 2
topic, so ROS 2 tools on rmw_zenoh see natnav with no bridge process (docs/ros2.md).
The formats are in :mod:`protocol.ros2`.
"""
