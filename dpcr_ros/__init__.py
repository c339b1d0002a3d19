"""dpcr_ros: Decision PCR registration verification (ICCV 2025) for ROS 2.

The library (everything outside ``dpcr_ros.ros``) never imports rclpy.
"""

__version__ = "0.1.0"
