"""What the TVC packages share; every module but :mod:`tvc_common.ros_runtime` is pure Python
(no rclpy), so the cores stay testable without ROS."""
