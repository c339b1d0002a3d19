"""Adapters that put dpcr_ros's verdict into other systems' decisions. Each imports its system only in its own
module, so none of them is a requirement of the library or the node (pip extra ``slam`` for kiss_slam.py)."""
