"""`lab_container`: several of the lab's nodes in one OS process, on one executor (ROS 2 composition).

    ros2 run pdtm_ros lab_container --nodes building,hydraulic_actuators --ros-args --params-file FILE

Each node stays a node: its own name, its parameters (its section of the params file and ``/**``), its
topics and QoS, as when it runs alone (``pdtm rig --compose`` relies on that: the ROS graph is the same in
every mode, and ``test/test_contract.py`` checks it).  Messages between nodes of the container go by a
direct hand-off (:mod:`pdtm_ros.ros.intra_process`: the process's participant ignores its own endpoints, and the
siblings' callbacks get the bytes from a queue the spin loop drains), DDS carries them to the other
processes; ``PDTM_CONTAINER_DELIVERY=dds`` uses Fast DDS's intra-process delivery instead, for comparison
(``bench/bench_rig.py``).  The clock master (``building`` or ``hardware_bridge``) is started last: it starts
tick 0 once the others have announced themselves ready.

The recorder is never hosted: it stops last, after the lab, to finalise the bag.

A node that stops by itself (the PDTC when its test is done, or any node failing) stops its siblings, and
the process exits 1 if any of them failed, 0 otherwise, 2 for bad parameters or ``--nodes``, 3 for missing
peers; a crash takes every node of the process with it (``pdtm rig`` names them all).
"""
from __future__ import annotations

import importlib
import sys

# node name -> (module of pdtm_ros.nodes, class)
NODE_CLASSES = {
    "building": ("building", "BuildingNode"),
    "hydraulic_actuators": ("hydraulic_actuators", "HydraulicActuatorsNode"),
    "actuator_controller": ("actuator_controller", "ActuatorControllerNode"),
    "pdtc": ("pdtc", "PdtcNode"),
    "hardware_bridge": ("hardware_bridge", "HardwareBridgeNode"),
}
CLOCK_MASTERS = ("building", "hardware_bridge")  # started last (they wait for the others' readiness)


class UsageError(ValueError):
    """A bad --nodes list."""


def parse_nodes(text: str) -> list[str]:
    """``building,hydraulic_actuators`` -> the node names in start order (clock masters last)."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in NODE_CLASSES]
    if not names or unknown:
        raise UsageError(f"--nodes {text!r}: " + (f"unknown node(s) {', '.join(unknown)}; " if unknown else "empty; ")
                         + f"choose from {', '.join(NODE_CLASSES)} (comma-separated)")
    if len(set(names)) != len(names):
        raise UsageError(f"--nodes {text!r}: a node may be hosted once only")
    if all(n in names for n in CLOCK_MASTERS):
        raise UsageError(f"--nodes {text!r}: building and hardware_bridge are alternative plants; host one")
    return sorted(names, key=lambda n: n in CLOCK_MASTERS)


def node_class(name: str):
    module, cls = NODE_CLASSES[name]
    return getattr(importlib.import_module(f"pdtm_ros.nodes.{module}"), cls)


def split_args(argv: list[str]) -> tuple[str | None, list[str]]:
    """(the --nodes value, the rest for rclpy: --ros-args ...); the container's own options come first."""
    nodes, rest, i = None, [], 0
    while i < len(argv):
        arg = argv[i]
        if arg == "--ros-args":
            rest += argv[i:]
            break
        if arg == "--nodes" and i + 1 < len(argv):
            nodes, i = argv[i + 1], i + 2
            continue
        if arg.startswith("--nodes="):
            nodes, i = arg.split("=", 1)[1], i + 1
            continue
        raise UsageError(f"unexpected argument {arg!r}: lab_container --nodes A,B --ros-args --params-file FILE")
    return nodes, rest


def main(args=None) -> int:
    argv = list(sys.argv[1:] if args is None else args)
    try:
        text, ros_args = split_args(argv)
        if text is None:
            raise UsageError("--nodes A,B,... is required (e.g. --nodes building,hydraulic_actuators)")
        names = parse_nodes(text)
    except UsageError as exc:
        print(f"lab_container: error: {exc}", file=sys.stderr)
        return 2
    from pdtm_ros.ros.runner import run_nodes

    return run_nodes([node_class(n) for n in names], ["lab_container", *ros_args])


if __name__ == "__main__":
    raise SystemExit(main())
