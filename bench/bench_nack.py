"""Benchmark of the rig's NACK suppression (prints a table; not a test).

    .venv/bin/python bench/bench_nack.py [--samples N] [--pairs K] [--json FILE]

Fast DDS restarts a reliable reader's NACK-suppression timer on every sample sent to it; with its default
duration (0) that wakes the writer's participant event thread (dds.ev.*) about once per sample per reader.
The rig's profile (pdtm_ros/fastdds_localhost.xml) sets 10 ms on its writers.  A reliable writer in one
process sends N samples paced 0.5 ms apart (a servo rate) to a reader in another; the writer counts its
event thread's voluntary context switches over them, per sample.  The same pair runs on the rig's profile
and on that profile without the setting (Fast DDS's default: the baseline), alternately K times in one run,
each in a DDS domain of its own on this machine; the table gives each run and the medians' ratio.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchjson import Figures, add_json_argument  # noqa: E402
from pdtm_ros.launch.rig import free_domain, release_domain, ros_environment  # noqa: E402
from pdtm_ros.platform.dds import FASTDDS_NS, LOCALHOST_PROFILE, PROFILE_VARS  # noqa: E402

READER = textwrap.dedent("""
    import time, rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String
    rclpy.init()
    node = rclpy.create_node("nack_reader")
    got = []
    node.create_subscription(String, "/nack_bench", lambda m: got.append(m.data),
                             QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE))
    ex = EventsExecutor(); ex.add_node(node)
    print("ready", flush=True)
    end = time.monotonic() + 120
    while time.monotonic() < end and len(got) < {n}:
        ex.spin_once(timeout_sec=0.05)
    print("got", len(got), flush=True)
""")

WRITER = textwrap.dedent("""
    import time, rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String
    from pdtm_ros.platform.scheduling import thread_switches

    def event_thread_switches():
        return sum(n for kind, n in thread_switches().items() if kind.startswith("dds.ev"))

    rclpy.init()
    node = rclpy.create_node("nack_writer")
    pub = node.create_publisher(String, "/nack_bench",
                                QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE))
    ex = EventsExecutor(); ex.add_node(node)
    end = time.monotonic() + 30
    while pub.get_subscription_count() < 1 and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    time.sleep(0.5)
    before = event_thread_switches()
    for i in range({n}):
        pub.publish(String(data=str(i)))
        time.sleep(0.0005)
    print("per sample", (event_thread_switches() - before) / {n}, flush=True)
""")


def default_profile(path: Path) -> Path:
    """The rig's profile without nackSupressionDuration (Fast DDS's default), written to ``path``."""
    root = ET.fromstring(LOCALHOST_PROFILE.read_text())
    for times in root.iter(f"{{{FASTDDS_NS}}}times"):
        for el in times.findall(f"{{{FASTDDS_NS}}}nackSupressionDuration"):
            times.remove(el)
    ET.register_namespace("", FASTDDS_NS)  # (Fast DDS reads no prefixed tags)
    path.write_text(ET.tostring(root, encoding="unicode"))
    return path


def wakeups_per_sample(profile: Path, n: int) -> float:
    domain = free_domain()
    try:
        env = ros_environment({**os.environ, "ROS_DOMAIN_ID": str(domain)})
        env.update({v: str(profile) for v in PROFILE_VARS})
        reader = subprocess.Popen([sys.executable, "-c", READER.format(n=n)], env=env, cwd=ROOT,
                                  stdout=subprocess.PIPE, text=True)
        try:
            if reader.stdout.readline().strip() != "ready":
                raise SystemExit("bench_nack: the reader did not start")
            writer = subprocess.run([sys.executable, "-c", WRITER.format(n=n)], env=env, cwd=ROOT,
                                    capture_output=True, text=True, timeout=300)
            got, _ = reader.communicate(timeout=120)
        finally:
            reader.kill()
        if writer.returncode != 0 or f"got {n}" not in got:
            raise SystemExit(f"bench_nack: a run failed: {writer.stderr[-2000:]} {got}")
        return float(writer.stdout.split("per sample")[1])
    finally:
        release_domain(domain)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=1000, help="samples per run (default 1000)")
    ap.add_argument("--pairs", type=int, default=3, help="alternating pairs of runs (default 3)")
    add_json_argument(ap)
    args = ap.parse_args()
    figs = Figures("bench_nack", args)
    with tempfile.TemporaryDirectory() as tmp:
        default = default_profile(Path(tmp) / "fast_dds_default_nack_suppression.xml")
        runs = {"rig profile (10 ms)": [], "Fast DDS default (0)": []}
        for _ in range(args.pairs):
            runs["rig profile (10 ms)"].append(wakeups_per_sample(LOCALHOST_PROFILE, args.samples))
            runs["Fast DDS default (0)"].append(wakeups_per_sample(default, args.samples))
    print(f"writer event-thread wake-ups per sample, {args.samples} samples 0.5 ms apart, {args.pairs} pairs")
    for name, got in runs.items():
        print(f"  {name:<22} median {statistics.median(got):6.3f}   runs {' '.join(f'{v:.3f}' for v in got)}")
    ours, theirs = (statistics.median(v) for v in runs.values())
    print(f"  default / rig profile: {theirs / ours:.1f}x" if ours > 0 else "  rig profile: no wake-ups")
    figs.add("writer event-thread wake-ups per sample, rig profile (10 ms)", ours, "wake-ups/sample",
             ("Fast DDS default (0)", theirs))
    figs.write(args.json)


if __name__ == "__main__":
    main()
