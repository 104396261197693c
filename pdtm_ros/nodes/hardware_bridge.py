"""`hardware_bridge` node: the lab side of the controllers' contract, over a non-ROS link.

It stands where the emulated ``building`` and ``hydraulic_actuators`` nodes
stand (docs/hardware.md): it subscribes the AC's valve currents
(``/ac/valve_current``, effort in A), forwards each one to a lab device over
the framed binary protocol of :mod:`pdtm_ros.hil.link` (TCP or UDP, 127.0.0.1 by
default), and publishes what the device samples: ``/daq/measurement``
(position m, effort N), ``/building/true_state`` if the device sends the true
state (analysis only), and ``/clock`` in sim mode, where it is the rig's
clock master as the building node is.

Sim clock (lockstep): DAQ sample 0 answers START; the current of sample k
(k = -1: zero currents, before the AC's first answer) is answered by sample
k+2.  Over UDP a frame whose answer does not come within ``resend_timeout``
is sent again (the tick is the sequence number; the device answers a resend
from its cache).  Real clock: the device runs its own servo-rate loop and
sends every sample; a reader thread publishes each as it arrives, stamped
with this node's clock.  Round trip per tick (current out -> the first DAQ
sample that reflects it back in) is reported as p50/p99 on /diagnostics.
Servo messages go out and come in as CDR bytes (:mod:`pdtm_ros.ros.servo_cdr`); the link's side of the
session, which needs no ROS, is :class:`pdtm_ros.hil.bridge_session.BridgeSession`.  The fault
plan's sensor and actuator faults are the device's to apply; topic faults on
``/daq/measurement`` are refused (use ``drop_every`` on a UDP link instead).  Its servo streams are
lifecycle publishers (:meth:`~pdtm_ros.ros.lab_node.LabNode.create_servo_publisher`): until its activation
the bridge publishes nothing on them.
"""
from __future__ import annotations

import numpy as np
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from pdtm_ros.params import assembly
from pdtm_ros.params.config import ConfigError
from pdtm_ros.hil.bridge_session import BridgeSession
from pdtm_ros.hil.link import FrameError, LinkError, MsgType, encode, expect_values, percentiles
from pdtm_ros.interfaces import (T_CLOCK, T_CURRENT, T_DAQ, T_TRUE_STATE, daq_readers, floor_names,
                                 required_peers)
from pdtm_ros.ros.lab_node import LabNode, Stopped
from pdtm_ros.ros.publishing import PeerError
from pdtm_ros.ros.runner import run_node
from pdtm_ros.ros.ready import ReadyPeers
from pdtm_ros.ros.servo_cdr import ClockWire, JointStateWire


class HardwareBridgeNode(LabNode):
    section = "hardware_bridge"

    def __init__(self):
        super().__init__("hardware_bridge")

    def configure(self) -> None:
        p = self.params()
        if self.cfg.shared["ac_mode"] != "realistic":
            raise ConfigError("hardware_bridge: ac_mode ideal has no servo loop to bridge; use ac_mode realistic")
        if not p["port"]:
            raise ConfigError("hardware_bridge.port: 0; give the lab device's port (pdtm rig --plant bridge sets it)")
        self.kind, self.host, self.port = p["link"], p["host"], p["port"]
        self.resend_timeout, self.link_timeout = p["resend_timeout"], p["link_timeout"]
        self.pub_daq = self.create_servo_publisher(JointState, T_DAQ, self.servo_qos)
        self.pub_true = self.create_servo_publisher(JointState, T_TRUE_STATE, self.servo_qos)
        self.pub_clock = self.create_servo_publisher(Clock, T_CLOCK, self.servo_qos) if self.sim else None
        on_current = self.lockstep_current if self.sim else self.realtime_current  # (the clock mode's, chosen once)
        self.sub = self.create_subscription(JointState, T_CURRENT, on_current, self.servo_qos, raw=True)
        self.ready = ReadyPeers(self)
        self.session = BridgeSession(self.kind, self.host, self.port, self.get_logger().warning)
        self.truth = False

    # -- start-up: link handshake, ROS peers, then tick 0 ------------------------------------------
    def start(self):
        self.open_link()
        pubs = [(self.pub_daq, daq_readers(self.cfg)), (self.pub_true, self.recorder_reads(T_TRUE_STATE))]
        if self.pub_clock is not None:  # the recorder's /clock reader, or it misses the first ticks' time
            pubs.append((self.pub_clock, self.recorder_reads(T_CLOCK)))
        yield from self.wait_for_peers(pubs, [(self.sub, 1)], timeout=self.peer_timeout)
        peers = required_peers(self.cfg) - {"hydraulic_actuators"}
        yield from self.ready.wait(peers, self.peer_timeout)
        self.get_logger().info(f"peers ready ({', '.join(sorted(peers))}): tick 0 over {self.kind}://"
                               f"{self.host}:{self.port}")
        if self.sim:
            try:
                self.publish_sample(self.ticks.stamp_ns(0), self.session.exchange(
                    encode(MsgType.START), 0, self.link_timeout, self.resend_timeout, self.interrupt), self.send)
                self.forward(-1, np.zeros(self.n))
            except LinkError as exc:
                raise PeerError(f"hardware_bridge: {exc}") from None
        else:
            for t in (T_DAQ, T_TRUE_STATE):
                self.published.setdefault(t, 0)  # keys exist before the reader thread counts
            self.session.start_reader(lambda ns, frame: self.publish_sample(ns, frame, self.send_from_reader),
                                      self.now_ns, self.link_timeout)
            self.create_timer(0.1, self.check_reader)

    def open_link(self) -> None:
        """Connect and exchange HELLO / WELCOME: the device's servo rate and clock must be ours."""
        p = self.params()
        try:
            self.n, self.truth = self.session.open(self.ticks.rate, self.cfg.shared["clock_mode"], p["floors"],
                                                   self.peer_timeout, p["drop_every"], self.interrupt)
        except (LinkError, FrameError, OSError) as exc:
            raise PeerError(f"hardware_bridge: link to the device at {self.session.where}: {exc}") from None
        self.names = floor_names(self.n)
        self.daq_wire = JointStateWire(self.names, ("position", "effort"))
        self.true_wire = JointStateWire(self.names, ("position", "velocity", "effort"))
        self.current_wire = JointStateWire(self.names, ("effort",))
        self.clock_wire = ClockWire()
        self.fault_plan = self._load_fault_plan()  # now that the floor count is known
        assembly.refuse_daq_faults(self.fault_plan)
        self.get_logger().info(f"the device at {self.session.where}: {self.n} floors, {self.ticks.rate:g} Hz, "
                               f"{self.cfg.shared['clock_mode']} clock"
                               + (", sends the true state" if self.truth else ""))

    def interrupt(self) -> None:
        """While the session waits for the device: give up if this node was told to stop."""
        if self.stop_reason is not None:
            raise Stopped(self.stop_reason)

    # -- sim clock: lockstep -----------------------------------------------------------------------
    def lockstep_current(self, data: bytes) -> None:
        msg = self.current_wire.decode(data)
        k = self.ticks.tick_of_ns(msg.stamp_ns)
        if k != self.session.next_current:
            self.abort(f"valve current of DAQ sample {k} arrived while sample {self.session.next_current} was due")
            return
        try:
            self.forward(k, msg.effort)
        except Stopped:
            pass  # told to stop while waiting for the device: the spin loop ends

    def forward(self, k: int, u: np.ndarray) -> None:
        """Sim: the current of sample k to the device, then its answer, sample k+2, to ROS."""
        self.session.forward(k, u, self.link_timeout, self.resend_timeout, self.interrupt,
                             lambda frame: self.publish_sample(self.ticks.stamp_ns(k + 2), frame, self.send))

    def publish_sample(self, stamp_ns: int, frame, send) -> None:
        """DAQ first (the AC and the PDTC wait for it), then the true state and /clock, with ``send``."""
        n = self.n
        v = expect_values(frame, 5 * n if self.truth else 2 * n, "DAQ: x_meas, f_meas (+ x, v, F(x)) per floor")
        send(self.pub_daq, self.daq_wire.encode(stamp_ns, position=v[:n], effort=v[n:2 * n]), T_DAQ)
        if self.truth:
            send(self.pub_true, self.true_wire.encode(stamp_ns, v[2 * n:3 * n], v[3 * n:4 * n], v[4 * n:]),
                 T_TRUE_STATE)
        if self.pub_clock is not None:
            send(self.pub_clock, self.clock_wire.encode(stamp_ns), T_CLOCK)

    # -- real clock: the device's samples as they come ---------------------------------------------
    def realtime_current(self, data: bytes) -> None:
        msg = self.current_wire.decode(data)
        self.session.send_current(msg.stamp_ns, msg.effort)

    def send_from_reader(self, pub, data: bytes, topic: str) -> None:
        """Real clock, the session's reader thread: publish at once (the DAQ carries no topic faults here, see
        above) and count on the topic's own key, which only this thread writes (a servo stream's lifecycle
        publisher of a node that is not active: nothing, as Publishing.send)."""
        if pub.is_activated:
            pub.publish(data)
            self.published[topic] += 1

    def check_reader(self) -> None:
        if self.session.reader_error is not None:
            raise LinkError(self.session.reader_error)

    # -- shut-down ---------------------------------------------------------------------------------
    def shutdown(self) -> None:
        """STOP to the device, its REPORT into the final diagnostics."""
        self.session.close()
        super().shutdown()  # which lets the readers take every sample still in flight first

    def figures(self) -> dict:
        rep = super().figures()
        s = self.session
        p50, p99 = percentiles(s.rtt)
        rep.update({"link": self.kind, "round trip p50 s": p50, "round trip p99 s": p99,
                    "round trips": len(s.rtt), "resends": s.resends, "duplicates": s.duplicates,
                    "frames rejected": s.rejected})
        if s.link is not None:
            rep["datagrams dropped"] = s.link.dropped
        for key, value in s.report.items():
            # the plant's counts under the names the emulated actuators use
            rep[key if key in ("valve saturated ticks", "stroke exceeded ticks") else f"device {key}"] = int(value)
        return rep


def main(args=None) -> int:
    return run_node(HardwareBridgeNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
