"""ROS 2 output through rmw_zenoh: the daemon's wrenches as ``geometry_msgs/msg/WrenchStamped``
on the keys, attachments and liveliness tokens a ROS 2 host running ``rmw_zenoh_cpp`` reads,
with no ROS installed here (docs/ros2.md).

- :mod:`~ftbridge.daemon.ros2.graph`: names, QoS and liveliness tokens (the ROS graph);
- :mod:`~ftbridge.daemon.ros2.attachment`: the metadata each sample carries;
- :mod:`~ftbridge.daemon.ros2.wrench_cdr`: the CDR payload (rosbags);
- :mod:`~ftbridge.daemon.ros2.publisher`: the node and its publishers on a zenoh session.
"""
