"""`hydraulic_actuators` node: eq. (3) with the valve model (core :class:`HydraulicActuators`).

Inputs: servo-valve currents (``/ac/valve_current``, effort in A) and the
piston positions the specimen moves them to (``/building/position``, m).
Output: actuator forces (``/actuators/force``, effort in N, stamped with the
tick of the position they act at).

Sim clock: tick k is computed once x_{k+1} and the current the AC computed
from DAQ sample k-1 are there (the AC's output reaches the valves one period
after its sample, as in the reference run).  Real clock: every new position
is answered at once with the newest current (as a real actuator integrates
whatever its valve gets).
"""
from __future__ import annotations

from collections import deque

import numpy as np
from sensor_msgs.msg import JointState

from pdtm_ros.params import assembly
from pdtm_ros.core.plant import PlantActuators
from pdtm_ros.interfaces import T_CURRENT, T_FORCE, T_POSITION
from pdtm_ros.nodes.lab_node import LabNode
from pdtm_ros.nodes.runner import run_node
from pdtm_ros.core.warm_up import warm_up
from pdtm_ros.nodes.wire import JointStateWire, Sample


class HydraulicActuatorsNode(LabNode):
    section = "hydraulic_actuators"

    def __init__(self):
        super().__init__("hydraulic_actuators")
        # the actuators' half of the emulated plant (core/plant.py); the specimen's half is the building node's
        self.plant = PlantActuators(assembly.make_actuators(self.cfg), self.fault_plan)
        self.actuators = self.plant.model
        self.pub = self.create_publisher(JointState, T_FORCE, self.servo_qos)
        # servo messages as CDR bytes (nodes/wire.py)
        self.sub_u = self.create_subscription(JointState, T_CURRENT, self.on_current, self.servo_qos, raw=True)
        self.sub_x = self.create_subscription(JointState, T_POSITION, self.on_position, self.servo_qos, raw=True)
        self.current_wire = JointStateWire(self.names, ("effort",))
        self.position_wire = JointStateWire(self.names, ("position",))
        self.force_wire = JointStateWire(self.names, ("position", "effort"))
        self.currents: deque = deque()
        self.positions: deque = deque()
        self.u = np.zeros(self.n)
        self.k = 0
        warm_up(self.n, self.ticks.h, self.actuators)  # load the compiled kernel before tick 0

    def start(self) -> None:
        rec = int(self.recording)
        self.wait_for_peers([(self.pub, 1 + rec)], [(self.sub_u, 1), (self.sub_x, 1)], self.peer_timeout)

    def on_current(self, data: bytes) -> None:
        msg = self.current_wire.decode(data)
        if self.sim:
            self.currents.append(msg)
            self.advance()
        else:
            self.u = msg.effort

    def on_position(self, data: bytes) -> None:
        msg = self.position_wire.decode(data)
        if self.sim:
            self.positions.append(msg)
            self.advance()
        else:
            self.step(self.u, msg)

    def advance(self) -> None:
        """Sim: tick k pairs x_{k+1} with the current of DAQ sample k-1 (zero current at tick 0)."""
        while self.positions:
            k = self.ticks.tick_of_ns(self.positions[0].stamp_ns) - 1
            if k == 0:
                u = np.zeros(self.n)
            else:
                if not self.currents:
                    return
                ku = self.ticks.tick_of_ns(self.currents[0].stamp_ns)
                if ku != k - 1:
                    self.abort(f"valve current of DAQ sample {ku} arrived when tick {k} needed sample {k - 1}")
                    return
                u = self.currents.popleft().effort
            self.step(u, self.positions.popleft())

    def step(self, u: np.ndarray, pos: Sample) -> None:
        x = pos.position
        force = self.plant.actuate(u, x)
        self.send(self.pub, self.force_wire.encode(pos.stamp_ns, position=x, effort=force), T_FORCE)
        self.k += 1

    def figures(self) -> dict:
        rep = super().figures()
        rep.update({"ticks": self.k, "valve saturated ticks": self.actuators.saturated_ticks,
                    "stroke exceeded ticks": self.actuators.stroke_exceeded})
        return rep


def main(args=None) -> int:
    return run_node(HydraulicActuatorsNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
