"""ROS-free physics core of the pseudo-dynamic test method (SI units throughout).

Nothing in this package imports rclpy: it is the single source of the physics
used by the single-process reference run and by every rig node.

Its compiled kernels take ``njit`` from :mod:`pdtm_ros.core.jit_cache` (numba's, with the core's cache
locator installed first); modules without kernels do not import numba, so a process that needs only the
core's plain Python (the recorder, the operator's commands) does not pay for loading it.
"""
