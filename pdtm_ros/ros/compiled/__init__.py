"""The compiled servo path: a servo process's per-tick loop in numba's nopython mode, on rcl through ctypes.

* :mod:`pdtm_ros.ros.rcl_direct` — rcl's wait set, serialized take and publish, called from compiled code,
  on the subscriptions and publishers rclpy made for the node (the graph is rclpy's), with the start-up
  check of the library versions and struct layouts it assumes;
* :mod:`.cdr` — the servo messages' CDR bytes written and read in compiled code (the layouts of
  :class:`pdtm_ros.ros.servo_cdr.JointStateWire`, byte for byte);
* :mod:`.plant_loop` — the composed plant's servo loop (the ``building`` and ``hydraulic_actuators``
  nodes of one process), on the core's kernels (:mod:`pdtm_ros.core.fused_servo` inlines the same ones).
"""
from __future__ import annotations

import os

from pdtm_ros.interfaces import SERVO_ENV, SERVO_PATHS

PLANT_NODES = frozenset(("building", "hydraulic_actuators"))  # the nodes the compiled plant loop runs


def servo_path(env=None) -> str:
    """The servo path asked for (``PDTM_SERVO``: python, the default, or compiled); ValueError if neither."""
    value = (os.environ if env is None else env).get(SERVO_ENV, "python")
    if value not in SERVO_PATHS:
        raise ValueError(f"{SERVO_ENV}={value!r}: use python (the default) or compiled")
    return value


def unsupported(shared: dict, nodes) -> str | None:
    """Why a process hosting ``nodes`` (names) with the shared parameters ``shared`` (clock_mode, ac_mode,
    fault_plan) cannot run a compiled servo loop (None: it can).  Today's one: the composed plant's, in sim
    clock, with the realistic AC and no fault plan (the faults run on the Python path)."""
    if shared["clock_mode"] != "sim":
        return "the compiled plant loop runs in sim clock only; real clock runs the Python path (--servo python)"
    if shared["ac_mode"] != "realistic":
        return "the compiled plant loop needs the realistic AC (the ideal AC has no servo-rate plant)"
    if shared["fault_plan"]:
        return "the compiled plant loop injects no faults; a fault plan runs on the Python path (--servo python)"
    if set(nodes) != PLANT_NODES:
        return (f"the compiled servo loop runs the composed plant (building and hydraulic_actuators in one "
                f"process: --compose plant), not {', '.join(nodes) or 'no node'}")
    return None
