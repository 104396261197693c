"""The compiled servo path: a servo process's per-tick loop in numba's nopython mode, on rcl through ctypes.

* :mod:`pdtm_ros.ros.rcl_direct` — rcl's wait set, serialized take and publish, called from compiled code,
  on the subscriptions and publishers rclpy made for the node (the graph is rclpy's), with the start-up
  check of the library versions and struct layouts it assumes;
* :mod:`.cdr` — the servo messages' CDR bytes written and read in compiled code (the layouts of
  :class:`pdtm_ros.ros.servo_cdr.JointStateWire`, byte for byte);
* :mod:`.servo_io` — what every loop does on rcl (publish with the back-pressure rule, take in turn), their
  status words, and the Python side they share (rcl objects, thread, failure);
* :mod:`.plant_loop` — the composed plant's servo loop (the ``building`` and ``hydraulic_actuators``
  nodes of one process), on the core's kernels (:mod:`pdtm_ros.core.fused_servo` inlines the same ones);
* :mod:`.ac_loop` — the actuator controller's servo loop (the node alone in its process), on the same
  kernels, its step protocol left to :class:`~pdtm_ros.core.ac_sequencer.AcSequencer`;
* :mod:`.recorder_take` — the recorder's take of the servo streams (no loop: one compiled call per batch,
  which the node makes itself).

``PDTM_SERVO`` is per process: the launcher gives ``compiled`` to the processes whose nodes have a compiled
loop (:func:`loop_of`) and ``python`` to the others (:func:`process_servo_path`).
"""
from __future__ import annotations

import os

from pdtm_ros.interfaces import SERVO_ENV, SERVO_PATHS

PLANT_NODES = frozenset(("building", "hydraulic_actuators"))  # the nodes the compiled plant loop runs
AC_NODES = frozenset(("actuator_controller",))  # the node the compiled AC loop runs
RECORDER_NODES = frozenset(("recorder",))  # the node whose servo-rate readers a compiled take empties
LOOPS = {PLANT_NODES: "plant", AC_NODES: "ac", RECORDER_NODES: "recorder"}  # a process's nodes -> its compiled path
SERVO_NODES = PLANT_NODES | AC_NODES  # the nodes that tick at the servo rate


def servo_path(env=None) -> str:
    """The servo path asked for (``PDTM_SERVO``: python, the default, or compiled); ValueError if neither."""
    value = (os.environ if env is None else env).get(SERVO_ENV, "python")
    if value not in SERVO_PATHS:
        raise ValueError(f"{SERVO_ENV}={value!r}: use python (the default) or compiled")
    return value


def loop_of(nodes) -> str | None:
    """The compiled loop of a process hosting ``nodes`` (names): 'plant' (building and hydraulic_actuators),
    'ac' (the actuator_controller alone), 'recorder' (its compiled take), or None (none: its nodes run their
    Python path)."""
    return LOOPS.get(frozenset(nodes))


def process_servo_path(nodes, asked: str) -> str:
    """``PDTM_SERVO`` of a rig's process hosting ``nodes`` when the rig asks for ``asked``: compiled only where
    a compiled loop runs them (:func:`loop_of`)."""
    return "compiled" if asked == "compiled" and loop_of(nodes) else "python"


def no_loop(nodes) -> str | None:
    """Why a process hosting ``nodes`` cannot be given ``PDTM_SERVO=compiled`` (None: it can): servo nodes that
    no compiled loop runs together."""
    if not SERVO_NODES & set(nodes) or loop_of(nodes):
        return None
    return (f"no compiled servo loop runs {', '.join(nodes)} in one process (the compiled loops run the composed "
            "plant, building and hydraulic_actuators, and the actuator_controller alone)")


def unsupported(shared: dict, processes) -> str | None:
    """Why a rig whose processes host ``processes`` (tuples of node names), with the shared parameters ``shared``
    (clock_mode, ac_mode, fault_plan), cannot run ``--servo compiled`` (None: it can).  The compiled loops run
    in sim clock, with no fault plan (the faults run on the Python path); each runs the nodes of one process
    (:func:`loop_of`): the AC alone in its process, the composed plant and the recorder's take; a building or
    hydraulic_actuators alone in its process runs its Python path (``--compose none``), as does the hardware
    bridge (``--plant bridge``: it ticks at the lab device's pace).  The ideal AC has no
    servo-rate loop (its building imposes each command once a step, alone in its process): its rig runs the
    Python path but for the recorder's compiled take."""
    if shared["clock_mode"] != "sim":
        return "the compiled servo loops run in sim clock only; real clock runs the Python path (--servo python)"
    if shared["fault_plan"]:
        return "the compiled servo loops inject no faults; a fault plan runs on the Python path (--servo python)"
    processes = [tuple(nodes) for nodes in processes]
    for nodes in processes:
        if no_loop(nodes) and not set(nodes) < PLANT_NODES:
            return (f"{no_loop(nodes)}: the AC and the plant in one process (--compose all) need a fused loop, "
                    "not there yet; use --compose plant or none")
    if not any(loop_of(nodes) for nodes in processes):
        return ("no process of this rig has a compiled servo loop (the composed plant, building and "
                f"hydraulic_actuators, or the actuator_controller alone), not {processes}")
    return None
