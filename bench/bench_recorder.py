"""Benchmark of the recorder node: its CPU share at the rig's rates and the highest rate it records
with zero drops (prints a table; not a test).

    .venv/bin/python bench/bench_recorder.py [--seconds S] [--rates HZ ...] [--publishers N] [--nice N]
                                             [--servo python,compiled] [--json FILE]

Publisher processes (this script with ``--publisher``; the streams shared among N of them) stream
synthetic ``sensor_msgs/JointState``
messages shaped as the rig's on its five servo-rate topics (/daq/measurement, /ac/valve_current,
/building/position, /actuators/force, /building/true_state; two floors), one message per topic per
tick at each rate, on absolute deadlines (a late tick is caught up, never skipped), with the
real-clock QoS (reliable, KEEP_LAST 1000: a reader that falls behind loses samples instead of holding
the writer back, so drops can happen).  The real recorder node (``pdtm_ros.nodes.recorder``, at the
rig's nice 10) records them; at the end the publisher reports its counts on /diagnostics as every rig
node does, so the recorder's own accounting (metadata.yaml: recorded, published, dropped) is what this
prints.  The recorder's CPU share is its CPU time from the first message until it has taken the last
one, divided by the streaming time (1.0 = one whole core).  The first rate, 1024 Hz, is the rig's full
rate (the sim-clock rig runs ~1200 ticks/s and records /clock too).  DDS stays on this machine in a
domain of its own (``pdtm_ros.launch.rig.ros_environment``).  ``--servo python,compiled`` records each rate
with each of the recorder's takes in turn (``PDTM_SERVO``: its rclpy take per message, or its compiled take,
:mod:`pdtm_ros.ros.compiled.recorder_take`), alternating which goes first, and prints the recorder's CPU per
message and the compiled take's against the Python one's at the same rate.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
CONFIG = ROOT / "config" / "two_story_qhyst.yaml"

from benchjson import Figures, add_json_argument  # noqa: E402

# the rig's servo streams and which JointState fields each carries (docs/hardware.md, Topics)
STREAMS = {
    "/daq/measurement": ("position", "effort"),
    "/ac/valve_current": ("effort",),
    "/building/position": ("position",),
    "/actuators/force": ("position", "effort"),
    "/building/true_state": ("position", "velocity", "effort"),
}


def publisher(rate: float, seconds: float, topics: list[str], name: str) -> None:
    """Stream ``topics`` at ``rate`` Hz each for ``seconds`` s; print START, then END + JSON."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rclpy.duration import Duration
    from std_msgs.msg import String

    from pdtm_ros.interfaces import T_DIAGNOSTICS, T_READY

    from pdtm_ros.ros.publishing import JointState, joint_state

    from pdtm_ros.ros.qos import LATCHED_QOS, STEP_QOS, servo_qos

    rclpy.init(args=[])
    node = rclpy.create_node(name)
    qos = servo_qos(False)
    pubs = {t: node.create_publisher(JointState, t, qos) for t in topics}
    diag = node.create_publisher(DiagnosticArray, T_DIAGNOSTICS, STEP_QOS)
    ready = []
    node.create_subscription(String, T_READY, lambda m: ready.append(m.data), LATCHED_QOS)
    deadline = time.monotonic() + 60
    while "recorder" not in ready:
        if time.monotonic() > deadline:
            raise SystemExit("bench publisher: the recorder did not get ready within 60 s")
        rclpy.spin_once(node, timeout_sec=0.05)
    names = ["floor_1", "floor_2"]
    ticks = int(round(rate * seconds))
    h = 1.0 / rate
    print("START", flush=True)
    t0 = time.monotonic()
    for k in range(ticks):
        due = t0 + k * h
        now = time.monotonic()
        if now < due:
            time.sleep(due - now)
        stamp = node.get_clock().now().to_msg()
        v = (1e-6 * k, -1e-6 * k)
        for topic in topics:
            pubs[topic].publish(joint_state(names, stamp, **{f: v for f in STREAMS[topic]}))
    t_end = time.monotonic()
    st = DiagnosticStatus(level=bytes([0]), name=name, message="stopped: done")
    st.values = [KeyValue(key=f"published {t}", value=str(ticks)) for t in topics]
    diag.publish(DiagnosticArray(status=[st]))
    acked = all(p.wait_for_all_acked(Duration(seconds=30)) for p in [*pubs.values(), diag])
    print("END " + json.dumps({"ticks": ticks, "seconds": t_end - t0, "acked": acked}), flush=True)
    node.destroy_node()
    rclpy.shutdown()


def cpu_seconds(pid: int) -> float:
    from pdtm_ros.platform.scheduling import stat_cpu_seconds

    return stat_cpu_seconds(Path(f"/proc/{pid}/stat").read_text())


def settle(pid: int, idle: float = 0.3, limit: float = 30.0) -> float:
    """CPU seconds of ``pid`` once it has gone idle (less than 2 % of a core over ``idle`` s)."""
    end = time.monotonic() + limit
    last = cpu_seconds(pid)
    while time.monotonic() < end:
        time.sleep(idle)
        now = cpu_seconds(pid)
        if now - last < 0.02 * idle:
            return now
        last = now
    return last


def one_rate(rate: float, seconds: float, publishers: int, nice: int, env: dict, tmp: Path, take: str) -> dict:
    """Record the five streams at ``rate`` Hz each with a fresh recorder taking them by ``take`` (PDTM_SERVO);
    the recorder's own counts."""
    from pdtm_ros.interfaces import SERVO_ENV
    from pdtm_ros.io.bag import custom_data
    from pdtm_ros.params.config import load_config

    cfg = load_config(CONFIG).with_overrides(clock_mode="real")
    bag = tmp / f"bag-{int(rate)}-{take}"
    cfg = cfg.replace(recorder={"topics": [*STREAMS, "/diagnostics"], "output": str(bag)})
    params = tmp / f"params-{int(rate)}-{take}.yaml"
    params.write_text(cfg.to_params_yaml())
    rec = subprocess.Popen([sys.executable, "-m", "pdtm_ros.nodes.recorder", "--ros-args", "--params-file",
                            str(params)], env={**env, SERVO_ENV: take}, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
                           preexec_fn=lambda: os.nice(nice))
    topics = list(STREAMS)
    pubs = [subprocess.Popen([sys.executable, __file__, "--publisher", "--rate", str(rate), "--seconds", str(seconds),
                              "--name", f"bench_publisher_{i}", "--topics", *topics[i::publishers]],
                             env=env, stdout=subprocess.PIPE, text=True) for i in range(publishers)]
    try:
        for p in pubs:
            line = p.stdout.readline()
            if line.strip() != "START":
                raise SystemExit(f"a publisher at {rate:g} Hz did not start: {line!r}")
        c0, p0 = cpu_seconds(rec.pid), [cpu_seconds(p.pid) for p in pubs]
        stats = []
        for p in pubs:
            end = p.stdout.readline()
            if not end.startswith("END "):
                raise SystemExit(f"a publisher at {rate:g} Hz failed: {end!r}")
            stats.append(json.loads(end[4:]))
        p1 = [cpu_seconds(p.pid) for p in pubs]
        c1 = settle(rec.pid)
        for p in pubs:
            p.wait(timeout=30)
        rec.send_signal(signal.SIGINT)
        rec.wait(timeout=30)
    finally:
        for p in (*pubs, rec):
            if p.poll() is None:
                p.kill()
    meta = custom_data(bag)
    recorded = json.loads(meta["pdtm.recorded_counts"])
    published = json.loads(meta["pdtm.published_counts"])
    secs = max(st["seconds"] for st in stats)
    sent = stats[0]["ticks"] * len(STREAMS)
    return {"rate": rate, "sent": sent, "reported": sum(published.get(t, 0) for t in STREAMS),
            "recorded": sum(recorded[t] for t in STREAMS), "dropped": sum(json.loads(meta["pdtm.dropped"]).values()),
            "msg_per_s": sent / secs, "recorder_cpu": (c1 - c0) / secs,
            "publisher_cpu": max(b - a for a, b in zip(p0, p1)) / secs, "acked": all(st["acked"] for st in stats),
            "cpu_per_msg_us": 1e6 * (c1 - c0) / max(1, sent)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="streaming time per rate (default 5 s)")
    ap.add_argument("--rates", type=float, nargs="+", default=[1024, 2048, 4096, 8192, 16384],
                    help="servo rates to try, Hz per stream (default 1024 ... 16384)")
    ap.add_argument("--publishers", type=int, default=1, help="publisher processes sharing the streams (1)")
    ap.add_argument("--nice", type=int, default=10, help="the recorder's nice value (the rig's: 10)")
    ap.add_argument("--servo", default="python", metavar="P,P",
                    help="the recorder's takes to measure, each rate with each (python, compiled; default python)")
    ap.add_argument("--publisher", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--rate", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--name", help=argparse.SUPPRESS)
    ap.add_argument("--topics", nargs="+", help=argparse.SUPPRESS)
    add_json_argument(ap)
    args = ap.parse_args()
    if args.publisher:
        publisher(args.rate, args.seconds, args.topics, args.name)
        return
    from pdtm_ros.launch.rig import ros_environment

    env = ros_environment()
    figs = Figures("bench_recorder", args)
    tmp = Path(tempfile.mkdtemp(prefix="pdtm-bench-recorder-"))
    print(f"pdtm_ros recorder benchmark ({time.strftime('%Y-%m-%d %H:%M')}), {len(STREAMS)} servo streams, "
          f"{args.seconds:g} s per rate, {args.publishers} publisher process(es), recorder at nice {args.nice}, "
          f"domain {env['ROS_DOMAIN_ID']}, bags in {tmp}")
    takes = args.servo.split(",")
    print("  rate/stream  take       msg/s sent   recorded/sent   dropped   recorder CPU   µs/msg   publisher CPU (busiest)")
    best = None
    for n, rate in enumerate(args.rates):
        per_take = {}
        for take in (takes if n % 2 == 0 else takes[::-1]):  # (alternating which take goes first)
            r = per_take[take] = one_rate(rate, args.seconds, args.publishers, args.nice, env, tmp, take)
            note = "" if r["acked"] and r["reported"] == r["sent"] else "  (publisher's counts not all delivered)"
            print(f"  {rate:8.0f} Hz  {take:9s} {r['msg_per_s']:10.0f}   {r['recorded']:7d}/{r['sent']:<7d}"
                  f"  {r['dropped']:7d}   {100 * r['recorder_cpu']:9.0f} %   {r['cpu_per_msg_us']:6.2f}"
                  f"   {100 * r['publisher_cpu']:10.0f} %{note}", flush=True)
            label = f"{rate:g} Hz per stream" + ("" if len(takes) == 1 else f", {take} take")
            figs.add(f"{label}: messages/s recorded", r["recorded"] / args.seconds, "msg/s",
                     ("sent", r["sent"] / args.seconds))
            figs.add(f"{label}: dropped", r["dropped"], "messages")
            figs.add(f"{label}: recorder CPU", 100 * r["recorder_cpu"], "% of a core")
            figs.add(f"{label}: recorder CPU per message", r["cpu_per_msg_us"], "µs")
            if r["dropped"] == 0 and r["recorded"] == r["sent"] and take == takes[-1]:
                best = r
        if {"python", "compiled"} <= set(per_take):
            ratio = per_take["compiled"]["cpu_per_msg_us"] / per_take["python"]["cpu_per_msg_us"]
            print(f"  {rate:8.0f} Hz  compiled/python recorder CPU per message: {ratio:.2f}")
            figs.add(f"{rate:g} Hz per stream: compiled/python recorder CPU per message", ratio, "ratio")
    if best is None:
        print("no rate was recorded without drops")
    else:
        print(f"highest rate recorded with zero drops: {best['msg_per_s']:.0f} msg/s "
              f"({best['rate']:g} Hz x {len(STREAMS)} streams), "
              f"recorder CPU {100 * best['recorder_cpu']:.0f} % of a core")
    print("(1024 Hz is the rig's full servo rate; a publisher CPU near 100 % means the publisher, not the "
          "recorder, set the pace: msg/s sent below rate x streams)")
    if best is not None:
        figs.add("highest rate recorded with zero drops", best["msg_per_s"], "msg/s")
    figs.write(args.json)


if __name__ == "__main__":
    main()
