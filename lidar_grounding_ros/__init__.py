"""ROS 2 grounder node, message conversion and bag tools."""
