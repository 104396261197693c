"""The rig's process topology: which nodes a rig has, in start order, and which share an OS process
(``--compose``); ``--plant bridge`` puts the lab device and the hardware_bridge node in the emulated plant's place."""
from __future__ import annotations

from pdtm_ros.params.config import ConfigError

NODE_ORDER = ("recorder", "building", "hydraulic_actuators", "actuator_controller", "pdtc")
# --plant bridge: the lab device (a plain process) and the hardware_bridge node replace the emulated plant
BRIDGE_PLANT = {"building": "lab_device", "hydraulic_actuators": "hardware_bridge"}

COMPOSE_MODES = ("plant", "none", "all")
# process name of the container of each compose mode, and the nodes it would host
CONTAINERS = {"plant": ("plant", ("building", "hydraulic_actuators")),
              "all": ("lab", ("pdtc", "actuator_controller", "hydraulic_actuators", "building", "hardware_bridge"))}


def rig_nodes(ac: str, plant: str = "ros", controller: str = "pdtc") -> list[str]:
    """Nodes of a rig, in start order (the recorder first, the PDTC last); ``controller`` 'site_server':
    the OpenSees site (pdtm site) in the PDTC's place."""
    if ac == "ideal":
        return ["recorder", "building", controller]
    return [controller if n == "pdtc" else BRIDGE_PLANT.get(n, n) if plant == "bridge" else n for n in NODE_ORDER]


def rig_processes(ac: str, plant: str = "ros", compose: str = "none",
                  controller: str = "pdtc") -> list[tuple[str, tuple[str, ...]]]:
    """(process name, the nodes it hosts) of a rig, in start order.  ``compose`` 'none': one process per
    node; 'plant': building + hydraulic_actuators in one ``lab_container`` process named ``plant`` (the
    specimen and the actuators bolted to it; nothing to compose with --plant bridge or the ideal AC, which
    has no actuators node); 'all': every node but the recorder (and the lab device, not a ROS node) in one
    process named ``lab``."""
    if compose not in COMPOSE_MODES:
        raise ConfigError(f"--compose {compose!r}: choose one of {', '.join(COMPOSE_MODES)}")
    nodes = rig_nodes(ac, plant, controller)
    hosted = [n for n in nodes if compose != "none" and n in CONTAINERS[compose][1]]
    if len(hosted) < 2:
        return [(n, (n,)) for n in nodes]
    name = CONTAINERS[compose][0]
    out, placed = [], False
    for n in nodes:
        if n not in hosted:
            out.append((n, (n,)))
        elif not placed:
            out.append((name, tuple(hosted)))
            placed = True
    return out
