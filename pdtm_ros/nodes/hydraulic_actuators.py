"""`hydraulic_actuators` node: eq. (3) with the valve model (core :class:`HydraulicActuators`).

Inputs: servo-valve currents (``/ac/valve_current``, effort in A) and the
piston positions the specimen moves them to (``/building/position``, m).
Output: actuator forces (``/actuators/force``, effort in N, stamped with the
tick of the position they act at).

Sim clock: tick k is computed once x_{k+1} and the current the AC computed
from DAQ sample k-1 are there (the AC's output reaches the valves one period
after its sample, as in the reference run).  Real clock: every new position
is answered at once with the newest current (as a real actuator integrates
whatever its valve gets), unless that current answers a DAQ sample more than
``current_lag_max`` (default 2 ms: 2 ticks at 1024 Hz, 4 at 2048 Hz) before the
tick: then the position waits for a fresher current (counted), so an AC held up by this machine never makes the
valves hold a stale current past the loop's delay margin
(:class:`pdtm_ros.core.plant.ValveHold`, as in the lab device), for at most
``current_wait_max`` (default 20 ms; then on what it holds, whether or not a current comes: DAQ samples lost
on the way, an AC gone).  The node follows the specimen's tick in both clocks (each position is the
building's tick); the clock mode is a strategy chosen once: :class:`_PairedValves` or :class:`_HeldValves`.
The force stream is a lifecycle publisher (:meth:`~pdtm_ros.ros.lab_node.LabNode.create_servo_publisher`):
until the node's activation it publishes nothing.
"""
from __future__ import annotations

import time
from collections import deque

import numpy as np
from sensor_msgs.msg import JointState

from pdtm_ros.params import assembly
from pdtm_ros.core.faults import TopicFaults
from pdtm_ros.core.plant import PlantActuators, current_out_of_turn
from pdtm_ros.core.servo_driver import Durations
from pdtm_ros.interfaces import T_CURRENT, T_FORCE, T_POSITION
from pdtm_ros.ros.lab_node import LabNode
from pdtm_ros.ros.runner import run_node
from pdtm_ros.core.warm_up import warm_up
from pdtm_ros.ros.servo_cdr import JointStateWire, Sample


class _PairedValves:
    """Sim clock: tick k pairs x_{k+1} with the current of DAQ sample k-1 (zero current at tick 0)."""

    def __init__(self, node: "HydraulicActuatorsNode"):
        self.node, self.ticks = node, node.ticks
        self.currents: deque = deque()
        self.positions: deque = deque()

    def on_current(self, msg: Sample) -> None:
        self.currents.append(msg)
        self.advance()

    def on_position(self, msg: Sample) -> None:
        self.positions.append(msg)
        self.advance()

    def advance(self) -> None:
        while self.positions:
            k = self.ticks.tick_of_ns(self.positions[0].stamp_ns) - 1
            if k == 0:
                u = np.zeros(self.node.n)
            else:
                if not self.currents:
                    return
                why = current_out_of_turn(self.ticks.tick_of_ns(self.currents[0].stamp_ns), k)
                if why:
                    self.node.abort(why)
                    return
                u = self.currents.popleft().effort
            self.node.step(u, self.positions.popleft())

    def attend(self, wait: float) -> float:
        return wait

    def figures(self) -> dict:
        return {}


class _HeldValves:
    """Real clock: the valves' hold of the newest current (ValveHold); the stamp (ns) of tick 0 on the DAQ's
    grid, the tick of the last position answered (x_j: interval j is next), a position waiting for a
    fresher current and how long such waits took."""

    def __init__(self, node: "HydraulicActuatorsNode"):
        self.node, self.ticks = node, node.ticks
        lag_max = assembly.valve_hold_ticks(node.cfg, "hydraulic_actuators")
        if lag_max and TopicFaults(node.fault_plan, T_CURRENT):
            lag_max = 0  # a rehearsal of late or lost valve currents: their effect on the loop is the point
            node.get_logger().info(f"the fault plan delays or drops {T_CURRENT}: the valves hold the newest "
                                   "current however old (no current_lag_max)")
        self.hold = assembly.valve_hold(node.cfg, "hydraulic_actuators", lag_max)
        self.tick0_ns = None
        self.interval = None
        self.waiting: Sample | None = None
        self.wait_s = Durations()

    def on_current(self, msg: Sample) -> None:
        if self.tick0_ns is None:
            return  # (no position yet: the valves hold zero)
        self.hold.take(self.grid_tick(msg.stamp_ns), msg.effort)
        self.release_waiting()

    def on_position(self, msg: Sample) -> None:
        if self.tick0_ns is None:  # x_1, tick 0's: the grid starts
            self.tick0_ns, self.interval = msg.stamp_ns - round(self.ticks.h * 1e9), 0
        if self.hold.ready(self.interval, time.monotonic()):
            self.step(msg)
        else:
            self.waiting = msg

    def release_waiting(self) -> None:
        """Step the position waiting for a fresher current once the hold lets it run (a fresher current
        came, or it waited ``ValveHold.wait_max``)."""
        if self.waiting is not None and self.hold.ready(self.interval, time.monotonic()):
            self.wait_s.add(self.hold.waited)
            pos, self.waiting = self.waiting, None
            self.step(pos)

    def step(self, pos: Sample) -> None:
        self.interval = self.grid_tick(pos.stamp_ns)  # x_{j+1}: interval j+1 is next
        self.node.step(self.hold.u, pos)

    def grid_tick(self, stamp_ns: int) -> int:
        """The tick of a stamp on the DAQ's grid (tick 0 the plant's first)."""
        return round((stamp_ns - self.tick0_ns) * 1e-9 * self.ticks.rate)

    def attend(self, wait: float) -> float:
        """A position that has waited its limit runs on the current held even if no current comes at all
        (an AC gone)."""
        self.release_waiting()
        deadline = self.hold.deadline()
        return wait if deadline is None else min(wait, deadline - time.monotonic())

    def figures(self) -> dict:
        return {"waits for a fresher current": self.hold.waits, "waits given up": self.hold.gave_up,
                "wait for a current p99 s": self.wait_s.percentile(99), "wait for a current max s": self.wait_s.max}


class HydraulicActuatorsNode(LabNode):
    section = "hydraulic_actuators"

    def __init__(self):
        super().__init__("hydraulic_actuators")

    def configure(self) -> None:
        # the actuators' half of the emulated plant (core/plant.py); the specimen's half is the building node's
        self.plant = PlantActuators(assembly.make_actuators(self.cfg), self.fault_plan)
        self.actuators = self.plant.model
        self.pub = self.create_servo_publisher(JointState, T_FORCE, self.servo_qos)
        # servo messages as CDR bytes (ros/servo_cdr.py)
        self.sub_u = self.servo_subscription(JointState, T_CURRENT, self.on_current)  # (or the compiled plant's)
        self.sub_x = self.create_subscription(JointState, T_POSITION, self.on_position, self.servo_qos, raw=True)
        self.current_wire = JointStateWire(self.names, ("effort",))
        self.position_wire = JointStateWire(self.names, ("position",))
        self.force_wire = JointStateWire(self.names, ("position", "effort"))
        self.k = 0
        self.valves = (_PairedValves if self.sim else _HeldValves)(self)
        warm_up(self.n, self.ticks.h, self.actuators)  # load the compiled kernel before tick 0

    def start(self):
        yield from self.wait_for_peers([(self.pub, 1 + self.recorder_reads(T_FORCE))], [(self.sub_u, 1), (self.sub_x, 1)],
                            self.peer_timeout)

    def on_current(self, data: bytes) -> None:
        self.valves.on_current(self.current_wire.decode(data))

    def on_position(self, data: bytes) -> None:
        self.valves.on_position(self.position_wire.decode(data))

    def attend(self) -> float:
        """The spin loop's wake-up, and the valves' (a position waiting for a fresher current)."""
        return self.valves.attend(super().attend())

    def step(self, u: np.ndarray, pos: Sample) -> None:
        x = pos.position
        force = self.plant.actuate(u, x)
        self.send(self.pub, self.force_wire.encode(pos.stamp_ns, position=x, effort=force), T_FORCE)
        self.k += 1

    def figures(self) -> dict:
        rep = super().figures()
        rep.update({"ticks": self.k, "valve saturated ticks": self.actuators.saturated_ticks,
                    "stroke exceeded ticks": self.actuators.stroke_exceeded, **self.valves.figures()})
        return rep


def main(args=None) -> int:
    return run_node(HydraulicActuatorsNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
