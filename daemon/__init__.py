"""The bridge daemon and its commands, by role.

- :mod:`~ftbridge.daemon.wire`: the messages, their protobuf and JSON forms, and the names of
  topics, tokens and services (imports nothing of the daemon);
- :mod:`~ftbridge.daemon.runtime`: ``ftbridge run`` -- pipeline, clocks, pose sync, outputs
  (zenoh, Foxglove), services, recorder, scheduling, systemd;
- :mod:`~ftbridge.daemon.ros2`: the ROS 2 node through rmw_zenoh;
- :mod:`~ftbridge.daemon.offline`: replay, export/import, identify, analyze, monitor;
- :mod:`~ftbridge.daemon.calibrate`: ``ftbridge calibrate``;
- :mod:`~ftbridge.daemon.demo`: ``ftbridge demo``, ``sim`` and ``bench``;
- here: what every role shares -- the command line, the configuration, the calibration file,
  the tool library, child processes, terminal lines and result files.
"""
