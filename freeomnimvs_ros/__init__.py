"""FreeOmniMVS for ROS 2: 360-degree ERP depth from four fisheye cameras.

``freeomnimvs_ros.core`` is ROS-free (numpy + torch); ``freeomnimvs_ros.ros``
is the ROS 2 layer on top of it.
"""

__version__ = "0.1.0"
