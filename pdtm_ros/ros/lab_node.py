"""The base of the lab's nodes: validated parameters, heartbeat, status on /diagnostics, a stoppable spin.

Nodes are thin adapters: they turn messages into numpy arrays, call the core (:mod:`pdtm_ros.core`) exactly
as the single-process reference does, and turn the results back into messages.  A node runs alone in its
process (:func:`pdtm_ros.ros.runner.run_node`) or with others in a container (``lab_container``).
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np
import rclpy.duration
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from std_msgs.msg import String

from pdtm_ros.core.faults import FaultPlan
from pdtm_ros.core.servo_driver import DeadlineLoop, Lockstep, driver_for
from pdtm_ros.params.assembly import make_fault_plan
from pdtm_ros.interfaces import (HEARTBEAT_PERIOD, T_DIAGNOSTICS, T_HEARTBEAT, T_READY, floor_names, faultable_topics,
                                 recorder_reads)
from pdtm_ros.ros.node_log import NodeLogger
from pdtm_ros.ros.publishing import PeerError, Publishing
from pdtm_ros.ros.qos import LATCHED_QOS, STEP_QOS, servo_qos
from pdtm_ros.ros.servo_time import TickClock
from pdtm_ros.params.config import LabConfig, node_config


class Stopped(Exception):
    """Raised inside the spin loop to end a node cleanly."""


PROCESS_CPU = "process CPU s"  # a node's figure: user + system CPU time of its process, every thread, s
SERVO_LOOP = "servo loop"  # a node's figure: the compiled loop that runs its servo ticks (ros/compiled), if one does


class LabNode(Publishing, Node):
    """Base of the rig nodes: validated parameters, status on /diagnostics, a stoppable spin loop."""

    section = ""

    def __init__(self, name: str):
        super().__init__(name, automatically_declare_parameters_from_overrides=True)
        self._logger = NodeLogger(self.get_logger().name)  # (rclpy's looks up its caller on every message: ros/node_log.py)
        # the parameters given to this node (params file, /** and its own section), not rclpy's built-ins
        params = {name: p.value for name, p in self._parameter_overrides.items()
                  if name not in ("use_sim_time", "start_type_description_service")}
        self.cfg: LabConfig = node_config(self.section, params, f"node {name} parameters")
        self.n = self.cfg.n_floors  # 0 for the recorder, which needs no floor count
        self.names = floor_names(self.n)
        self.sim = self.cfg.shared["clock_mode"] == "sim"
        self.ticks = TickClock(self.cfg.shared["servo_rate_hz"])
        self.servo_qos = servo_qos(self.sim)
        self._init_publishing()
        self._diag_pub = self.create_publisher(DiagnosticArray, T_DIAGNOSTICS, STEP_QOS)
        self._ready_pub = self.create_publisher(String, T_READY, LATCHED_QOS)
        beat, beat_pub = String(data=name), self.create_publisher(String, T_HEARTBEAT, STEP_QOS)
        self._beat = lambda: self._timed_publish(beat_pub, beat, T_HEARTBEAT)
        self.create_timer(HEARTBEAT_PERIOD, self._beat)  # the watchdogs' sign of life
        self.stop_reason: str | None = None
        self.failed = False
        self.peer_timeout = float(self.cfg.shared["peer_timeout"])
        self.loop: Lockstep | DeadlineLoop | None = None  # a servo role's driver (servo_driver), the spin loop's to poll
        self.fault_plan = self._load_fault_plan()
        self.t_start = time.monotonic()
        self.compiled = None  # the compiled servo loop that runs this node's ticks (ros/compiled), if one does

    def _load_fault_plan(self) -> FaultPlan:
        path = self.cfg.shared["fault_plan"]
        if not path or self.n == 0:  # the recorder injects nothing
            return FaultPlan([])
        # (the bridge learns n from its parameters)
        return make_fault_plan(self.cfg, self.n, faultable_topics(self.cfg), path)

    def servo_subscription(self, msg_type, topic: str, callback):
        """A servo topic's subscription of CDR bytes: the executor's, calling ``callback(data)``, or, when
        ``PDTM_SERVO=compiled`` (the launcher sets it only where a compiled loop runs the process's nodes), the
        compiled loop's alone (:func:`pdtm_ros.ros.rcl_direct.create_loop_subscription`: the same topic, type
        and QoS in the graph, never taken from by the executor)."""
        from pdtm_ros.ros.compiled import servo_path

        if servo_path() == "compiled":
            from pdtm_ros.ros.rcl_direct import create_loop_subscription

            return create_loop_subscription(self, msg_type, topic, self.servo_qos)
        return self.create_subscription(msg_type, topic, callback, self.servo_qos, raw=True)

    def recorder_reads(self, topic: str) -> int:
        """1 if the rig's recorder reads ``topic`` (a reader to wait for), else 0 (interfaces.recorder_reads)."""
        return recorder_reads(self.cfg, topic)

    def lab_time(self) -> float:
        """s since this node started its test (real clock: the lab time fault windows refer to)."""
        return time.monotonic() - self.t_start

    def servo_driver(self, tick=None, **options) -> Lockstep | DeadlineLoop:
        """This node's servo loop in its clock mode, chosen here once: the lockstep (sim) or the deadline loop
        (real, ``options`` of :class:`~pdtm_ros.core.servo_driver.DeadlineLoop`), calling ``tick(k)``; a stop
        ends a real-clock poll between two ticks."""
        return driver_for(self.cfg.shared["clock_mode"], self.ticks.rate, tick,
                          stopped=lambda: self.stop_reason is not None, **options)

    def start(self) -> None:
        """Wait for peers, announce readiness; subclasses extend it."""

    def attend(self) -> float:
        """The work of :meth:`Publishing.attend`; and a compiled servo loop that ended by itself ends the
        node with its reason."""
        if self.compiled is not None and self.stop_reason is None and (why := self.compiled.failure()):
            self.abort(why)
        return super().attend()

    def shutdown(self) -> None:
        """Publish the final report on /diagnostics (what was published, timing figures) and make sure
        the readers have it before the node goes away (a compiled servo loop stopped first)."""
        if self.compiled is not None:
            self.compiled.stop()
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
        if self.compiled is not None:
            self.compiled.sync()
        figures = self.publishing_figures()
        figures[PROCESS_CPU] = round(time.process_time(), 3)  # (a container's nodes: their process's, each)
        if self.compiled is not None:
            figures[SERVO_LOOP] = self.compiled.name
        return figures

    def stop(self, reason: str) -> None:
        self.stop_reason = reason

    def wait_for_peers(self, publishers, subscriptions, timeout: float) -> None:
        """Block until every (publisher, wanted subscriber count) and (subscription, wanted publisher count)
        is matched; ConfigError-style message naming what is missing after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        next_note = time.monotonic() + 10.0
        while True:
            missing = [f"{p.topic_name} (subscribers {subscribers(p)}/{n})" for p, n in publishers if subscribers(p) < n]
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


def subscribers(pub) -> int:
    """Subscriptions a publisher reaches: those DDS matched, and its container siblings' (ros/intra_process.py)."""
    return pub.get_subscription_count() + len(getattr(pub, "local_readers", ()))


def as_array(values) -> np.ndarray:
    return np.asarray(values, dtype=float)
