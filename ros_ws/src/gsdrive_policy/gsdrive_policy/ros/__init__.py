"""ROS 2 shells of the policy."""
