"""ROS-free core: geometry, data, model, inference, training and evaluation.

Nothing below this package imports rclpy or ROS message types.
"""
