"""Proof and benchmark of pdtm_ros.ros.rcl_direct: a ping-pong between two processes, compiled and in rclpy.

    nice -n 19 .venv/bin/python bench/bench_rcl_direct.py [--round-trips N] [--json FILE]

Prints figures (not a test).  Two processes exchange a ``sensor_msgs/JointState`` of two joints (position,
velocity and effort; the CDR bytes of :class:`pdtm_ros.ros.servo_cdr.JointStateWire`), reliable KEEP_ALL,
one message in flight: 'a' sends, 'b' answers, each side adds 1 to position[0] of what it received and
sends it back, for a fixed number of round trips.  Twice:

* compiled: each end is a numba ``nogil`` thread on rcl (:mod:`pdtm_ros.ros.rcl_direct`: wait, take,
  change the value, publish), on a subscription and a publisher rclpy made for the node; the node is spun
  by rclpy's EventsExecutor meanwhile in the main thread (which never takes the loop's messages);
* rclpy: each end is a raw subscription's callback under the EventsExecutor (``spin_once``), publishing
  the bytes with the project's BytesPublisher.

For each: round trips per second ('a''s wall time), CPU per round trip of each process (all its threads:
the executor's, the compiled loop's, Fast DDS's) and of 'a''s threads by kind (/proc, 10 ms ticks: ``main``
the executor's thread, ``python`` the compiled loop's, ``dds.shm.#`` Fast DDS's shared-memory receiver),
and the ratios.  The value 'a' ends with is printed as a
check of the chain (each hop adds 1: 2 N after N round trips).  ROS_DOMAIN_ID: the first of 150-200
that no participant of this machine holds (or ``--domain``), localhost-only discovery.
"""
from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from benchjson import Figures, add_json_argument  # noqa: E402

NAMES = ["joint_1", "joint_2"]
PING, PONG = "/bench_rcl_direct/ping", "/bench_rcl_direct/pong"


def wire():
    from pdtm_ros.ros.servo_cdr import FIELDS, JointStateWire

    return JointStateWire(NAMES, FIELDS)


def first_message() -> bytes:
    return wire().encode(0, position=(0.0, 0.5), velocity=(0.1, 0.2), effort=(10.0, 20.0))


def peer(kind: str, role: str, round_trips: int) -> None:
    """One end ('a' starts) of the ping-pong, compiled or in rclpy; prints ``END {json}``."""
    import numpy as np
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from pdtm_ros.platform.scheduling import thread_usage, usage_by_kind
    from pdtm_ros.ros.publishing import BytesPublisher

    rclpy.init()
    node = rclpy.create_node(f"bench_rcl_direct_{kind}_{role}")
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    out_topic, in_topic = (PING, PONG) if role == "a" else (PONG, PING)
    executor = EventsExecutor()
    executor.add_node(node)
    pub = node.create_publisher(JointState, out_topic, qos, publisher_class=BytesPublisher)
    offset = wire()._at["position"]  # byte of position[0] in the layout
    data = first_message()
    count, last = [0], [b""]
    if kind == "compiled":
        from pdtm_ros.ros import rcl_direct as rd
        from pdtm_ros.ros.compiled.echo import echo_loop

        rd.check(node=node)
        sub = rd.create_loop_subscription(node, JointState, in_topic, qos)
        ws, msg, info = rd.WaitSet([sub]), rd.SerializedMessage(4096, data=data), rd.MessageInfo()
        stop = np.zeros(1, dtype=np.int64)
        sequence = np.zeros(round_trips, dtype=np.uint64)
        ping_pong = echo_loop()  # (pdtm_ros/ros/compiled/echo.py: +1 on position[0] of each message)
        ping_pong(ws.address, ws.subscriptions, pub.handle.pointer, msg.address, info.address, 0, offset, 1.0,
                  False, stop, sequence)  # (compiled or loaded from the cache now, not in the timed part)
    else:
        f64 = struct.Struct("<d")

        def answer(raw):
            count[0] += 1
            buf = bytearray(raw)
            f64.pack_into(buf, offset, f64.unpack_from(buf, offset)[0] + 1.0)
            if role == "a" and count[0] >= round_trips:
                last[0] = bytes(buf)
                return
            pub.publish(bytes(buf))

        node.create_subscription(JointState, in_topic, answer, qos, raw=True)
    t0 = time.monotonic()
    while (pub.get_subscription_count() < 1 or node.count_publishers(in_topic) < 1) and time.monotonic() - t0 < 30:
        executor.spin_once(timeout_sec=0.01)
    t_end = time.monotonic() + 0.5
    while time.monotonic() < t_end:
        executor.spin_once(timeout_sec=0.05)
    result, end = [], []

    def loop():
        result.append(ping_pong(ws.address, ws.subscriptions, pub.handle.pointer, msg.address, info.address,
                                round_trips, offset, 1.0, role == "a", stop, sequence))
        end.append((time.monotonic(), time.process_time(), thread_usage()))  # (at once, and while this thread lives)

    threads0, t0, c0 = thread_usage(), time.monotonic(), time.process_time()
    if kind == "compiled":
        thread = threading.Thread(target=loop, name="rcl_direct_loop")
        thread.start()
        while thread.is_alive() and time.monotonic() - t0 < 120:
            executor.spin_once(timeout_sec=0.1)  # (the node's other work; the loop's subscription is not in it)
        stop[0] = 1
        thread.join()
        t1, c1, threads1 = end[0]
        wall, cpu, threads = t1 - t0, c1 - c0, usage_by_kind(threads0, threads1)
        count[0] = result[0] if result else 0
        last[0] = msg.tobytes()
    else:
        if role == "a":
            pub.publish(data)
        while count[0] < round_trips and time.monotonic() - t0 < 120:
            executor.spin_once(timeout_sec=0.05)
        wall, cpu, threads = time.monotonic() - t0, time.process_time() - c0, usage_by_kind(threads0, thread_usage())
    n = max(count[0], 1)
    final = wire().decode(last[0]).position[0] if role == "a" and last[0] else None
    print("END " + json.dumps({"round_trips": count[0], "round_trips_per_s": n / wall,
                               "cpu_per_round_trip_us": 1e6 * cpu / n, "final_position_0": final,
                               "cpu_per_round_trip_us_by_thread": {k: 1e6 * u["cpu_s"] / n for k, u in threads.items()
                                                                   if u["cpu_s"] > 0}}), flush=True)
    if role == "b":
        time.sleep(1.0)  # (let 'a' take its last answer)
    if kind == "compiled":
        ws.close()
        rd.destroy_loop_subscription(node, sub)
    executor.shutdown()
    node.destroy_node()
    rclpy.shutdown()


def environment(domain: int | None) -> dict:
    from pdtm_ros.launch.domain import domain_in_use
    from pdtm_ros.platform.dds import localhost_profile_env

    if domain is None:
        domain = next((d for d in range(150, 201) if not domain_in_use(d)), None)
        if domain is None:
            sys.exit("every ROS_DOMAIN_ID from 150 to 200 is in use: pass --domain")
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1")
    env.update(localhost_profile_env(env))
    return env


def run(kind: str, round_trips: int, env: dict) -> dict:
    me = [sys.executable, __file__, "--peer", kind]
    procs = {role: subprocess.Popen([*me, role, "--round-trips", str(round_trips)], env=env,
                                    stdout=subprocess.PIPE, text=True) for role in ("b", "a")}
    try:
        return {role: json.loads(next(ln for ln in p.stdout if ln.startswith("END "))[4:])
                for role, p in procs.items()}
    finally:
        for p in procs.values():
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--round-trips", type=int, default=20000)
    ap.add_argument("--domain", type=int, help="ROS_DOMAIN_ID (default: the first free one of 150-200)")
    ap.add_argument("--peer", nargs=2, metavar=("KIND", "ROLE"), help=argparse.SUPPRESS)
    add_json_argument(ap)
    args = ap.parse_args()
    if args.peer:
        peer(*args.peer, args.round_trips)
        return
    env = environment(args.domain)
    figs = Figures("bench_rcl_direct", args)
    size = len(first_message())
    print(f"bench_rcl_direct ({time.strftime('%Y-%m-%d %H:%M')}): {args.round_trips} round trips of a "
          f"sensor_msgs/JointState ({len(NAMES)} joints, position/velocity/effort, {size} bytes of CDR), reliable "
          f"KEEP_ALL, between two processes (ROS_DOMAIN_ID {env['ROS_DOMAIN_ID']}, localhost)")
    res = {}
    for kind, what in (("compiled", "compiled loop (numba nogil thread on rcl)"),
                       ("rclpy", "rclpy (raw subscriptions, EventsExecutor)")):
        r = res[kind] = run(kind, args.round_trips, env)
        a, b = r["a"], r["b"]
        print(f"  {what:42s}: {a['round_trips_per_s']:7.0f} round trips/s; CPU per round trip: a "
              f"{a['cpu_per_round_trip_us']:.1f} µs, b {b['cpu_per_round_trip_us']:.1f} µs, sum "
              f"{a['cpu_per_round_trip_us'] + b['cpu_per_round_trip_us']:.1f} µs; {a['round_trips']} round trips, "
              f"position[0] at the end {a['final_position_0']} (each hop adds 1: 2 N = {2 * args.round_trips})")
        by = a["cpu_per_round_trip_us_by_thread"]
        print(f"  {'':42s}  a's CPU per round trip by thread: "
              + ", ".join(f"{k} {v:.1f} µs" for k, v in sorted(by.items(), key=lambda kv: -kv[1])))
        figs.add(f"{kind}: round trips/s", a["round_trips_per_s"], "round trips/s",
                 None if kind == "compiled" else ("compiled", res["compiled"]["a"]["round_trips_per_s"]))
        figs.add(f"{kind}: CPU per round trip, both processes",
                 a["cpu_per_round_trip_us"] + b["cpu_per_round_trip_us"], "us")
    c, p = res["compiled"], res["rclpy"]
    cpu_c = c["a"]["cpu_per_round_trip_us"] + c["b"]["cpu_per_round_trip_us"]
    cpu_p = p["a"]["cpu_per_round_trip_us"] + p["b"]["cpu_per_round_trip_us"]
    print(f"  compiled / rclpy: round trips/s x{c['a']['round_trips_per_s'] / p['a']['round_trips_per_s']:.2f}, "
          f"CPU per round trip x{cpu_c / cpu_p:.2f}")
    figs.write(args.json)


if __name__ == "__main__":
    main()
