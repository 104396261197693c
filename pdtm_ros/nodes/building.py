"""`building` node: the instrumented specimen.

Physical dynamics under the actuator forces (core :class:`SpecimenDynamics`,
Q-hyst stories) and the DAQ (core :class:`Instruments`).  It publishes what a
DAQ would (``/daq/measurement``: position = displacement transducers in m,
effort = load cells in N), the piston positions the actuators are attached to
(``/building/position``) and, for analysis only, the true state
(``/building/true_state``: position m, velocity m/s, effort = restoring force
F(x) in N).  In sim mode it is the rig's clock master: it publishes
``/clock`` and starts tick k+1 when the actuator forces of tick k+1 arrive.
With ``ac_mode: ideal`` it imposes each PsD command exactly.  Its tick is run by the servo driver of its
clock mode (:mod:`pdtm_ros.core.servo_driver`: the lockstep, or deadlines in real clock).  Its servo streams
are lifecycle publishers (:meth:`~pdtm_ros.ros.lab_node.LabNode.create_servo_publisher`): until its activation
the building publishes nothing on them.
"""
from __future__ import annotations

import numpy as np
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from pdtm_ros.params import assembly
from pdtm_ros.core.building import SpecimenDynamics
from pdtm_ros.core.plant import PlantSpecimen
from pdtm_ros.core.servo_driver import OutOfStep
from pdtm_ros.interfaces import (T_CLOCK, T_COMMAND, T_DAQ, T_FORCE, T_POSITION, T_TRUE_STATE, daq_readers,
                                 required_peers)
from pdtm_ros.ros.lab_node import LabNode, as_array
from pdtm_ros.ros.qos import STEP_QOS
from pdtm_ros.ros.runner import run_node
from pdtm_ros.core.warm_up import warm_up
from pdtm_ros.ros.ready import ReadyPeers
from pdtm_ros.ros.servo_cdr import ClockWire, JointStateWire


class BuildingNode(LabNode):
    section = "building"

    def __init__(self):
        super().__init__("building")

    def configure(self) -> None:
        cfg = self.cfg
        self.ideal = cfg.shared["ac_mode"] == "ideal"
        self.building = assembly.make_building(cfg)
        self.instruments = assembly.make_instruments(cfg)
        # the specimen half of the emulated plant (core/plant.py); the actuators' half is their node's
        self.plant = PlantSpecimen(SpecimenDynamics(self.building, self.ticks.h), self.instruments, self.fault_plan)
        self.specimen = self.plant.dynamics
        self.force = np.zeros(self.n)  # actuator forces acting now, N
        self.force_fresh = False
        self.k = 0
        self.pub_daq = self.create_servo_publisher(JointState, T_DAQ, self.servo_qos)
        self.pub_true = self.create_servo_publisher(JointState, T_TRUE_STATE, self.servo_qos)
        self.pub_clock = self.create_servo_publisher(Clock, T_CLOCK, self.servo_qos) if self.sim else None
        # servo messages go out as ready CDR bytes (ros/servo_cdr.py: far cheaper than message objects)
        self.daq_wire = JointStateWire(self.names, ("position", "effort"))
        self.true_wire = JointStateWire(self.names, ("position", "velocity", "effort"))
        self.position_wire = JointStateWire(self.names, ("position",))
        self.force_wire = JointStateWire(self.names, ("position", "effort"))
        self.clock_wire = ClockWire()
        self.inject_faults_on(T_DAQ)
        self.ready = ReadyPeers(self)
        if self.ideal:
            self.pub_pos = None
            self.sub = self.create_subscription(JointTrajectory, T_COMMAND, self.on_command, STEP_QOS)
            self.step_ticks = assembly.make_schedule(cfg).ticks
            self.imposed = np.zeros(self.n)
            tick_fn = self.tick_ideal
        else:
            self.pub_pos = self.create_servo_publisher(JointState, T_POSITION, self.servo_qos)
            self.sub = self.create_subscription(JointState, T_FORCE, self.on_force, self.servo_qos, raw=True)
            tick_fn = self.tick
        self.loop = self.servo_driver(tick_fn, in_order=not self.ideal)  # (an ideal AC's ticks jump by steps)
        warm_up(self.n, self.ticks.h, self.building, self.instruments)  # tick 0 does not pay for loading them

    def start(self):
        """Wait until every reader and peer is there, then sample tick 0 (and start the clock)."""
        peers = required_peers(self.cfg)
        pubs = [(self.pub_daq, daq_readers(self.cfg)), (self.pub_true, self.recorder_reads(T_TRUE_STATE))]
        if self.pub_pos is not None:
            pubs.append((self.pub_pos, 1 + self.recorder_reads(T_POSITION)))
        if self.pub_clock is not None:  # the recorder's /clock reader, or it misses the first ticks' time
            pubs.append((self.pub_clock, self.recorder_reads(T_CLOCK)))
        yield from self.wait_for_peers(pubs, [(self.sub, 1)], timeout=self.peer_timeout)
        yield from self.ready.wait(peers, self.peer_timeout)
        self.get_logger().info(f"peers ready ({', '.join(sorted(peers))}): tick 0")
        self.loop.start(self.now_ns())  # real clock: tick 0 is now; the DAQ stamps its samples on this grid
        if self.ideal:
            self.restoring = self.building.impose(self.imposed)
            self.publish_sample(0, self.imposed, self.restoring)
        elif self.compiled is not None:
            self.compiled.start()  # the composed plant's compiled loop: tick 0 now, and every tick after it
        else:
            self.loop.inputs_in(0)  # sim: tick 0 now (real: at its deadline)

    # -- realistic AC: the servo-rate plant ------------------------------------------------------
    def publish_tick(self) -> None:
        """Steps 1 and 3 of the servo tick: the DAQ sample of tick k, then the predicted x_{k+1}.

        Both are computed first; then what the next node waits for goes out first: the position (the
        actuators need it now), the DAQ (the AC's answer reaches the valves only one tick later),
        and last the true state and /clock, which only the recorder and tools read."""
        sp = self.specimen
        stamp = self.stamp_of(self.k)
        daq = self.daq_message(stamp, sp.x, self.force)
        true_state = self.true_wire.encode(stamp, sp.x, sp.v, sp.restoring)
        self.plant.predict()
        self.send(self.pub_pos, self.position_wire.encode(self.stamp_of(self.k + 1), position=sp.x), T_POSITION)
        self.send(self.pub_daq, daq, T_DAQ)
        self.publish_truth(true_state, stamp)

    def stamp_of(self, k: int) -> int:
        """Stamp (ns) of tick k: k / servo rate (sim clock), or its deadline on the real-clock loop's grid in
        ROS time (a DAQ stamps a sample with its sampling clock's time, not with when it got out)."""
        return self.loop.stamp_ns(k)

    def daq_message(self, stamp_ns: int, x_true, f_true) -> bytes:
        """DAQ reading of the transducers (x_true, m) and load cells (f_true, N), as CDR bytes."""
        x_m, f_m = self.plant.read(x_true, f_true, self.k)
        return self.daq_wire.encode(stamp_ns, position=x_m, effort=f_m)

    def publish_truth(self, true_state: bytes, stamp_ns: int) -> None:
        """The true state (analysis only) and, in sim mode, /clock at its time."""
        self.send(self.pub_true, true_state, T_TRUE_STATE)
        if self.pub_clock is not None:
            self.send(self.pub_clock, self.clock_wire.encode(stamp_ns), T_CLOCK)

    def publish_sample(self, k: int, x_imposed, restoring) -> None:
        """Ideal AC: the DAQ reading and the true state of the imposed displacement."""
        stamp = self.stamp_of(k)
        self.send(self.pub_daq, self.daq_message(stamp, x_imposed, restoring), T_DAQ)
        self.publish_truth(self.true_wire.encode(stamp, x_imposed, np.zeros(self.n), restoring), stamp)

    def on_force(self, data: bytes) -> None:
        """Step 5: the actuator forces at x_{k+1} finish the specimen's step."""
        msg = self.force_wire.decode(data)
        self.force[:] = msg.effort
        self.force_fresh = True
        try:
            self.loop.inputs_in(self.ticks.tick_of_ns(msg.stamp_ns))  # sim: the tick the forces are for, now
        except OutOfStep as exc:
            self.abort(f"actuator forces for tick {exc.k} arrived while tick {exc.due} was due")

    def tick(self, k: int) -> bool:
        """Tick k: the lockstep runs it when the forces for x_k are in, the real clock at its deadline.  The
        specimen never runs ahead of its actuators: if the forces for x_k are not in yet, the tick waits
        for them (counted) instead of using stale ones."""
        if k > 0:
            if not self.force_fresh:
                return False  # (the loop counts the tick as waiting and sleeps until the next message)
            self.force_fresh = False
            self.plant.settle(self.force)
        self.k = k
        self.publish_tick()
        return True

    # -- ideal AC: impose each command exactly ---------------------------------------------------
    def on_command(self, msg: JointTrajectory) -> None:
        self.imposed = as_array(msg.points[-1].positions)
        self.restoring = self.building.impose(self.imposed)
        self.loop.inputs_in(self.ticks.tick_of(msg.header.stamp) + self.step_ticks)  # sim: the step's end sample

    def tick_ideal(self, k: int) -> None:
        self.k = k
        self.publish_sample(k, self.imposed, self.restoring)

    def figures(self) -> dict:
        rep = super().figures()
        rep.update({"ticks": self.k, "DAQ readings": self.instruments.readings})
        if self.loop.deadlines:
            rep.update(self.loop.report())
            rep["ticks waiting for actuator forces"] = self.loop.waited
        return rep


def main(args=None) -> int:
    return run_node(BuildingNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
