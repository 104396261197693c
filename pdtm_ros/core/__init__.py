"""ROS-free physics core of the pseudo-dynamic test method (SI units throughout).

Nothing in this package imports rclpy: it is the single source of the physics
used by the single-process reference run and by every rig node.
"""

from pdtm_ros.core import jit_cache

jit_cache.install()
