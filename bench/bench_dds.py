"""Benchmark of the DDS floor under the rig: prints figures (not a test).

    .venv/bin/python bench/bench_dds.py [--round-trips N] [--json FILE]

A sim-clock rig's lockstep makes one round trip between two processes per servo tick (building ->
hydraulic_actuators -> building), so the rate of round trips between two rclpy processes bounds its
ticks per second before any work is done.  Measured as the rig's servo messages travel: a JointState of two floors as CDR bytes,
reliable KEEP_ALL over Fast DDS shared memory, raw subscriptions under rclpy's EventsExecutor, each
process answering what it receives at once; then again with a third process reading both topics (the
recorder's place: its readers cost the writers) taking its messages as an executor callback each and as
a batch every 10 ms (ros/publishing.PolledReader).  CPU per round trip and context switches per round trip
of each thread kind (main = the executor thread; dds.shm = Fast DDS's shared-memory receiver; dds.ev =
its event thread) of the first process.

Last, the composed plant's sim lockstep with no work in its nodes: the DDS floor under the rig's 4 096 ticks/s
target.  The plant's stand-in writes a tick's five servo samples (four of them only the recorder reads), the
AC's answers each DAQ sample with a current, two round trips in flight as in the lockstep (the current of
sample k-1 drives tick k), and the recorder's stand-in takes all six streams in batches: ticks per second and
each process's CPU per tick, whose sum over the CPUs bounds the rig whatever its nodes' Python costs.  Then the
same lockstep with the plant's and the AC's stand-ins written in C on rcl (bench/dds_floor_peer.c, compiled here
against the ROS wheels' headers and libraries; skipped without a C compiler): the floor under a compiled per-tick
path, without rclpy's executor and publisher in it.

``--joins N``: then the time a participant that joins a running one takes to see its subscription in the
graph (what a node of a starting rig, `pdtm status` or `pdtm estop` waits for), N joins each, with the rig's
profile (pdtm_ros/fastdds_localhost.xml) and with the same profile but Fast DDS's default announcement period
(leaseAnnouncement 3 s).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchjson import Figures, add_json_argument  # noqa: E402


def sample_bytes() -> bytes:
    """The sample every peer sends: a rig servo message (a JointState of two floors as CDR bytes)."""
    from pdtm_ros.ros.servo_cdr import JointStateWire

    return JointStateWire(["floor_1", "floor_2"], ("position", "effort")).encode(0, position=(0.0, 0.0),
                                                                                effort=(0.0, 0.0))


def peer(role: str, round_trips: int, readers_wanted: int = 1, extra: int = 0, in_flight: int = 1) -> None:
    """One side of the ping-pong ('a' starts it and prints the figures) or the third reader ('c' / 'cpoll').
    ``extra``: 'a' also writes that many more samples per round trip on topics only the third reader reads,
    and the third reader reads them; ``in_flight``: 'a' starts that many round trips at once."""
    from pdtm_ros.platform.dds import keep_dds_local

    keep_dds_local()
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from pdtm_ros.ros.publishing import BytesPublisher, PolledReader
    from pdtm_ros.platform.scheduling import thread_switches

    rclpy.init()
    node = rclpy.create_node(f"bench_dds_{role}")
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    executor = EventsExecutor()
    extra_topics = [f"/bench/extra{i}" for i in range(extra)]
    if role in ("c", "cpoll"):
        got = [0]
        topics = ("/bench/ping", "/bench/pong", *extra_topics)
        if role == "c":
            for topic in topics:
                node.create_subscription(JointState, topic, lambda _d: got.__setitem__(0, got[0] + 1), qos, raw=True)
        readers = [PolledReader(node, JointState, t, qos) for t in topics] if role == "cpoll" else []
        executor.add_node(node)
        print("READY", flush=True)
        t0 = c0 = None
        while got[0] < (2 + extra) * round_trips - 1 and (t0 is None or time.monotonic() - t0 < 60):
            if readers:
                time.sleep(0.01)
                got[0] += sum(len(r.take_all()) for r in readers)
            else:
                executor.spin_once(timeout_sec=0.05)
            if t0 is None and got[0]:
                t0, c0 = time.monotonic(), time.process_time()
        print("END " + json.dumps({"cpu_per_message_us": 1e6 * (time.process_time() - c0) / max(got[0], 1)}),
              flush=True)
        return
    out_topic, in_topic = ("/bench/ping", "/bench/pong") if role == "a" else ("/bench/pong", "/bench/ping")
    pub = node.create_publisher(JointState, out_topic, qos, publisher_class=BytesPublisher)  # (a lab node's)
    data = sample_bytes()
    extras = [node.create_publisher(JointState, t, qos, publisher_class=BytesPublisher) for t in extra_topics] \
        if role == "a" else []
    before, after = extras[:len(extras) // 2], extras[len(extras) // 2:]  # (the rig's order: force, position, DAQ, ...)
    count = [0]

    def answer(raw):
        count[0] += 1
        for p in before:
            p.publish(data)
        pub.publish(raw)
        for p in after:
            p.publish(data)

    node.create_subscription(JointState, in_topic, answer, qos, raw=True)
    node.create_timer(0.1, lambda: None)  # as in a rig node (heartbeat)
    executor.add_node(node)
    while pub.get_subscription_count() < readers_wanted or node.count_publishers(in_topic) < 1 or \
            any(p.get_subscription_count() < 1 for p in extras):
        executor.spin_once(timeout_sec=0.01)
    time.sleep(0.5)
    cs0, t0, c0 = thread_switches(), time.monotonic(), time.process_time()
    if role == "a":
        for _ in range(in_flight):
            pub.publish(data)
    while count[0] < round_trips and time.monotonic() - t0 < 120:
        executor.spin_once(timeout_sec=0.05)
    wall, cpu, cs = time.monotonic() - t0, time.process_time() - c0, thread_switches()
    n = max(count[0], 1)
    print("END " + json.dumps({"round_trips_per_s": n / wall, "cpu_per_round_trip_us": 1e6 * cpu / n,
                               "switches_per_round_trip": {k: (cs[k] - cs0[k]) / n for k in cs
                                                           if cs[k] > cs0[k]}}), flush=True)
    if role == "b":
        time.sleep(1.0)  # let 'a' take its last answer


def holder() -> None:
    """A participant with a subscription on /bench/join, spinning until stdin closes (the joins' peer)."""
    import threading

    from pdtm_ros.platform.dds import keep_dds_local

    keep_dds_local()
    import rclpy
    from rclpy.experimental import EventsExecutor
    from std_msgs.msg import String

    rclpy.init()
    node = rclpy.create_node("bench_dds_holder")
    node.create_subscription(String, "/bench/join", lambda _m: None, 10)
    executor = EventsExecutor()
    executor.add_node(node)
    threading.Thread(target=lambda: (sys.stdin.read(), os._exit(0)), daemon=True).start()
    print("READY", flush=True)
    while True:
        executor.spin_once(timeout_sec=0.1)


def joiner() -> None:
    """Join, then print the s from the node's creation until the holder's subscription is in the graph."""
    from pdtm_ros.platform.dds import keep_dds_local

    keep_dds_local()
    import rclpy
    from rclpy.experimental import EventsExecutor

    rclpy.init()
    node = rclpy.create_node("bench_dds_joiner")
    executor = EventsExecutor()
    executor.add_node(node)
    t0 = time.monotonic()
    while not node.get_subscriptions_info_by_topic("/bench/join") and time.monotonic() - t0 < 30:
        executor.spin_once(timeout_sec=0.01)
    print(f"JOINED {time.monotonic() - t0:.4f}", flush=True)


def joins(n: int, profile: Path) -> list[float]:
    """s a joining participant took to see a running one's subscription, ``n`` joins, Fast DDS profile ``profile``."""
    from pdtm_ros.launch.rig import release_domain, ros_environment
    from pdtm_ros.platform.dds import PROFILE_VARS

    env = {**ros_environment(), **{v: str(profile) for v in PROFILE_VARS}}
    me = [sys.executable, __file__, "--peer"]
    hold = subprocess.Popen([*me, "holder"], env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert hold.stdout.readline().startswith("READY")
        time.sleep(1.0)
        out = []
        for _ in range(n):
            res = subprocess.run([*me, "joiner"], env=env, capture_output=True, text=True, timeout=60)
            out.append(float(next(ln for ln in res.stdout.splitlines() if ln.startswith("JOINED")).split()[1]))
        return out
    finally:
        hold.stdin.close()
        hold.wait(timeout=30)
        release_domain(int(env["ROS_DOMAIN_ID"]))


def build_c_peer(out_dir: Path) -> Path | None:
    """Compile bench/dds_floor_peer.c against this environment's rcl (the ROS wheels' headers and libraries);
    None if there is no C compiler (``apt install gcc``)."""
    import shutil
    import sysconfig

    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        return None
    prefix = Path(sys.prefix)
    libdirs = [d for d in os.environ.get("LD_LIBRARY_PATH", "").split(os.pathsep) if d]
    pylib = sysconfig.get_config_var("LIBDIR")
    exe = out_dir / "dds_floor_peer"
    cmd = [cc, "-O2", "-o", str(exe), str(ROOT / "bench" / "dds_floor_peer.c"),
           *(f"-I{d}" for d in sorted((prefix / "include").iterdir()) if d.is_dir()),
           f"-L{prefix / 'lib'}", *(f"-Wl,-rpath-link,{d}" for d in libdirs), f"-L{pylib}", f"-Wl,-rpath,{pylib}",
           # (the wheels' librcl needs libpython: it links the rosidl Python generators' libraries)
           "-Wl,--no-as-needed", f"-lpython{sysconfig.get_python_version()}",
           "-lrcl", "-lrcutils", "-lrmw", "-lsensor_msgs__rosidl_typesupport_c"]
    subprocess.run(cmd, check=True)
    return exe


def run(round_trips: int, third: str | None, extra: int = 0, in_flight: int = 1, c_peer: Path | None = None) -> dict:
    """One ping-pong (module doc); ``c_peer``: the two sides are bench/dds_floor_peer.c, compiled, on rcl."""
    from pdtm_ros.launch.rig import release_domain, ros_environment

    env = ros_environment()  # (localhost DDS, a domain of its own unless ROS_DOMAIN_ID is set)
    me = [sys.executable, __file__, "--peer"]
    procs, readers = [], "2" if third else "1"
    shape = ["--round-trips", str(round_trips), "--extra", str(extra), "--in-flight", str(in_flight)]
    try:
        if third:
            c = subprocess.Popen([*me, third, *shape], env=env, stdout=subprocess.PIPE, text=True)
            procs.append(c)
            assert c.stdout.readline().startswith("READY")
        if c_peer is None:
            side = {role: [*me, role, *shape, "--readers", readers] for role in ("a", "b")}
        else:
            side = {role: [str(c_peer), role, str(round_trips), readers, str(extra), str(in_flight),
                           sample_bytes().hex()]
                    for role in ("a", "b")}
        b = subprocess.Popen(side["b"], env=env, stdout=subprocess.PIPE, text=True)
        procs.append(b)
        a = subprocess.Popen(side["a"], env=env, stdout=subprocess.PIPE, text=True)
        procs.append(a)
        out = json.loads(next(ln for ln in a.stdout if ln.startswith("END "))[4:])
        out["b"] = json.loads(next(ln for ln in b.stdout if ln.startswith("END "))[4:])
        if third:
            out["third_reader"] = json.loads(next(ln for ln in procs[0].stdout if ln.startswith("END "))[4:])
        return out
    finally:
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
        release_domain(int(env["ROS_DOMAIN_ID"]))  # (nothing to give back for a domain the user chose)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--round-trips", type=int, default=20000)
    ap.add_argument("--joins", type=int, default=0, help="also time N joins of a running participant's graph")
    ap.add_argument("--peer", choices=("a", "b", "c", "cpoll", "holder", "joiner"), help=argparse.SUPPRESS)
    ap.add_argument("--readers", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--extra", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--in-flight", type=int, default=1, help=argparse.SUPPRESS)
    add_json_argument(ap)
    args = ap.parse_args()
    figs = Figures("bench_dds", args)
    if args.peer in ("holder", "joiner"):
        (holder if args.peer == "holder" else joiner)()
        return
    if args.peer:
        peer(args.peer, args.round_trips, args.readers or 1, args.extra, args.in_flight)
        return
    print(f"pdtm_ros DDS floor ({time.strftime('%Y-%m-%d %H:%M')}), {args.round_trips} round trips each; a sim "
          "rig makes one per servo tick on its critical path (building -> hydraulic_actuators -> building)")
    base_rt = None
    for third, what in ((None, "two processes"), ("c", "+ a third reader, a callback per message"),
                        ("cpoll", "+ a third reader taking batches every 10 ms")):
        r = run(args.round_trips, third)
        figs.add(f"ping-pong, {what}: round trips/s", r["round_trips_per_s"], "round trips/s",
                 None if third is None else ("two processes", base_rt))
        figs.add(f"ping-pong, {what}: CPU per round trip", r["cpu_per_round_trip_us"], "us")
        base_rt = base_rt if third else r["round_trips_per_s"]
        switches = ", ".join(f"{k} {v:.2f}" for k, v in sorted(r["switches_per_round_trip"].items()) if v >= 0.01)
        line = (f"  {what:45s}: {r['round_trips_per_s']:6.0f} round trips/s, CPU {r['cpu_per_round_trip_us']:.0f} "
                f"µs per round trip; context switches per round trip: {switches}")
        if third:
            line += f"; third reader {r['third_reader']['cpu_per_message_us']:.0f} µs CPU per message"
        print(line)
    # the composed plant's sim lockstep with no work in its nodes: the plant ('a') writes a tick's five samples
    # (force, position, DAQ, true state, /clock: four only the recorder reads), the AC ('b') answers each DAQ
    # sample with a current, two round trips in flight (the current of sample k-1 drives tick k), and the
    # recorder ('cpoll') reads all six streams in batches
    # then the same with the plant's and the AC's stand-ins in C on rcl (no Python, no executor): the floor a
    # compiled per-tick path would stand on
    recorder_only = 4
    with tempfile.TemporaryDirectory() as tmp:
        c_peer = build_c_peer(Path(tmp))
        for in_c, what in ((False, "the composed plant without its nodes (sim)"),
                           (True, "the same, plant and AC in C on rcl")):
            if in_c and c_peer is None:
                print(f"  {what:45s}: not measured (no C compiler: apt install gcc)")
                continue
            r = run(args.round_trips, "cpoll", extra=recorder_only, in_flight=2, c_peer=c_peer if in_c else None)
            rec = r["third_reader"]["cpu_per_message_us"] * (2 + recorder_only)  # (the recorder's messages a tick)
            plant, ac = r["cpu_per_round_trip_us"], r["b"]["cpu_per_round_trip_us"]
            print(f"  {what:45s}: {r['round_trips_per_s']:6.0f} ticks/s; CPU per tick: plant {plant:.0f} µs, AC "
                  f"{ac:.0f} µs, recorder {rec:.0f} µs; sum {plant + ac + rec:.0f} µs on {os.cpu_count()} CPUs "
                  f"(the rig's 4 096 ticks/s target: {1e6 * (os.cpu_count() or 1) / 4096:.0f} µs)")
            figs.add(f"{what}: ticks/s", r["round_trips_per_s"], "ticks/s", ("target", 4096.0))
            figs.add(f"{what}: CPU per tick, plant + AC + recorder", plant + ac + rec, "us")
    if args.joins:
        import re

        from pdtm_ros.platform.dds import LOCALHOST_PROFILE

        print(f"joining a running participant (s until its subscription is in the graph), {args.joins} joins each:")
        with tempfile.TemporaryDirectory() as tmp:
            default = Path(tmp) / "default_announcements.xml"
            default.write_text(re.sub(r"<builtin>.*?</builtin>", "", LOCALHOST_PROFILE.read_text(), flags=re.S))
            for profile, what in ((LOCALHOST_PROFILE, "the rig's profile (announcements every 0.25 s)"),
                                  (default, "Fast DDS's default announcements (every 3 s)")):
                took = sorted(joins(args.joins, profile))
                print(f"  {what:48s}: median {took[len(took) // 2]:.2f} s, max {took[-1]:.2f} s "
                      f"({', '.join(f'{t:.2f}' for t in took)})")
                figs.add(f"join, {what}: median", took[len(took) // 2], "s")
    figs.write(args.json)


if __name__ == "__main__":
    main()
