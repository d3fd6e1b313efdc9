"""ROS-free core of the reconstructability-guided drone planner."""
