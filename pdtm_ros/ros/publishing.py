"""Publishing for the lab's nodes: counted sends, injected signal-path faults, back-pressure, raw readers."""
from __future__ import annotations

import heapq
import importlib
import itertools
import time

from builtin_interfaces.msg import Time
from rclpy._rclpy_pybind11 import RCLError
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecyclePublisher
from rclpy.lifecycle.managed_entity import SimpleManagedEntity
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile
from rclpy.type_support import check_is_valid_msg_type
from sensor_msgs.msg import JointState

from pdtm_ros.core.faults import TopicFaults

SLOW_PUBLISH = 0.25  # s: a publish call that took longer is logged (Publishing.send)


class PeerError(RuntimeError):
    """A peer node the node needs did not appear."""


class BytesPublisher(Publisher):
    """rclpy's Publisher, but ready CDR bytes (the servo messages, ros/servo_cdr.py) go straight to rcl's
    serialized publish: rclpy's ``publish`` checks the message against the publisher's type (a metaclass
    instance check) and enters the handle's context on every call, a good part of a servo write
    (bench/bench_dds.py).  The handle needs no guard here: a lab node publishes and is destroyed on one
    thread, and a call on a destroyed publisher still fails (RCLError, where rclpy's raises InvalidHandle).
    A message object takes rclpy's path."""

    is_activated = True  # (a plain publisher always publishes; a LifecycleBytesPublisher only while enabled)

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._publish_bytes = self.handle.publish_raw

    def publish(self, msg) -> None:
        if type(msg) is bytes:
            self._publish_bytes(msg)
        else:
            super().publish(msg)


class LifecycleBytesPublisher(LifecyclePublisher, BytesPublisher):
    """rclpy's LifecyclePublisher (a managed entity of its node: enabled by the node's activate, disabled by
    its deactivate; disabled, ``publish`` drops the message) with :class:`BytesPublisher`'s path for ready
    CDR bytes: the servo streams of the plant (``LabNode.create_servo_publisher``), so that an inactive
    plant publishes nothing.  (rclpy's own LifecyclePublisher would take rclpy's slower path for bytes.)
    The compiled plant loop publishes on the same publisher's rcl handle, below this gate: it runs from the
    building's tick 0, after the activation, until the node stops (ros/compiled/plant_loop.py)."""

    def __init__(self, *args, **kwargs):
        SimpleManagedEntity.__init__(self)  # disabled until the node's activate
        BytesPublisher.__init__(self, *args, **kwargs)

    def publish(self, msg) -> None:
        if self._enabled:
            BytesPublisher.publish(self, msg)


class Publishing:
    """Mixin of :class:`pdtm_ros.ros.lab_node.LabNode`: every publish goes through :meth:`send`, which counts
    it, applies the fault plan's latency / jitter / drop faults to the topics :meth:`inject_faults_on` names,
    and rides out a slow reader's back-pressure (sim clock).  Needs ``self.fault_plan``, ``self.peer_timeout``,
    ``self.stop_reason`` and ``self._beat`` from the node."""

    def create_publisher(self, *args, **kwargs):
        """rclpy's, with :class:`BytesPublisher` (unless a ``publisher_class`` is given)."""
        kwargs.setdefault("publisher_class", BytesPublisher)
        return super().create_publisher(*args, **kwargs)

    def _init_publishing(self) -> None:
        self.published: dict[str, int] = {}
        self.blocked_publishes = 0  # sim clock: publishes that waited for a slow reader (see send)
        self.longest_publish = (0.0, "")  # (s, topic) of the longest publish call (not back-pressure retries)
        self.topic_faults: dict[str, TopicFaults] = {}  # topics this node publishes with injected faults
        self.fault_drops: dict[str, int] = {}
        self._delayed: list = []  # heap of (release time, seq, publisher, message, topic)
        self._seq = itertools.count()

    def inject_faults_on(self, *topics: str) -> None:
        """Apply the fault plan's latency / jitter / drop faults to what this node publishes on ``topics``."""
        for topic in topics:
            faults = TopicFaults(self.fault_plan, topic)
            if faults:
                self.topic_faults[topic] = faults

    def send(self, pub, msg, topic: str) -> None:
        """Publish ``msg`` (a message or its CDR bytes) on ``pub`` and count it.

        A reliable KEEP_ALL writer (sim clock) whose slowest reader is a full history behind blocks for
        Fast DDS's max_blocking_time (100 ms) and then fails: in lockstep that is back-pressure from a
        slow reader on a busy machine (or a dead one DDS still counts), not a fault, so the sample is
        offered again until the reader catches up or is dropped; only a reader stuck for
        ``peer_timeout`` s stops the node.  A lifecycle publisher of a node that is not active publishes
        nothing, and nothing is counted."""
        if not pub.is_activated:
            return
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
            if pub.is_activated:  # (a lifecycle publisher disabled meanwhile publishes nothing)
                pub.publish(msg)
                self.published[topic] = self.published.get(topic, 0) + 1
        return self._delayed[0][0] - time.monotonic() if self._delayed else 1.0

    def attend(self) -> float:
        """Work whose time has come that no message or timer brings (the spin loop calls this before each
        wait): here the messages a latency / jitter fault held back.  Returns s until the next such work,
        so that the loop wakes then (a node that adds work of its own extends this)."""
        return self.release_delayed()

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


    def publishing_figures(self) -> dict:
        """Counts of what was published, back-pressure, the longest publish call, fault drops."""
        figures = {f"published {k}": v for k, v in self.published.items()}
        if self.blocked_publishes:
            figures["publishes blocked by a slow reader (100 ms each)"] = self.blocked_publishes
        figures["longest publish s"], figures["longest publish topic"] = self.longest_publish
        for topic, n in self.fault_drops.items():
            figures[f"fault-dropped {topic}"] = n
        return figures


def msg_class(msgtype: str):
    """The message class of a ROS type name such as ``sensor_msgs/msg/JointState``."""
    pkg, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def joint_state(names, stamp: Time, position=(), velocity=(), effort=()) -> JointState:
    msg = JointState()
    msg.header.stamp = stamp
    msg.name = names
    msg.position = [float(v) for v in position]
    msg.velocity = [float(v) for v in velocity]
    msg.effort = [float(v) for v in effort]
    return msg


class PolledReader:
    """A raw DDS reader that no executor wakes up: its messages wait in the reader's history until
    :meth:`take_all`.  For a node that only stores what it reads (the recorder): an executor callback
    costs two thread wake-ups per message (DDS receive thread, then the executor's), a batch taken every
    few milliseconds one wake-up and a copy per message.  Quacks like a subscription for
    :meth:`LabNode.wait_for_peers` (``topic_name``) and for a container's direct hand-off
    (:class:`~pdtm_ros.ros.intra_process.LocalDelivery`: a sibling's message comes by :meth:`callback` and waits
    beside DDS's); not in ``node.subscriptions``, so the executor never sees it (the node lists it in
    ``polled_readers``) — :meth:`destroy` it explicitly."""

    raw = True  # (a hand-off gives it CDR bytes)

    def __init__(self, node: Node, msg_type, topic: str, qos: QoSProfile):
        check_is_valid_msg_type(msg_type)  # loads the type support
        with node.handle:
            self.handle = _rclpy.Subscription(node.handle, msg_type, topic, qos.get_c_qos_profile())
        self.msg_type, self.topic_name = msg_type, topic
        self.handed: list[tuple[bytes, dict]] = []  # messages a sibling in this process handed it, not taken yet
        self.destroyed = False
        node.polled_readers = [*getattr(node, "polled_readers", ()), self]

    def callback(self, data: bytes) -> None:
        """A sibling's message, handed over in this process (its participant ignores its own endpoints)."""
        if not self.destroyed:
            self.handed.append((data, {"received_timestamp": time.time_ns()}))

    def take_all(self) -> list[tuple[bytes, dict]]:
        """Every message waiting, oldest first: (CDR bytes, info with ``received_timestamp`` ns).  (A topic's
        writer is either in this process, its messages handed over, or not: one of the two is empty.)"""
        out, self.handed = self.handed, []
        with self.handle:
            while (got := self.handle.take_message(self.msg_type, True)) is not None:
                out.append(got)
        return out

    def destroy(self) -> None:
        self.destroyed, self.handed = True, []
        self.handle.destroy_when_not_in_use()
