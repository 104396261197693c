"""`actuator_controller` node: the AC electronics box, eq. (1) at the servo rate.

Inputs: the PDTC's step command (``/pdtc/command``, a ramp + hold trajectory)
and the DAQ (``/daq/measurement``).  Output: servo-valve currents
(``/ac/valve_current``, JointState effort in A, stamped with the DAQ sample
they answer).  It checks condition (5) ``Kh Gf > Gd > 0`` at start and refuses
to run if it fails.

Sim clock: each DAQ sample is answered exactly once, in order; at a step
boundary the sample waits until the next command is there (lockstep).  Real
clock: a wall-clock loop at the servo rate uses the newest sample, holds the
last target when a command is late (counted), and measures its loop period
and the closure latency (DAQ sample time → current out).
"""
from __future__ import annotations

import time
from collections import deque

import numpy as np
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from .. import assembly
from ..config import ConfigError
from .common import (STEP_QOS, T_COMMAND, T_CURRENT, T_DAQ, LabNode, RealTimeLoop, as_array, run_node,
                     stamp_seconds)
from .wire import JointStateWire, Sample


class ActuatorControllerNode(LabNode):
    section = "actuator_controller"

    def __init__(self):
        super().__init__("actuator_controller")
        p = self.params()
        gd, gf, kh = as_array(p["gd"]), as_array(p["gf"]), as_array(p["kh"])
        bad = np.flatnonzero(~((kh * gf > gd) & (gd > 0)))
        if len(bad):
            i = int(bad[0])
            raise ConfigError(f"actuator_controller.gd/gf: condition (5) Kh*Gf > Gd > 0 fails on floor {i + 1} "
                              f"(Kh*Gf = {kh[i] * gf[i]:.4g} A/m, Gd = {gd[i]:.4g} A/m): raise gf or lower gd; "
                              "the AC refuses to start")
        self.controller = assembly.make_controller(self.cfg)
        self.controller.current(np.zeros(self.n), np.zeros(self.n), np.zeros(self.n))  # load the kernel now
        self.schedule = assembly.make_schedule(self.cfg)
        self.pub = self.create_publisher(JointState, T_CURRENT, self.servo_qos)
        # servo messages as CDR bytes (nodes/wire.py)
        self.sub_daq = self.create_subscription(JointState, T_DAQ, self.on_daq, self.servo_qos, raw=True)
        self.daq_wire = JointStateWire(self.names, ("position", "effort"))
        self.current_wire = JointStateWire(self.names, ("effort",))
        self.inject_faults_on(T_CURRENT)
        self.sub_cmd = self.create_subscription(JointTrajectory, T_COMMAND, self.on_command, STEP_QOS)
        self.commands: deque = deque()  # (start tick or time, d_prev, d_next)
        self.active = None
        self.samples: deque = deque()  # sim: DAQ samples waiting for their command
        self.latest = None  # real: newest DAQ sample
        self.waiting_ticks = 0
        self.latency: list[float] = []
        self.periods: list[float] = []
        self._last_out = None
        if not self.sim:
            self.loop = RealTimeLoop(self, self.ticks.h, self.real_tick)

    def start(self) -> None:
        rec = int(self.recording)
        self.wait_for_peers([(self.pub, 1 + rec)], [(self.sub_daq, 1), (self.sub_cmd, 1)], self.peer_timeout)
        if self.loop is not None:
            self.loop.start()

    def on_command(self, msg: JointTrajectory) -> None:
        start = self.ticks.tick_of(msg.header.stamp) if self.sim else stamp_seconds(msg.header.stamp)
        self.commands.append((start, as_array(msg.points[0].positions), as_array(msg.points[-1].positions)))
        if self.sim:
            self.drain()

    def on_daq(self, data: bytes) -> None:
        msg = self.daq_wire.decode(data)
        if self.sim:
            self.samples.append((self.ticks.tick_of_ns(msg.stamp_ns), msg))
            self.drain()
        else:
            self.latest = msg

    def _command_for(self, when) -> np.ndarray | None:
        """Command at tick (sim) or time (real) ``when``; None if the step's command is not there yet."""
        while self.commands and self.commands[0][0] <= when:
            self.active = self.commands.popleft()
        if self.active is None:
            return None
        start, d_prev, d_next = self.active
        j = when - start if self.sim else int(round((when - start) / self.ticks.h))
        if j >= self.schedule.ticks:
            return None
        return self.schedule.command(d_prev, d_next, j)

    def drain(self) -> None:
        """Sim: answer queued DAQ samples in order while their step's command is known."""
        while self.samples:
            k, msg = self.samples[0]
            d = self._command_for(k)
            if d is None:
                return
            self.samples.popleft()
            self.send_current(msg, d)

    def send_current(self, msg: Sample, d: np.ndarray) -> None:
        """Eq. (1) on the DAQ sample ``msg`` against the target ``d`` (m); the current (A) goes out stamped
        with the sample it answers."""
        u = self.controller.current(msg.position, msg.effort, d)
        self.send(self.pub, self.current_wire.encode(msg.stamp_ns, effort=u), T_CURRENT)

    def real_tick(self, k: int) -> None:
        msg = self.latest
        if msg is None:
            return
        t_sample = msg.stamp_ns * 1e-9
        d = self._command_for(t_sample)
        if d is None:
            if self.active is None:
                return
            d = self.active[2]  # hold the last target until the next command arrives
            self.waiting_ticks += 1
        self.send_current(msg, d)
        now = time.monotonic()
        self.latency.append(self.now_ns() * 1e-9 - t_sample)
        if self._last_out is not None:
            self.periods.append(now - self._last_out)
        self._last_out = now

    def figures(self) -> dict:
        rep = super().figures()
        if self.loop is not None:
            rep.update(self.loop.report())
            lat = np.asarray(self.latency) if self.latency else np.zeros(1)
            per = np.asarray(self.periods) if self.periods else np.zeros(1)
            rep.update({"closure latency p50 s": float(np.percentile(lat, 50)),
                        "closure latency p99 s": float(np.percentile(lat, 99)),
                        "loop period mean s": float(per.mean()),
                        "loop period p99 s": float(np.percentile(per, 99)),
                        "ticks waiting for a command": self.waiting_ticks})
        return rep


def main(args=None) -> int:
    return run_node(ActuatorControllerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
