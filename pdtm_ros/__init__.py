"""pdtm_ros: a ROS 2 emulator of a pseudo-dynamic (PsD) structural test lab.

``pdtm_ros.core`` is the ROS-free physics core (numpy/scipy/numba, SI units);
``pdtm_ros.nodes`` are the ROS 2 node executables, thin adapters around it, on the
rclpy layer ``pdtm_ros.ros``; ``pdtm_ros.launch`` starts and talks to a rig;
``pdtm_ros.cli`` is the ``pdtm`` command (docs/layout.md).
"""

__version__ = "0.1.0"
