"""ROS 2 over Zenoh, and MCAP recordings (optional extra ``ros``).

* :mod:`~harvester.app.ros.messages`: the messages, built once for both.
* :mod:`~harvester.app.ros.bridge`: ``--ros``, a Zenoh session publishing them with the
  key expressions of rmw_zenoh, and serving the control commands as a queryable.
* :mod:`~harvester.app.ros.recorder`: ``--record FILE.mcap``, the same messages plus the
  camera images, each target's point cloud and the tool paths, in MCAP.
* :mod:`~harvester.app.ros.hooks`: how both hook into a harvest run.
"""
