"""Hardware in the loop: the framed link to a lab device and the ROS-free emulated lab device behind it."""
