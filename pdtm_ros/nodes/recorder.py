"""`recorder` node: writes every rig topic to a rosbag2 directory with MCAP storage.

CDR bytes are stored as received (raw subscriptions).  The servo-rate streams
(one message per servo tick: DAQ, currents, forces, positions, true state,
/clock) are read by :class:`PolledReader` s and taken in batches every
POLL_PERIOD s instead of one executor callback each (the recorder is not in any
loop: no need to wake it per message).
Time stamps of the bag (a strategy chosen once, :class:`~pdtm_ros.io.bag.TickTime` or
:class:`~pdtm_ros.io.bag.ReceiveTime`): a servo message's own tick time in sim mode (its header stamp,
/clock's time — what ``use_sim_time`` would read at its receipt in the lockstep), the DDS reception time
in real mode; the other topics arrive by callback and get the newest sim time (sim) or the system clock
(real).  On
stop it closes the bag with, in its custom data, the test's status
(completed / aborted and why), the count of messages recorded per topic and
the count each publisher reported in its final /diagnostics; any difference
is reported as dropped messages, loudly.  Before closing (the test's end, SIGINT
or SIGTERM) it takes every message still queued for it, then destroys its
readers, so that it has acknowledged nothing it did not record.  A recorder
stopped before the test started closes its bag as aborted too.  The bag also
holds, on ``/pdtm/params_file``, the text of the params file(s) the recorder was
started with (for a rig: the whole test).  A PDTC restarted after a crash sends again the step
messages its predecessor had not seen acknowledged; a byte-identical copy of a /pdtc/state or
/pdtc/command message already recorded is not recorded twice (counted in the bag's custom data).

Live views: the recorder feeds the browser console and the Foxglove bridge, so that they add no reader
to any servo topic (each remote reader costs a servo writer one more delivery per sample: bench/bench_dds.py).  Of each
servo stream it records it republishes every ``interfaces.live_decimation``-th tick (128 Hz of lab time at
1024 Hz), the received CDR bytes unchanged, on ``interfaces.live_topic(topic)`` (``/pdtm/live/...``, best
effort, in time order, batch by batch), and only while that topic has a reader: with no live view it costs
one subscriber count per topic and batch.  The live topics are not recorded (the bag holds what they copy).

A recorder cleaned up (the lifecycle's cleanup, before the test started) closes its bag as aborted; configured
again it needs a new ``output`` directory (a bag is never overwritten).

With ``PDTM_SERVO=compiled`` (``pdtm rig --servo compiled``) the servo-rate readers are taken by one compiled
call per batch (:mod:`pdtm_ros.ros.compiled.recorder_take`: the same messages, times and order, without an
rclpy take per message); the bag is the Python path's.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import String

from pdtm_ros.io.bag import T_PARAMS_FILE, BagWriter, ReceiveTime, TickTime, TopicInfo, stamp_ns
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from pdtm_ros.interfaces import (SERVO_TOPICS, T_COMMAND, T_DIAGNOSTICS, T_ESTOP, T_HEARTBEAT, T_PSD_STATE,
                                  T_STATUS, live_decimation, live_topic, recorded_topics)
from pdtm_ros.params.config import ConfigError
from pdtm_ros.ros.codecs import decode_test_status
from pdtm_ros.ros.lab_node import LabNode, Stopped
from pdtm_ros.ros.publishing import PeerError, PolledReader, msg_class
from pdtm_ros.ros.qos import LATCHED_QOS, LIVE_QOS, rig_topics
from pdtm_ros.ros.runner import run_node


RESENDABLE = (T_PSD_STATE, T_COMMAND)  # a restarted PDTC re-sends these (nodes/pdtc.py): kept once
ON_DEMAND = (T_ESTOP,)  # recorded when published; no writer to wait for at the start
LIVENESS = (T_HEARTBEAT, T_DIAGNOSTICS)  # periodic while any node lives, the recorder's own beats among them
POLL_PERIOD = 0.01  # s between batches taken from the servo-rate readers
SERVO_TAKE = "servo take"  # a figure: what takes the servo-rate readers' messages (python, or the compiled take)


class RecorderNode(LabNode):
    section = "recorder"
    ring = None  # the compiled take of the servo-rate readers (configure), if PDTM_SERVO=compiled

    def __init__(self):
        super().__init__("recorder")

    def configure(self) -> None:
        p = self.params()
        available = rig_topics(self.cfg)
        wanted = recorded_topics(self.cfg)  # (each one the rig carries: node_config checked it)
        if Path(p["output"]).exists():
            raise ConfigError(f"recorder.output: {p['output']} exists already, and a bag is never overwritten (a bag "
                              "a cleanup closed stays there, aborted); set the recorder's output parameter to a new "
                              "directory (ros2 param set /recorder output DIR) and configure it again")
        self.bag = BagWriter(Path(p["output"]))
        self.bag_time = TickTime(self.take_polled) if self.sim else ReceiveTime()
        self.subs = []
        self.polled: list[PolledReader] = []
        self.live = {}  # servo topic -> publisher of its decimated copy for live views
        self.live_every = live_decimation(self.ticks.rate)
        self.live_published = 0
        self.test_status = ("unknown", "no status from the pdtc")
        self.reported: dict[str, dict[str, int]] = {}
        self.resent: dict[str, int] = {}  # identical re-sends not recorded twice
        self._store_params_files()
        for topic in wanted:
            msgtype, qos = available[topic]
            self.bag.add_topic(TopicInfo(topic, msgtype, qos.reliability == ReliabilityPolicy.RELIABLE,
                                         qos.durability == DurabilityPolicy.TRANSIENT_LOCAL, qos.depth))
            # a deep reader queue: the recorder must ride out a stall of its own without losing a message
            reader_qos = QoSProfile(history=qos.history, depth=max(qos.depth, 5000), reliability=qos.reliability,
                                    durability=qos.durability) if qos.history == HistoryPolicy.KEEP_LAST else qos
            if topic in SERVO_TOPICS:
                self.polled.append(PolledReader(self, msg_class(msgtype), topic, reader_qos))
                self.live[topic] = self.create_publisher(msg_class(msgtype), live_topic(topic), LIVE_QOS)
                self.subs.append(self.polled[-1])
            else:
                self.subs.append(self.create_subscription(msg_class(msgtype), topic, self._writer_for(topic),
                                                          reader_qos, raw=True))
        self.ring = self._compiled_take()
        if self.polled:
            self.create_timer(POLL_PERIOD, self.take_polled)

    def _compiled_take(self):
        """The compiled take of the servo-rate readers if ``PDTM_SERVO=compiled`` (None: the Python path's)."""
        from pdtm_ros.ros.compiled import servo_path

        try:
            if not self.polled or servo_path() != "compiled":
                return None
        except ValueError as exc:  # (PDTM_SERVO neither python nor compiled: what to set)
            raise ConfigError(str(exc)) from None
        from pdtm_ros.interfaces import SERVO_ENV
        from pdtm_ros.ros.compiled.recorder_take import RingTake
        from pdtm_ros.ros.rcl_direct import RclMismatch

        try:
            return RingTake(self.polled, self.context)
        except RclMismatch as exc:
            raise ConfigError(f"{SERVO_ENV}=compiled: {exc}") from None

    def take_polled(self) -> None:
        """Record what waits in the servo-rate readers, in time order, and republish its live ticks on the
        live topics that have a reader; sim: the newest tick time read becomes the time stamp of the topics
        that arrive by callback."""
        topics = [reader.topic_name for reader in self.polled]
        lives = [self.live[topic] if self.live[topic].get_subscription_count() else None for topic in topics]
        if self.ring is not None and not any(reader.handed for reader in self.polled):
            batch = self._ring_batch(topics, lives)
        else:
            time_of = self.bag_time.of
            batch = [(time_of(data, info), topic, data, live)
                     for reader, topic, live in zip(self.polled, topics, lives) for data, info in reader.take_all()]
            batch.sort(key=lambda item: item[0])
        if not batch:
            return
        add, tick_of, every = self.bag.add, self.ticks.tick_of_ns, self.live_every
        for t, topic, data, live in batch:
            add(topic, data, t)
            if live is not None and tick_of(stamp_ns(data)) % every == 0:
                live.publish(data)
                self.live_published += 1
        self.bag_time.recorded(batch[-1][0])

    def _ring_batch(self, topics: list[str], lives: list) -> list[tuple]:
        """:meth:`take_polled`'s batch by the compiled take: (bag time, topic, CDR bytes, live publisher or
        None) of every message waiting, in the bag's time order (a stable sort of the readers' messages, each
        reader's oldest first, as the Python path's sort); a ring that fills is taken again and the whole batch
        sorted at once."""
        from pdtm_ros.ros.compiled import recorder_take as ring

        parts, data, full = [], [], True
        while full:
            slots, more, full = self.ring.take()
            parts.append(slots.copy())
            data += more
        if not data:
            return []
        slots = np.concatenate(parts)
        column = slots[:, ring.STAMP if self.bag_time.by == "stamp" else ring.RECEIVED]
        times, readers = column.tolist(), slots[:, ring.READER].tolist()
        return [(times[i], topics[readers[i]], data[i], lives[readers[i]])
                for i in np.argsort(column, kind="stable").tolist()]

    def figures(self) -> dict:
        return {**super().figures(), "live samples republished": self.live_published,
                SERVO_TAKE: "python" if self.ring is None else self.ring.name}

    def _writer_for(self, topic: str):
        add = self.bag.add
        now = self.bag_time.receive_ns  # (ns)
        if topic == T_STATUS:
            def cb(data):
                add(topic, data, now())
                st = decode_test_status(deserialize_message(data, DiagnosticArray))
                self.test_status = (st.status, st.detail)
        elif topic == T_DIAGNOSTICS:
            def cb(data):
                add(topic, data, now())
                for st in deserialize_message(data, DiagnosticArray).status:
                    if not st.message.startswith("stopped"):
                        continue  # counts so far; only a node's final report is compared
                    counts = {kv.key[len("published "):]: int(kv.value) for kv in st.values
                              if kv.key.startswith("published ")}
                    if counts:
                        self.reported[st.name] = counts
        elif topic in RESENDABLE:
            seen = set()

            def cb(data):
                data = bytes(data)
                if data in seen:  # a restarted PDTC sent again what the recorder already holds
                    self.resent[topic] = self.resent.get(topic, 0) + 1
                    return
                seen.add(data)
                add(topic, data, now())
        else:
            def cb(data):
                add(topic, data, now())
        return cb

    def _store_params_files(self) -> None:
        """Write the text of every ``--params-file`` of this process into the bag (T_PARAMS_FILE)."""
        argv = sys.argv
        files = [argv[i + 1] for i, a in enumerate(argv[:-1]) if a == "--params-file"]
        if not files:
            return
        self.bag.add_topic(TopicInfo(T_PARAMS_FILE, "std_msgs/msg/String", True, True, LATCHED_QOS.depth))
        for f in files:
            self.bag.add(T_PARAMS_FILE, serialize_message(String(data=Path(f).read_text())), self.bag_time.receive_ns())

    def release(self) -> None:
        """Cleanup (before the test started: the recorder was never activated): what waits in its readers is
        recorded, and the bag is closed as aborted, whatever status it heard: a bag closed by a cleanup never
        claims a completed test."""
        self.take_polled()
        self._close(cleaned_up=True)

    def start(self):
        try:
            yield from self.wait_for_peers([], [(s, 1) for s in self.subs if s.topic_name not in ON_DEMAND], self.peer_timeout)
        except (Stopped, PeerError) as exc:
            self.stop_reason = self.stop_reason or f"{exc}"
            self._close()
            raise

    def drain(self, quiet: float = 0.3, limit: float = 6.0) -> None:
        """Before closing: take every message still queued for the recorder (on a busy machine it may run
        behind the test), until nothing but heartbeats and diagnostics came for ``quiet`` s (they never stop
        while a node lives, this one included) or ``limit`` s passed."""
        end = time.monotonic() + limit
        last, idle_since = -1, time.monotonic()
        while time.monotonic() < end:
            self.executor_.spin_once(timeout_sec=0.05)
            self.take_polled()
            total = sum(i.count for t, i in self.bag.topics.items() if t not in LIVENESS)
            if total != last:
                last, idle_since = total, time.monotonic()
            elif time.monotonic() - idle_since > quiet:
                return

    def shutdown(self) -> None:
        try:
            self.drain()
        except Exception as exc:  # noqa: BLE001 - the bag must be closed whatever a late callback did
            self.get_logger().error(f"while taking the last messages: {type(exc).__name__}: {exc}")
        for sub in self.subs:  # acknowledge nothing more than what is in the bag
            if isinstance(sub, PolledReader):
                sub.destroy()
            else:
                self.destroy_subscription(sub)
        self._close()
        super().shutdown()

    def _close(self, cleaned_up: bool = False) -> None:
        """Close the bag with the test's status (``cleaned_up``: aborted, by the recorder's cleanup)."""
        if self.ring is not None:  # (no take after the bag is closed; the readers' handles released)
            self.ring.close()
        status, detail = self.test_status
        completed = status == "done" and not cleaned_up
        stopped_by = "its cleanup (lifecycle), before the test started" if cleaned_up else self.stop_reason
        published: dict[str, int] = {}
        for counts in self.reported.values():
            for topic, n in counts.items():
                published[topic] = published.get(topic, 0) + n
        recorded = {t: i.count for t, i in self.bag.topics.items()}
        drops = {t: published[t] - recorded.get(t, 0) for t in published
                 if t in recorded and published[t] != recorded[t]}
        if drops:
            self.get_logger().error(f"MESSAGES DROPPED (published - recorded): {drops}")
        self.bag.close({
            "pdtm.status": "completed" if completed else "aborted",
            "pdtm.reason": detail if completed else f"{status}: {detail}; recorder stopped by {stopped_by}",
            "pdtm.recorded_counts": json.dumps(recorded),
            "pdtm.published_counts": json.dumps(published),
            "pdtm.dropped": json.dumps(drops),
            "pdtm.resent_not_recorded_twice": json.dumps(self.resent),
            "pdtm.clock_mode": self.cfg.shared["clock_mode"],
            "pdtm.ac_mode": self.cfg.shared["ac_mode"],
        })
        self.get_logger().info(f"bag {self.bag.path} closed: {'completed' if completed else 'aborted'}, "
                               f"{sum(recorded.values())} messages")


def main(args=None) -> int:
    return run_node(RecorderNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
