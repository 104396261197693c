"""`pdtm replay`: republish a bag's messages with their recorded timing (as `ros2 bag play` does).

The CDR bytes go out as they were recorded (serialized publishing), on
publishers with the durability each topic was recorded with; ``--clock``
publishes /clock from the bag's receive times so that nodes started with
``use_sim_time`` follow the recorded test.
"""
from __future__ import annotations

import signal
import time
from pathlib import Path

import yaml

from pdtm_ros.io.bag import bag_metadata, read_messages


def replay(bag: Path, rate: float = 1.0, topics: list[str] | None = None, loop: bool = False,
           clock: bool = False, delay: float = 1.0, progress=None) -> tuple[int, float]:
    """Play the bag once (or until interrupted with ``loop``) after ``delay`` s for discovery;
    returns the number of messages sent and the seconds the playing took."""
    from pdtm_ros.platform.dds import keep_dds_local

    keep_dds_local()
    import rclpy
    from builtin_interfaces.msg import Time
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    from pdtm_ros.ros.publishing import msg_class

    if rate <= 0:
        raise ValueError(f"--rate {rate}: must be > 0")
    meta = bag_metadata(bag)
    recorded = {t["topic_metadata"]["name"]: t["topic_metadata"] for t in meta["topics_with_message_count"]}
    wanted = topics or [t for t in recorded if not (clock and t == "/clock")]
    unknown = [t for t in wanted if t not in recorded]
    if unknown:
        raise ValueError(f"--topics {unknown}: not in the bag (it has {', '.join(sorted(recorded))})")
    rclpy.init(args=[], signal_handler_options=rclpy.SignalHandlerOptions.NO)
    node = rclpy.create_node("pdtm_replay")
    stop: list[int] = []
    old = {s: signal.signal(s, lambda signum, _f: stop.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    pubs = {}
    for name in wanted:
        info = recorded[name]
        qos_list = yaml.safe_load(info.get("offered_qos_profiles") or "[]") or [{}]
        latched = qos_list[0].get("durability") == "transient_local"
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)
        pubs[name] = node.create_publisher(msg_class(info["type"]), name, qos)
    clock_pub = node.create_publisher(Clock, "/clock", 10) if clock else None
    sent = 0
    time.sleep(delay)  # let subscribers discover the publishers (volatile topics keep nothing for late joiners)
    t_start = time.monotonic()
    try:
        while not stop:
            t_bag0 = None
            t_wall0 = time.monotonic()
            for topic, t_ns, raw in read_messages(bag, wanted):
                if stop:
                    break
                if t_bag0 is None:
                    t_bag0 = t_ns
                due = t_wall0 + (t_ns - t_bag0) * 1e-9 / rate
                while (wait := due - time.monotonic()) > 0 and not stop:
                    time.sleep(min(wait, 0.05))
                if clock_pub is not None:
                    clock_pub.publish(Clock(clock=Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)))
                pubs[topic].publish(bytes(raw))
                sent += 1
                if progress:
                    progress(1)
            if not loop:
                break
        played = time.monotonic() - t_start
        for pub in pubs.values():
            pub.wait_for_all_acked(Duration(seconds=2.0))
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        node.destroy_node()
        rclpy.shutdown()
    return sent, played


def replay_command(opts) -> int:
    """`pdtm replay BAG` with its options ``opts``, a progress bar and a summary."""
    from tqdm import tqdm

    from pdtm_ros.io.bag import BagError, find_bag
    from pdtm_ros.params.config import ConfigError

    bag = find_bag(Path(opts.bag)) or Path(opts.bag)
    bar = tqdm(unit="msg", desc=f"replay x{opts.rate:g}", disable=opts.quiet, mininterval=0.5)
    try:
        sent, played = replay(bag, opts.rate, opts.topics, opts.loop, opts.clock, opts.delay, progress=bar.update)
    except (BagError, ValueError) as exc:
        raise ConfigError(str(exc)) from None
    finally:
        bar.close()
    print(f"pdtm replay: {sent} messages republished from {bag} in {played:.3f} s")
    return 0
