"""`pdtm rig --foxglove [PORT]`: the rig's topics live in Foxglove, through the ``foxglove-sdk`` WebSocket server.

One more ROS node, off the loop as the console is (:mod:`.live`): the step-rate topics by callback, every
message; the servo-rate streams with best-effort readers taken in batches (``PolledReader``) 30 times a
second, every :data:`DECIMATE`-th tick forwarded (256 Hz of lab time at 1024 Hz; a slow bridge loses
samples, never holds the sim lockstep back).  Each topic is a Foxglove channel with the message's CDR
bytes (``cdr``) and its ``ros2msg`` schema, the same as in the rig's bag (``io/bag.ros2msg_schema``), and
the same time stamps as the bag (sim clock: a servo message's tick time, a step message the newest tick
before it; real clock: the time it was taken), so ``config/foxglove/pdtm.json`` shows a live rig and its
bag alike.  The server binds 127.0.0.1.
"""
from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

DECIMATE = 4  # servo ticks per forwarded sample
BATCH_PERIOD = 1.0 / 30.0  # s between batches taken from the servo readers


def serve(run: Path, port: int) -> int:
    import foxglove

    from pdtm_ros.console.live import console_config
    from pdtm_ros.io.bag import ros2msg_schema, stamp_ns
    from pdtm_ros.launch.operator import DOMAIN_FILE
    from pdtm_ros.interfaces import SERVO_TOPICS
    from pdtm_ros.nodes.publishing import PolledReader, msg_class
    from pdtm_ros.nodes.qos import rig_topics
    from pdtm_ros.nodes.dds import keep_dds_local

    cfg = console_config(run)
    sim = cfg.shared["clock_mode"] == "sim"
    rate = float(cfg.shared["servo_rate_hz"])
    os.environ["ROS_DOMAIN_ID"] = (Path(run) / DOMAIN_FILE).read_text().strip()
    keep_dds_local()
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    server = foxglove.start_server(name="pdtm_ros", host="127.0.0.1", port=port)
    rclpy.init(args=[], signal_handler_options=rclpy.SignalHandlerOptions.NO)
    node = rclpy.create_node("foxglove_bridge", start_parameter_services=False)
    channels, polled = {}, []
    newest = [0]  # ns: the newest servo tick time forwarded (sim clock: the step messages' time stamp)
    best_effort = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=4096, reliability=ReliabilityPolicy.BEST_EFFORT,
                             durability=DurabilityPolicy.VOLATILE)
    for topic, (msgtype, qos) in sorted(rig_topics(cfg).items()):
        channels[topic] = foxglove.Channel(topic, message_encoding="cdr",
                                           schema=foxglove.Schema(name=msgtype, encoding="ros2msg",
                                                                  data=ros2msg_schema(msgtype)))
        if topic in SERVO_TOPICS:
            polled.append(PolledReader(node, msg_class(msgtype), topic, best_effort))
        else:
            def forward(data, ch=channels[topic]):
                ch.log(bytes(data), log_time=newest[0] if sim else time.time_ns())
            node.create_subscription(msg_class(msgtype), topic, forward, qos, raw=True)
    executor = EventsExecutor()
    executor.add_node(node)
    print(f"pdtm foxglove: serving the rig's {len(channels)} topics on ws://127.0.0.1:{server.port} "
          f"(Foxglove: open a connection to it; layout config/foxglove/pdtm.json)", flush=True)
    stop: list[int] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _f: stop.append(signum))
    next_batch = time.monotonic()
    try:
        while not stop:
            executor.spin_once(timeout_sec=max(0.0, min(0.01, next_batch - time.monotonic())))
            if time.monotonic() < next_batch:
                continue
            next_batch += BATCH_PERIOD
            for reader in polled:
                ch = channels[reader.topic_name]
                for data, info in reader.take_all():
                    ns = stamp_ns(data)
                    if int(round(ns * rate / 1e9)) % DECIMATE:
                        continue
                    newest[0] = max(newest[0], ns)
                    ch.log(bytes(data), log_time=ns if sim else info["received_timestamp"])
    finally:
        for r in polled:
            r.destroy()
        node.destroy_node()
        rclpy.shutdown()
        server.stop()
    return 0


def main(argv=None) -> int:
    import argparse

    from pdtm_ros.params.config import ConfigError

    p = argparse.ArgumentParser(prog="pdtm_ros.console.foxglove")
    p.add_argument("run", help="the output directory of a running `pdtm rig`")
    p.add_argument("--port", type=int, default=8765)
    args = p.parse_args(argv)
    try:
        return serve(Path(args.run), args.port)
    except ConfigError as exc:
        print(f"pdtm: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
