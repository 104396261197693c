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
Servo messages go out and come in as CDR bytes (:mod:`.wire`).  The fault
plan's sensor and actuator faults are the device's to apply; topic faults on
``/daq/measurement`` are refused (use ``drop_every`` on a UDP link instead).
"""
from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from pdtm_ros.params import assembly
from pdtm_ros.params.config import ConfigError
from pdtm_ros.hil.link import (CLOCKS, REPORT_FIELDS, FrameError, LinkError, MsgType, connect, encode, expect_values,
                    percentiles)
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
        p = self.params()
        if self.cfg.shared["ac_mode"] != "realistic":
            raise ConfigError("hardware_bridge: ac_mode ideal has no servo loop to bridge; use ac_mode realistic")
        if not p["port"]:
            raise ConfigError("hardware_bridge.port: 0; give the lab device's port (pdtm rig --plant bridge sets it)")
        self.kind, self.host, self.port = p["link"], p["host"], p["port"]
        self.udp = self.kind == "udp"
        self.resend_timeout, self.link_timeout = p["resend_timeout"], p["link_timeout"]
        self.pub_daq = self.create_publisher(JointState, T_DAQ, self.servo_qos)
        self.pub_true = self.create_publisher(JointState, T_TRUE_STATE, self.servo_qos)
        self.pub_clock = self.create_publisher(Clock, T_CLOCK, self.servo_qos) if self.sim else None
        self.sub = self.create_subscription(JointState, T_CURRENT, self.on_current, self.servo_qos, raw=True)
        self.ready = ReadyPeers(self)
        self.link = None
        self.truth = False
        self.next_current = -1  # sim: the tick of the next current due from the AC
        self.rtt: list[float] = []  # s, per tick
        self.resends = self.duplicates = self.rejected = 0
        self.device_report: dict[str, float] = {}
        # real clock: DAQ stamp (ns) -> tick, times each current was sent, the reader thread
        self.stamp_tick: dict[int, int] = {}
        self._stamps: deque = deque()
        self.sent_at: deque = deque()  # (tick, time sent) of the currents not yet seen applied
        self.reader: threading.Thread | None = None
        self.reader_error: str | None = None
        self._closing = False
        self._report_in = threading.Event()

    # -- start-up: link handshake, ROS peers, then tick 0 ------------------------------------------
    def start(self) -> None:
        self.open_link()
        pubs = [(self.pub_daq, daq_readers(self.cfg)), (self.pub_true, self.recorder_reads(T_TRUE_STATE))]
        if self.pub_clock is not None:  # the recorder's /clock reader, or it misses the first ticks' time
            pubs.append((self.pub_clock, self.recorder_reads(T_CLOCK)))
        self.wait_for_peers(pubs, [(self.sub, 1)], timeout=self.peer_timeout)
        peers = required_peers(self.cfg) - {"hydraulic_actuators"}
        self.ready.wait(peers, self.peer_timeout)
        self.get_logger().info(f"peers ready ({', '.join(sorted(peers))}): tick 0 over {self.kind}://"
                               f"{self.host}:{self.port}")
        start = encode(MsgType.START)
        if self.sim:
            try:
                self.exchange(start, 0)
                self.forward(-1, np.zeros(self.n))
            except LinkError as exc:
                raise PeerError(f"hardware_bridge: {exc}") from None
        else:
            for t in (T_DAQ, T_TRUE_STATE):
                self.published.setdefault(t, 0)  # keys exist before the reader thread counts
            self.reader = threading.Thread(target=self.read_samples, name="hardware_bridge-reader", daemon=True)
            self.reader.start()
            self.link.send_bytes(start)
            self.create_timer(0.1, self.check_reader)

    def open_link(self) -> None:
        """Connect and exchange HELLO / WELCOME: the device's servo rate and clock must be ours."""
        p = self.params()
        try:
            self.link = connect(self.kind, self.host, self.port, self.peer_timeout, p["drop_every"])
            hello = encode(MsgType.HELLO, values=(self.ticks.rate, CLOCKS.index(self.cfg.shared["clock_mode"]),
                                                  p["floors"]))
            welcome = self.request(hello, lambda f: f.type == MsgType.WELCOME, self.peer_timeout,
                                   "WELCOME", resend_every=0.5)
            rate, clock, floors, truth = expect_values(welcome, 4, "servo_rate_hz, clock, floors, truth")
        except (LinkError, FrameError, OSError) as exc:
            raise PeerError(f"hardware_bridge: link to the device at {self.kind}://{self.host}:{self.port}: {exc}"
                            ) from None
        where = f"the device at {self.kind}://{self.host}:{self.port}"
        if rate != self.ticks.rate or CLOCKS[int(clock)] != self.cfg.shared["clock_mode"]:
            raise ConfigError(f"hardware_bridge: {where} runs {rate:g} Hz, {CLOCKS[int(clock)]} clock; this rig "
                              f"runs {self.ticks.rate:g} Hz, {self.cfg.shared['clock_mode']} clock: give both "
                              "the same servo_rate_hz and clock_mode")
        if p["floors"] and floors != p["floors"]:
            raise ConfigError(f"hardware_bridge.floors: {p['floors']}, but {where} has {floors:g} floors")
        self.n, self.truth = int(floors), bool(truth)
        self.names = floor_names(self.n)
        self.daq_wire = JointStateWire(self.names, ("position", "effort"))
        self.true_wire = JointStateWire(self.names, ("position", "velocity", "effort"))
        self.current_wire = JointStateWire(self.names, ("effort",))
        self.clock_wire = ClockWire()
        self.fault_plan = self._load_fault_plan()  # now that the floor count is known
        assembly.refuse_daq_faults(self.fault_plan)
        self.get_logger().info(f"{where}: {self.n} floors, {rate:g} Hz, {CLOCKS[int(clock)]} clock"
                               + (", sends the true state" if self.truth else ""))

    def request(self, data: bytes, done, timeout: float, what: str, resend_every: float, stoppable=True):
        """Send ``data`` and wait for the first frame that satisfies ``done`` (frames before it are
        skipped); over UDP resend every ``resend_every`` s.  LinkError after ``timeout`` s; Stopped if the
        node is told to stop meanwhile (``stoppable``)."""
        self.link.send_bytes(data)
        deadline = time.monotonic() + timeout
        wait = resend_every if self.udp else 0.1
        while True:
            try:
                frame = self.link.recv(wait)
            except FrameError as exc:
                if not self.udp:
                    raise
                self.rejected += 1
                self.get_logger().warning(f"rejected a datagram from the device: {exc}")
                continue
            if frame is not None and done(frame):
                return frame
            if frame is not None:
                self.duplicates += 1
                continue
            if stoppable and self.stop_reason is not None:
                raise Stopped(self.stop_reason)
            if time.monotonic() > deadline:
                raise LinkError(f"no {what} from the device within {timeout:g} s")
            if self.udp:
                self.link.send_bytes(data)
                self.resends += 1

    # -- sim clock: lockstep -----------------------------------------------------------------------
    def on_current(self, data: bytes) -> None:
        msg = self.current_wire.decode(data)
        if self.sim:
            k = self.ticks.tick_of_ns(msg.stamp_ns)
            if k != self.next_current:
                self.abort(f"valve current of DAQ sample {k} arrived while sample {self.next_current} was due")
                return
            try:
                self.forward(k, msg.effort)
            except Stopped:
                pass  # told to stop while waiting for the device: the spin loop ends
            return
        k = self.stamp_tick.get(msg.stamp_ns)
        if k is None:
            return  # a current for a sample older than the map keeps
        self.sent_at.append((k, time.perf_counter()))
        self.link.send(MsgType.CURRENT, k, -1, msg.effort)

    def forward(self, k: int, u: np.ndarray) -> None:
        """Sim: the current of sample k to the device, then its answer, sample k+2, to ROS."""
        t0 = time.perf_counter()
        self.exchange(encode(MsgType.CURRENT, k, -1, u), k + 2)
        self.rtt.append(time.perf_counter() - t0)
        self.next_current = k + 1

    def exchange(self, data: bytes, tick: int) -> None:
        """Sim: send a frame, publish the DAQ sample ``tick`` that answers it."""
        try:
            frame = self.request(data, lambda f: f.type == MsgType.DAQ and f.tick >= tick, self.link_timeout,
                                 f"DAQ sample {tick}", resend_every=self.resend_timeout)
        except (LinkError, FrameError, OSError) as exc:
            raise LinkError(f"link to the device at {self.kind}://{self.host}:{self.port} at tick {tick}: {exc}"
                            ) from None
        if frame.tick != tick:
            raise LinkError(f"the device sent DAQ sample {frame.tick} while {tick} was due")
        self.publish_sample(self.ticks.stamp_ns(tick), frame, self.send)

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

    def send_from_reader(self, pub, data: bytes, topic: str) -> None:
        """Real clock, reader thread: publish at once (the DAQ carries no topic faults here, see above) and
        count on the topic's own key, which only this thread writes."""
        pub.publish(data)
        self.published[topic] += 1

    # -- real clock: the device's samples as they come ---------------------------------------------
    def read_samples(self) -> None:
        """Reader thread: publish every DAQ sample, stamped with this node's clock on arrival."""
        last = time.monotonic()
        try:
            while not self._closing:
                try:
                    frame = self.link.recv(0.1)
                except FrameError as exc:
                    if not self.udp:
                        raise
                    self.rejected += 1
                    continue
                now = time.monotonic()
                if frame is None:
                    if now - last > self.link_timeout:
                        raise LinkError(f"no DAQ sample from the device for {self.link_timeout:g} s")
                    continue
                last = now
                if frame.type == MsgType.REPORT:
                    self.take_report(frame)
                    return
                if frame.type != MsgType.DAQ:
                    continue
                while self.sent_at and self.sent_at[0][0] <= frame.ack:
                    k, sent = self.sent_at.popleft()
                    if k == frame.ack:  # the current the device applied (older ones it never took)
                        self.rtt.append(time.perf_counter() - sent)
                ns = self.now_ns()
                self.stamp_tick[ns] = frame.tick
                self._stamps.append(ns)
                if len(self._stamps) > 4096:
                    self.stamp_tick.pop(self._stamps.popleft(), None)
                self.publish_sample(ns, frame, self.send_from_reader)
        except (LinkError, FrameError, OSError) as exc:
            if not self._closing:
                self.reader_error = f"link to the device at {self.kind}://{self.host}:{self.port}: {exc}"

    def check_reader(self) -> None:
        if self.reader_error is not None:
            raise LinkError(self.reader_error)

    # -- shut-down ---------------------------------------------------------------------------------
    def take_report(self, frame) -> None:
        self.device_report = dict(zip(REPORT_FIELDS, (float(v) for v in frame.values)))
        self._report_in.set()

    def shutdown(self) -> None:
        """STOP to the device, its REPORT into the final diagnostics."""
        if self.link is not None:
            try:
                stop = encode(MsgType.STOP)
                if self.reader is not None and self.reader.is_alive():
                    self.link.send_bytes(stop)
                    if self.link.stream:
                        self._report_in.wait(2.0)
                    else:  # a UDP STOP or REPORT may be lost: STOP again every 0.2 s until the REPORT is in
                        deadline = time.monotonic() + 2.0
                        while not self._report_in.wait(0.2) and time.monotonic() < deadline:
                            self.link.send_bytes(stop)
                    if not self._report_in.is_set():
                        self.get_logger().warning("no final report from the device within 2 s")
                else:
                    self.take_report(self.request(stop, lambda f: f.type == MsgType.REPORT, 2.0, "REPORT",
                                                  resend_every=0.2, stoppable=False))
            except (LinkError, FrameError, OSError, Stopped) as exc:
                self.get_logger().warning(f"no final report from the device: {exc}")
            self._closing = True
            if self.reader is not None:
                self.reader.join(1.0)
            self.link.close()
        super().shutdown()  # which lets the readers take every sample still in flight first

    def figures(self) -> dict:
        rep = super().figures()
        p50, p99 = percentiles(self.rtt)
        rep.update({"link": self.kind, "round trip p50 s": p50, "round trip p99 s": p99,
                    "round trips": len(self.rtt), "resends": self.resends, "duplicates": self.duplicates,
                    "frames rejected": self.rejected})
        if self.link is not None:
            rep["datagrams dropped"] = self.link.dropped
        for key, value in self.device_report.items():
            # the plant's counts under the names the emulated actuators use
            rep[key if key in ("valve saturated ticks", "stroke exceeded ticks") else f"device {key}"] = int(value)
        return rep


def main(args=None) -> int:
    return run_node(HardwareBridgeNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
