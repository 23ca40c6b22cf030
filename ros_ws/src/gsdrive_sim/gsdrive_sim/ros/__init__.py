"""ROS 2 shells of the simulator."""
