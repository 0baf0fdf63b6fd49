"""The thin ROS 2 layer: message conversion, point clouds, synchronisation, nodes.

Modules (imported explicitly; this package does not import them eagerly):

* :mod:`.image_conversion` - ``sensor_msgs/Image`` <-> numpy (no cv_bridge).
* :mod:`.depth_io` - ERP depth map -> ``sensor_msgs/Image`` (REP 118).
* :mod:`.pointcloud` - ERP depth -> REP 103 points -> ``sensor_msgs/PointCloud2``.
* :mod:`.sync` - approximate-time synchroniser for N streams (pure Python).
"""
