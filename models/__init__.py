"""Torch modules and box geometry for LiDAR grounding (no ROS, no file I/O)."""
