"""The rig's interfaces that tools need without ROS: names and message layouts (no rclpy here).

Issue 11 gathers every topic and service name, message layout and state field of the rig here (today most
are in :mod:`pdtm_ros.nodes.common`, ``T_...``); this module holds those the launcher, the CLI, the
analysis and the ROS-free layers need so far, so that they import no node module for a name.
"""
from __future__ import annotations

T_DAQ = "/daq/measurement"  # sensor_msgs/JointState: the DAQ, one sample per servo tick

# std_srvs/Trigger services of the controllers (nodes/safety.py): the AC's reset, the PDTC's pause / resume
S_RESET, S_PAUSE, S_RESUME = "/pdtm/reset", "/pdtm/pause", "/pdtm/resume"

# /pdtc/state (std_msgs/Float64MultiArray), per PsD step, n floors:
# [step, t (s), ag (m/s^2), t_daq (s), d (n, m), v (n, m/s), a (n, m/s^2), f_meas (n, N), d_cmd (n, m), x_meas (n, m)]
STATE_FIELDS = ("step", "t", "ag", "t_daq", "d", "v", "a", "f_meas", "d_cmd", "x_meas")
_SCALARS = ("step", "t", "ag", "t_daq")


def state_layout(n: int) -> dict[str, slice]:
    """Where each field of /pdtc/state sits in its data array (n floors)."""
    out, i = {}, 0
    for name in STATE_FIELDS:
        size = 1 if name in _SCALARS else n
        out[name] = slice(i, i + size)
        i += size
    return out


def state_size(n: int) -> int:
    return len(_SCALARS) + (len(STATE_FIELDS) - len(_SCALARS)) * n
