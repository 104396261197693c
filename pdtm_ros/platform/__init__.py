"""What a rig needs of the machine, without ROS: the DDS profile and environment that keep it on this
machine, and real-time scheduling."""
