"""What every pdtm_ros node shares: parameters → core objects, QoS, tick time, spin loop, status.

Nodes are thin adapters: they turn messages into numpy arrays, call the core
(:mod:`pdtm_ros.core`) exactly as the single-process reference does, and turn
the results back into messages.

Time: a servo tick k has the time stamp ``k / servo_rate_hz`` s (sim clock) or
the wall-clock time of its DAQ sample (real clock); ``tick_of(stamp)``
recovers k in sim mode.
"""
from __future__ import annotations

import gc
import heapq
import importlib
import itertools
import signal
import sys
import time
import traceback
from typing import Callable

from pdtm_ros.nodes.dds import keep_dds_local  # noqa: E402

keep_dds_local()

import numpy as np  # noqa: E402
import rclpy  # noqa: E402
import rclpy.duration  # noqa: E402
from builtin_interfaces.msg import Time  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from rclpy._rclpy_pybind11 import RCLError  # noqa: E402
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy  # noqa: E402
from rclpy.type_support import check_is_valid_msg_type  # noqa: E402
from rclpy.experimental import EventsExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from pdtm_ros.params.config import ConfigError, LabConfig, node_config  # noqa: E402
from pdtm_ros.core.faults import FaultPlan, TopicFaults  # noqa: E402

# QoS, chosen per kind of stream (see the README topic map)
def servo_qos(sim: bool) -> QoSProfile:
    """Servo-rate streams. Sim clock: reliable KEEP_ALL, so a reader that falls behind (the recorder
    on a busy machine) holds the lockstep back instead of losing samples. Real clock: reliable
    KEEP_LAST 5000 (about 5 s at 1 kHz): a stalled reader can never stall the servo loop, and the nice-10
    recorder rides out stalls of a busy machine (1000, one second, lost samples at load average 12)."""
    if sim:
        return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5000, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


STEP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
# Latched (transient local) streams: the per-step command and status, the test parameters, readiness.
# Depth 1000, not 1: a writer of depth 1 replaces a sample that a reader has not yet acknowledged (the
# recorder lost commands that way), and a reader of depth 1 keeps only the last of several writers'.
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)

# Topic names (the README's topic map)
T_CLOCK = "/clock"
T_COMMAND = "/pdtc/command"
T_PSD_STATE = "/pdtc/state"
T_STATUS = "/pdtc/status"
T_PARAMETERS = "/pdtm/test_parameters"
from pdtm_ros.interfaces import T_DAQ  # noqa: E402 (issue 11 moves every name there)
T_CURRENT = "/ac/valve_current"
T_FORCE = "/actuators/force"
T_POSITION = "/building/position"
T_TRUE_STATE = "/building/true_state"
T_DIAGNOSTICS = "/diagnostics"
T_READY = "/pdtm/ready"
T_INTERLOCK = "/pdtm/interlock"
T_ESTOP = "/pdtm/estop"
T_HEARTBEAT = "/pdtm/heartbeat"
HEARTBEAT_PERIOD = 0.1  # s between a node's heartbeats (nodes/safety.py watches them)
SLOW_PUBLISH = 0.25  # s: a publish call that took longer is logged (LabNode.send)
# one message per servo tick, each stamped with its tick's time (header.stamp, or /clock's own time)
SERVO_TOPICS = (T_DAQ, T_TRUE_STATE, T_CURRENT, T_FORCE, T_POSITION, T_CLOCK)


# The lab's signal paths, where a rehearsal can add latency, jitter or losses: PDTC -> AC, DAQ -> AC/PDTC,
# AC -> servo valves.  (Position and force between the emulated building and actuators are physics.)
FAULTABLE_TOPICS = (T_COMMAND, T_DAQ, T_CURRENT)


def load_fault_plan(cfg: LabConfig, path: str, n_floors: int) -> FaultPlan:
    """The fault plan at ``path``, checked against this rig (its signal paths, ``n_floors``, clock mode)."""
    from pdtm_ros.params.assembly import make_fault_plan

    return make_fault_plan(cfg, n_floors, [t for t in FAULTABLE_TOPICS if t in rig_topics(cfg)], path)


def rig_topics(cfg: LabConfig) -> dict[str, tuple[str, QoSProfile]]:
    """Every topic a rig in this configuration carries: name -> (ROS type, QoS offered); the servo-rate
    ones (SERVO_TOPICS) carry the servo QoS."""
    js = "sensor_msgs/msg/JointState"
    servo = servo_qos(cfg.shared["clock_mode"] == "sim")
    topics = {
        T_COMMAND: ("trajectory_msgs/msg/JointTrajectory", LATCHED_QOS),
        T_PSD_STATE: ("std_msgs/msg/Float64MultiArray", STEP_QOS),
        T_STATUS: ("diagnostic_msgs/msg/DiagnosticArray", LATCHED_QOS),
        T_PARAMETERS: ("std_msgs/msg/String", LATCHED_QOS),
        T_DIAGNOSTICS: ("diagnostic_msgs/msg/DiagnosticArray", STEP_QOS),
        T_DAQ: (js, servo),
        T_TRUE_STATE: (js, servo),
        T_HEARTBEAT: ("std_msgs/msg/String", STEP_QOS),
        T_ESTOP: ("std_msgs/msg/String", STEP_QOS),  # published only when someone presses it
    }
    if cfg.shared["ac_mode"] == "realistic":
        topics.update({T_CURRENT: (js, servo), T_FORCE: (js, servo), T_POSITION: (js, servo),
                       T_INTERLOCK: ("diagnostic_msgs/msg/DiagnosticArray", LATCHED_QOS)})
    if cfg.shared["clock_mode"] == "sim":
        topics[T_CLOCK] = ("rosgraph_msgs/msg/Clock", servo)
    return topics


STATUS_RUNNING, STATUS_DONE, STATUS_ABORTED, STATUS_PAUSED = "running", "done", "aborted", "paused"


def msg_class(msgtype: str):
    """The message class of a ROS type name such as ``sensor_msgs/msg/JointState``."""
    pkg, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def floor_names(n: int) -> list[str]:
    return [f"floor_{i + 1}" for i in range(n)]


def pdtc_reads_daq(cfg: LabConfig) -> bool:
    """Whether the PDTC reads /daq/measurement: not in a sim-clock rig with the realistic AC, where it
    integrates each step's end sample as the AC verified it (nodes/pdtc.py)."""
    return not (cfg.shared["clock_mode"] == "sim" and cfg.shared["ac_mode"] == "realistic")


def daq_readers(cfg: LabConfig) -> int:
    """Readers of /daq/measurement in this rig: the AC (realistic), the PDTC (see pdtc_reads_daq), the recorder."""
    return (cfg.shared["ac_mode"] == "realistic") + pdtc_reads_daq(cfg) + bool(cfg.shared["record"])


def required_peers(cfg: LabConfig) -> set[str]:
    """Nodes the clock master waits for before tick 0 (each announces itself on /pdtm/ready)."""
    peers = {"pdtc"}
    if cfg.shared["ac_mode"] == "realistic":
        peers |= {"actuator_controller", "hydraulic_actuators"}
    if cfg.shared["record"]:
        peers.add("recorder")
    return peers


class Stopped(Exception):
    """Raised inside the spin loop to end a node cleanly."""


class TickClock:
    """Servo tick ↔ ROS time stamp."""

    def __init__(self, rate_hz: float):
        self.rate = rate_hz
        self.h = 1.0 / rate_hz

    def stamp_ns(self, k: int) -> int:
        return int(round(k * 1e9 / self.rate))

    def stamp(self, k: int) -> Time:
        return self.time_of_ns(self.stamp_ns(k))

    def tick_of_ns(self, stamp_ns: int) -> int:
        return int(round(stamp_ns * self.rate / 1e9))

    @staticmethod
    def time_of_ns(stamp_ns: int) -> Time:
        return Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)

    def tick_of(self, stamp: Time) -> int:
        return self.tick_of_ns(stamp.sec * 1_000_000_000 + stamp.nanosec)


def stamp_seconds(stamp: Time) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def joint_state(names, stamp: Time, position=(), velocity=(), effort=()) -> JointState:
    msg = JointState()
    msg.header.stamp = stamp
    msg.name = names
    msg.position = [float(v) for v in position]
    msg.velocity = [float(v) for v in velocity]
    msg.effort = [float(v) for v in effort]
    return msg


class LabNode(Node):
    """Base of the rig nodes: validated parameters, status on /diagnostics, a stoppable spin loop."""

    section = ""

    def __init__(self, name: str):
        super().__init__(name, automatically_declare_parameters_from_overrides=True)
        # the parameters given to this node (params file, /** and its own section), not rclpy's built-ins
        params = {name: p.value for name, p in self._parameter_overrides.items()
                  if name not in ("use_sim_time", "start_type_description_service")}
        self.cfg: LabConfig = node_config(self.section, params, f"node {name} parameters")
        self.n = self.cfg.n_floors  # 0 for the recorder, which needs no floor count
        self.names = floor_names(self.n)
        self.sim = self.cfg.shared["clock_mode"] == "sim"
        self.ticks = TickClock(self.cfg.shared["servo_rate_hz"])
        self.servo_qos = servo_qos(self.sim)
        self.published: dict[str, int] = {}
        self.blocked_publishes = 0  # sim clock: publishes that waited for a slow reader (see send)
        self.longest_publish = (0.0, "")  # (s, topic) of the longest publish call (not back-pressure retries)
        self._diag_pub = self.create_publisher(DiagnosticArray, T_DIAGNOSTICS, STEP_QOS)
        self._ready_pub = self.create_publisher(String, T_READY, LATCHED_QOS)
        beat, beat_pub = String(data=name), self.create_publisher(String, T_HEARTBEAT, STEP_QOS)
        self._beat = lambda: self._timed_publish(beat_pub, beat, T_HEARTBEAT)
        self.create_timer(HEARTBEAT_PERIOD, self._beat)  # the watchdogs' sign of life
        self.stop_reason: str | None = None
        self.failed = False
        self.peer_timeout = float(self.cfg.shared["peer_timeout"])
        self.loop: RealTimeLoop | None = None
        self.recording = bool(self.cfg.shared["record"])
        self.fault_plan = self._load_fault_plan()
        self.topic_faults: dict[str, TopicFaults] = {}  # topics this node publishes with injected faults
        self.fault_drops: dict[str, int] = {}
        self._delayed: list = []  # heap of (release time, seq, publisher, message, topic)
        self._seq = itertools.count()
        self.t_start = time.monotonic()

    def _load_fault_plan(self) -> FaultPlan:
        if self.n == 0:  # the recorder injects nothing
            return FaultPlan([])
        return load_fault_plan(self.cfg, self.cfg.shared["fault_plan"], self.n)  # (the bridge learns n from its parameters)

    def inject_faults_on(self, *topics: str) -> None:
        """Apply the fault plan's latency / jitter / drop faults to what this node publishes on ``topics``."""
        for topic in topics:
            faults = TopicFaults(self.fault_plan, topic)
            if faults:
                self.topic_faults[topic] = faults

    def lab_time(self) -> float:
        """s since this node started its test (real clock: the lab time fault windows refer to)."""
        return time.monotonic() - self.t_start

    def start(self) -> None:
        """Wait for peers, announce readiness; subclasses extend it."""

    def shutdown(self) -> None:
        """Publish the final report on /diagnostics (what was published, timing figures) and make sure
        the readers have it before the node goes away."""
        deadline = time.monotonic() + 3.0  # first let the readers (the recorder) take what is still in flight
        for pub in self.publishers:
            if pub is not self._diag_pub and time.monotonic() < deadline:
                left = rclpy.duration.Duration(seconds=max(deadline - time.monotonic(), 0.0))
                if not pub.wait_for_all_acked(timeout=left):
                    self.get_logger().warning(f"{pub.topic_name}: not acknowledged by every reader within 3 s")
        level = 2 if self.failed else 0
        self.diagnostics(level, f"stopped: {self.stop_reason}", self.figures())
        if not self._diag_pub.wait_for_all_acked(timeout=rclpy.duration.Duration(seconds=0.5)):
            # usual when a reader has already left (nodes stop one after the other); the recorder,
            # which stops last, compares the counts and reports any message it did not get
            self.get_logger().debug("final diagnostics not acknowledged by every reader within 0.5 s")

    def announce_ready(self) -> None:
        self._ready_pub.publish(String(data=self.get_name()))

    def now_stamp(self) -> Time:
        return self.get_clock().now().to_msg()

    def now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def abort(self, reason: str) -> None:
        """Stop with an error (non-zero exit), saying why on the log and on /diagnostics."""
        self.get_logger().error(reason)
        self.failed = True
        self.stop(reason)

    def wait_until(self, predicate: Callable[[], bool], timeout: float, describe: Callable[[], str]) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            if self.stop_reason is not None:
                raise Stopped(self.stop_reason)
            if time.monotonic() > deadline:
                raise PeerError(f"{self.get_name()}: {describe()} after {timeout:.0f} s; start every rig node "
                                "(pdtm rig starts them all) with the same ROS_DOMAIN_ID")
            self.spin_for(0.02)

    def params(self) -> dict:
        return self.cfg.node(self.section)

    def send(self, pub, msg, topic: str) -> None:
        """Publish ``msg`` (a message or its CDR bytes) on ``pub`` and count it.

        A reliable KEEP_ALL writer (sim clock) whose slowest reader is a full history behind blocks for
        Fast DDS's max_blocking_time (100 ms) and then fails: in lockstep that is back-pressure from a
        slow reader on a busy machine (or a dead one DDS still counts), not a fault, so the sample is
        offered again until the reader catches up or is dropped; only a reader stuck for
        ``peer_timeout`` s stops the node."""
        if self.topic_faults and topic in self.topic_faults:
            delay = self.topic_faults[topic].delay(self.lab_time())
            if delay is None:  # lost on purpose: not published, counted apart
                self.fault_drops[topic] = self.fault_drops.get(topic, 0) + 1
                return
            if delay > 0.0:
                heapq.heappush(self._delayed, (time.monotonic() + delay, next(self._seq), pub, msg, topic))
                return
        try:
            self._timed_publish(pub, msg, topic)
        except RCLError:
            self._publish_when_readers_catch_up(pub, msg, topic)
        self.published[topic] = self.published.get(topic, 0) + 1

    def _timed_publish(self, pub, msg, topic: str) -> None:
        """``pub.publish(msg)``, keeping the longest a call took (DDS held the node up); one longer than
        SLOW_PUBLISH s goes on the log."""
        t = time.monotonic()
        pub.publish(msg)
        took = time.monotonic() - t
        if took > self.longest_publish[0]:
            self.longest_publish = (took, topic)
            if took > SLOW_PUBLISH:
                self.get_logger().warning(f"publishing on {topic} took {took:.2f} s (DDS held {self.get_name()} up)")

    def release_delayed(self) -> float:
        """Publish the messages a latency / jitter fault held back whose time has come; s to the next one."""
        while self._delayed and self._delayed[0][0] <= time.monotonic():
            _, _, pub, msg, topic = heapq.heappop(self._delayed)
            pub.publish(msg)
            self.published[topic] = self.published.get(topic, 0) + 1
        return self._delayed[0][0] - time.monotonic() if self._delayed else 1.0

    def _publish_when_readers_catch_up(self, pub, msg, topic: str) -> None:
        deadline = time.monotonic() + self.peer_timeout
        while True:
            self.blocked_publishes += 1
            # alive, only held up: no spinning here (no callback runs inside another), but the heartbeat
            # goes on (each try blocks ~100 ms), so that the watchdogs do not read back-pressure as death —
            # e.g. a crashed reader whose participant DDS has not dropped yet (its lease, ~20 s)
            self._beat()
            try:
                pub.publish(msg)
                return
            except RCLError as exc:
                if self.stop_reason is not None or time.monotonic() > deadline:
                    raise PeerError(f"{self.get_name()}: a reader of {topic} took no sample for "
                                    f"{self.peer_timeout:.0f} s ({exc}); is a node stalled?") from exc

    def diagnostics(self, level: int, message: str, values: dict) -> None:
        st = DiagnosticStatus(level=bytes([level]), name=self.get_name(), message=message,
                              hardware_id="pdtm_ros")
        st.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [st]
        self._diag_pub.publish(arr)

    def figures(self) -> dict:
        """Figures so far, for /diagnostics (counts of what was published, timing): every second while
        the node runs, and once more when it stops."""
        figures = {f"published {k}": v for k, v in self.published.items()}
        if self.blocked_publishes:
            figures["publishes blocked by a slow reader (100 ms each)"] = self.blocked_publishes
        figures["longest publish s"], figures["longest publish topic"] = self.longest_publish
        for topic, n in self.fault_drops.items():
            figures[f"fault-dropped {topic}"] = n
        return figures

    def stop(self, reason: str) -> None:
        self.stop_reason = reason

    def wait_for_peers(self, publishers, subscriptions, timeout: float) -> None:
        """Block until every (publisher, wanted subscriber count) and (subscription, wanted publisher count)
        is matched; ConfigError-style message naming what is missing after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        next_note = time.monotonic() + 10.0
        while True:
            missing = [f"{p.topic_name} (subscribers {p.get_subscription_count()}/{n})"
                       for p, n in publishers if p.get_subscription_count() < n]
            missing += [f"{s.topic_name} (publishers {self.count_publishers(s.topic_name)}/{n})"
                        for s, n in subscriptions if self.count_publishers(s.topic_name) < n]
            if not missing:
                return
            if time.monotonic() > next_note:
                self.get_logger().info(f"waiting for peers: {', '.join(missing)}")
                next_note += 10.0
            if self.stop_reason is not None:
                raise Stopped(self.stop_reason)
            if time.monotonic() > deadline:
                raise PeerError(f"{self.get_name()}: peers missing after {timeout:.0f} s: {', '.join(missing)}; "
                                "start the other rig nodes (pdtm rig starts them all) with the same "
                                "ROS_DOMAIN_ID and ROS_AUTOMATIC_DISCOVERY_RANGE")
            self.spin_for(0.05)

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end and self.stop_reason is None:
            self.executor_.spin_once(timeout_sec=min(0.01, max(end - time.monotonic(), 0.0)))


class PolledReader:
    """A raw DDS reader that no executor wakes up: its messages wait in the reader's history until
    :meth:`take_all`.  For a node that only stores what it reads (the recorder): an executor callback
    costs two thread wake-ups per message (DDS receive thread, then the executor's), a batch taken every
    few milliseconds one wake-up and ~3 µs per message.  Quacks like a subscription for
    :meth:`LabNode.wait_for_peers` (``topic_name``); not in ``node.subscriptions``, so the executor never
    sees it — :meth:`destroy` it explicitly."""

    def __init__(self, node: Node, msg_type, topic: str, qos: QoSProfile):
        check_is_valid_msg_type(msg_type)  # loads the type support
        with node.handle:
            self.handle = _rclpy.Subscription(node.handle, msg_type, topic, qos.get_c_qos_profile())
        self.msg_type, self.topic_name = msg_type, topic

    def take_all(self) -> list[tuple[bytes, dict]]:
        """Every message waiting, oldest first: (CDR bytes, info with ``received_timestamp`` ns)."""
        out = []
        with self.handle:
            while (got := self.handle.take_message(self.msg_type, True)) is not None:
                out.append(got)
        return out

    def destroy(self) -> None:
        self.handle.destroy_when_not_in_use()


class PeerError(RuntimeError):
    """A peer node the node needs did not appear."""


class RealTimeLoop:
    """Servo-rate schedule on absolute wall-clock deadlines (real clock mode).

    Tick k is due at ``t0 + k h``; a tick run more than one period after its
    deadline is counted late (never skipped: the plant's lab time stays
    aligned with the wall clock after a stall, by catching up).
    """

    def __init__(self, node: "LabNode", period: float, fn: Callable[[int], None]):
        self.node, self.h, self.fn = node, period, fn
        self.t0 = None
        self.k = 0
        self.late = 0
        self.lateness: list[float] = []

    @property
    def running(self) -> bool:
        return self.t0 is not None

    def start(self) -> None:
        self.t0 = time.monotonic()

    def time_to_next(self) -> float:
        return self.t0 + self.k * self.h - time.monotonic()

    def poll(self) -> None:
        """Run every tick that is due; ``fn(k)`` may return False when its inputs are not in yet,
        and the tick is tried again on the next event (its lateness counts)."""
        now = time.monotonic()
        while self.node.stop_reason is None and now >= self.t0 + self.k * self.h:
            lag = now - (self.t0 + self.k * self.h)
            if self.fn(self.k) is False:
                return
            self.lateness.append(lag)
            if lag > self.h:
                self.late += 1
            self.k += 1
            now = time.monotonic()

    def report(self) -> dict:
        lag = np.asarray(self.lateness) if self.lateness else np.zeros(1)
        return {"servo ticks": self.k, "late ticks": self.late,
                "late fraction": self.late / max(self.k, 1),
                "tick lateness p50 s": float(np.percentile(lag, 50)),
                "tick lateness p99 s": float(np.percentile(lag, 99))}


def run_node(factory: Callable[[], LabNode], args=None) -> int:
    """Create the node, spin it with an EventsExecutor until it stops; exit code 0 on a clean stop.

    SIGINT/SIGTERM stop the node after the current callback.  Bad parameters
    exit with code 2, missing peers with 3, an error inside a callback with 1
    (the reason on the log and on /diagnostics).
    """
    rclpy.init(args=args if args is not None else sys.argv, signal_handler_options=rclpy.SignalHandlerOptions.NO)
    node: LabNode | None = None
    signals: list[str] = []

    def on_signal(signum, _frame):
        signals.append(signal.Signals(signum).name)
        if node is not None:
            node.stop(f"signal {signals[-1]}")

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    code = 0
    try:
        node = factory()
        if signals:
            raise Stopped(f"signal {signals[0]}")
        executor = EventsExecutor()
        executor.add_node(node)
        node.executor_ = executor
        node.start()
        node.t_start = time.monotonic()
        gc.freeze()  # what start-up built (rclpy, numba, the models) is never scanned again by the collector
        node.announce_ready()
        next_report = time.monotonic() + 1.0
        while node.stop_reason is None:
            loop = node.loop
            if time.monotonic() >= next_report:
                node.diagnostics(0, "running", node.figures())
                next_report += 1.0
            try:
                wait = node.release_delayed() if node._delayed else 0.05
                if loop is not None and loop.running:
                    executor.spin_once(timeout_sec=min(max(loop.time_to_next(), 0.0), wait, 0.05))
                    loop.poll()
                else:
                    executor.spin_once(timeout_sec=min(max(wait, 0.0), 0.05))
            except Exception as exc:  # an error in a callback ends the node, loudly and with a reason
                node.get_logger().error("".join(traceback.format_exception(exc)))
                node.abort(f"{type(exc).__name__}: {exc}")
        node.shutdown()
        node.get_logger().info(f"stopped: {node.stop_reason}")
        code = 1 if node.failed else 0
    except Stopped as exc:
        if node is not None:
            node.get_logger().info(f"stopped before the test started: {exc}")
    except ConfigError as exc:
        print(f"{getattr(factory, '__name__', 'node')}: error: {exc}", file=sys.stderr)
        code = 2
    except PeerError as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = 3
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code


def as_array(values) -> np.ndarray:
    return np.asarray(values, dtype=float)
