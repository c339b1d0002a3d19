"""The ROS 2 face of dpcr_ros: PointCloud2 conversion, stamp synchroniser, verifier_node, bag tools, demo.

The only subpackage that imports rclpy; everything here converts messages and parameters and calls the library.
"""
