"""`pdtm rig --foxglove [PORT]`: the rig's topics live in Foxglove, through the ``foxglove-sdk`` WebSocket server.

One more ROS node, off the loop as the console is (:mod:`.live`): the step-rate topics by callback, every
message; the servo-rate streams from the recorder's decimated copies (``/pdtm/live/...``, :mod:`.feed`: no
reader on a servo topic; without a recorder, best-effort readers of the servo topics themselves, which the
log then says cost the servo loop), taken in batches (``PolledReader``) 30 times a second, every
``interfaces.live_decimation``-th tick forwarded (128 Hz of lab time at 1024 Hz; a slow bridge loses
samples, never holds the recorder or the sim lockstep back).  Each topic is a Foxglove channel with the message's CDR
bytes (``cdr``) and its ``ros2msg`` schema, the same as in the rig's bag (``io/bag.ros2msg_schema``), and
the same time stamps as the bag (sim clock: a servo message's tick time, a step message the newest tick
before it; real clock: the time the bridge took it, for a copy up to the recorder's batch period, 10 ms,
after the bag's), so ``config/foxglove/pdtm.json`` shows a live rig and its
bag alike.  The server binds 127.0.0.1.
"""
from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

BATCH_PERIOD = 1.0 / 30.0  # s between batches taken from the servo readers


def serve(run: Path, port: int) -> int:
    import foxglove

    from pdtm_ros.console.feed import ServoFeed
    from pdtm_ros.console.live import console_config
    from pdtm_ros.io.bag import ros2msg_schema, stamp_ns
    from pdtm_ros.launch.operator import DOMAIN_FILE
    from pdtm_ros.interfaces import SERVO_TOPICS, live_decimation
    from pdtm_ros.ros.publishing import msg_class
    from pdtm_ros.ros.qos import rig_topics
    from pdtm_ros.platform.dds import keep_dds_local
    from pdtm_ros.ros.servo_time import TickClock

    cfg = console_config(run)
    sim = cfg.shared["clock_mode"] == "sim"
    ticks = TickClock(float(cfg.shared["servo_rate_hz"]))
    os.environ["ROS_DOMAIN_ID"] = (Path(run) / DOMAIN_FILE).read_text().strip()
    keep_dds_local()
    import rclpy
    from rclpy.experimental import EventsExecutor

    server = foxglove.start_server(name="pdtm_ros", host="127.0.0.1", port=port)
    rclpy.init(args=[], signal_handler_options=rclpy.SignalHandlerOptions.NO)
    node = rclpy.create_node("foxglove_bridge", start_parameter_services=False)
    channels, servo = {}, {}
    newest = [0]  # ns: the newest servo tick time forwarded (sim clock: the step messages' time stamp)
    every = live_decimation(ticks.rate)
    for topic, (msgtype, qos) in sorted(rig_topics(cfg).items()):
        channels[topic] = foxglove.Channel(topic, message_encoding="cdr",
                                           schema=foxglove.Schema(name=msgtype, encoding="ros2msg",
                                                                  data=ros2msg_schema(msgtype)))
        if topic in SERVO_TOPICS:
            servo[topic] = msg_class(msgtype)
        else:
            def forward(data, ch=channels[topic]):
                ch.log(bytes(data), log_time=newest[0] if sim else time.time_ns())
            node.create_subscription(msg_class(msgtype), topic, forward, qos, raw=True)
    feed = ServoFeed(node, cfg, servo)
    feed.announce("pdtm foxglove")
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
            for topic in servo:
                ch = channels[topic]
                for data, info in feed.take(topic):
                    ns = stamp_ns(data)
                    if ticks.tick_of_ns(ns) % every:
                        continue
                    newest[0] = max(newest[0], ns)
                    ch.log(bytes(data), log_time=ns if sim else info["received_timestamp"])
    finally:
        feed.destroy()
        node.destroy_node()
        rclpy.shutdown()
        server.stop()
    return 0


def main(argv=None) -> int:
    import argparse

    from pdtm_ros.console.paths import tcp_port
    from pdtm_ros.params.config import ConfigError

    p = argparse.ArgumentParser(prog="pdtm_ros.console.foxglove")
    p.add_argument("run", help="the output directory of a running `pdtm rig`")
    p.add_argument("--port", type=tcp_port, default=8765)
    args = p.parse_args(argv)
    try:
        return serve(Path(args.run), args.port)
    except ConfigError as exc:
        print(f"pdtm: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
