"""Where the shipped configuration files are: beside the package (pip and colcon both install them there,
as package data) and, after ``colcon build``, also under ``share/lidar_grounding_ros/config/``.

- ``PARAMS_FILE``: ``grounder.yaml``, a ROS 2 parameters file with every node parameter and its default
  (``grounder --ros-args --params-file ...``); ``test/test_config_files.py`` keeps it equal to
  ``node.PARAMETERS``.
- ``RVIZ_CONFIG``: ``grounder.rviz`` (``rviz2 -d ...``): the cloud on ``/LIDAR_TOP``, the grounding box and
  label, fixed frame ``LIDAR_TOP``.
- ``FASTDDS_PROFILE``: the large-data Fast DDS profile (``dds.ros_env`` sets it).

``python -m lidar_grounding_ros.config_files [params|rviz|fastdds]`` prints one path (default: params).
"""
from __future__ import annotations

import sys
from pathlib import Path

from lidar_grounding_ros.dds import FASTDDS_PROFILE

CONFIG_DIR = FASTDDS_PROFILE.parent
PARAMS_FILE = CONFIG_DIR / "grounder.yaml"
RVIZ_CONFIG = CONFIG_DIR / "grounder.rviz"
FILES = {"params": PARAMS_FILE, "rviz": RVIZ_CONFIG, "fastdds": FASTDDS_PROFILE}


def main(argv=None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) > 1 or (args and args[0] not in FILES):
        print(f"usage: python -m lidar_grounding_ros.config_files [{'|'.join(FILES)}]", file=sys.stderr)
        return 2
    print(FILES[args[0] if args else "params"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
