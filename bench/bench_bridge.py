"""Benchmark of the hardware bridge: prints figures (not a test).

    .venv/bin/python bench/bench_bridge.py [--duration S] [--link-ticks N] [--json FILE]

1. the link alone: a lab_device process and a plain-Python lockstep client (no ROS), N sim-clock ticks over
   TCP and over UDP: ticks/s and round trip per tick (CURRENT k out -> DAQ k+2 in) p50 / p99;
2. the sim-clock rig, realistic AC, all-ROS plant vs --plant bridge over TCP and UDP: servo ticks/s of the
   test phase, whole wall time, the bridge's round trip p50 / p99, CPU share per process, and the largest
   relative difference of the bridge runs' per-step history from the all-ROS run's.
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

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "two_story_qhyst.yaml"
sys.path.insert(0, str(ROOT))

from pdtm_ros.hil import link as L  # noqa: E402
from pdtm_ros.records.history import history_from_bag  # noqa: E402

from bench_rig import pdtm  # noqa: E402  (the same `pdtm` runner as the rig benchmark; bench/ is on sys.path)
from benchjson import Figures, add_json_argument  # noqa: E402


def link_alone(kind: str, ticks: int) -> dict:
    """Lockstep through a device process with zero currents, as the bridge drives it but without ROS."""
    sock = L.listener(kind)
    dev = subprocess.Popen([sys.executable, "-m", "pdtm_ros.hil.device", "--params-file", str(CONFIG), "--link", kind,
                            "--listen-fd", str(sock.fileno())], pass_fds=(sock.fileno(),), cwd=ROOT,
                           stdout=subprocess.DEVNULL)
    port = sock.getsockname()[1]
    sock.close()
    link = L.connect(kind, "127.0.0.1", port, 30.0)

    def ask(data: bytes, tick: int) -> None:
        link.send_bytes(data)
        while True:
            frame = link.recv(1.0)
            if frame is None:
                link.send_bytes(data)  # UDP: lost
            elif frame.type == L.MsgType.DAQ and frame.tick == tick:
                return

    try:
        link.send(L.MsgType.HELLO, values=(1024.0, 0, 0))
        while (f := link.recv(1.0)) is None or f.type != L.MsgType.WELCOME:
            link.send(L.MsgType.HELLO, values=(1024.0, 0, 0))
        n = int(f.values[2])
        ask(L.encode(L.MsgType.START), 0)
        zeros = np.zeros(n)
        rtt = np.empty(ticks)
        t0 = time.perf_counter()
        for k in range(-1, ticks - 1):
            t = time.perf_counter()
            ask(L.encode(L.MsgType.CURRENT, k, -1, zeros), k + 2)
            rtt[k + 1] = time.perf_counter() - t
        wall = time.perf_counter() - t0
        link.send(L.MsgType.STOP)
    finally:
        link.close()
        dev.wait(timeout=10)
    return {"ticks_per_s": ticks / wall, "p50_us": 1e6 * np.percentile(rtt, 50), "p99_us": 1e6 * np.percentile(rtt, 99)}


def rig(out: Path, duration: float, *extra) -> dict:
    proc = pdtm("rig", CONFIG, "--duration", duration, "--out", out, "--quiet", *extra)
    if proc.returncode:
        raise SystemExit(f"rig {' '.join(extra)} failed:\n{proc.stdout}\n{proc.stderr}")
    return json.loads((out / "result.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3.0, help="s of El Centro for the rigs (default 3)")
    ap.add_argument("--link-ticks", type=int, default=20000, help="ticks through the link alone (default 20000)")
    add_json_argument(ap)
    args = ap.parse_args()
    figs = Figures("bench_bridge", args)
    tmp = Path(tempfile.mkdtemp(prefix="pdtm-bench-bridge-"))
    print(f"pdtm_ros hardware-bridge benchmark ({time.strftime('%Y-%m-%d %H:%M')}, load average "
          f"{os.getloadavg()[0]:.1f}), outputs in {tmp}")

    print(f"\n1. the link alone (device process + plain-Python lockstep client, {args.link_ticks} ticks)")
    for kind in L.LINKS:
        r = link_alone(kind, args.link_ticks)
        print(f"   {kind}: {r['ticks_per_s']:7.0f} ticks/s, round trip p50 {r['p50_us']:.0f} us, p99 {r['p99_us']:.0f} us")
        figs.add(f"link alone, {kind}: ticks/s", r["ticks_per_s"], "ticks/s")
        figs.add(f"link alone, {kind}: round trip p50", r["p50_us"], "us")
        figs.add(f"link alone, {kind}: round trip p99", r["p99_us"], "us")

    print(f"\n2. sim-clock rig, realistic AC, {args.duration:g} s of El Centro")
    runs = {"all-ROS": rig(tmp / "ros", args.duration)}
    for kind in L.LINKS:
        runs[f"bridge {kind}"] = rig(tmp / kind, args.duration, "--plant", "bridge", "--link", kind)
    base = history_from_bag(Path(runs["all-ROS"]["bag"]), 2, 1024.0)
    print("   plant        ticks/s (test)  wall s   round trip p50/p99     max rel diff   CPU share")
    base_tps = runs["all-ROS"]["servo_ticks"] / float(runs["all-ROS"]["node_reports"]["pdtc"]["wall time s"])
    for name, res in runs.items():
        test_wall = float(res["node_reports"]["pdtc"]["wall time s"])
        b = res.get("bridge")
        lat = f"{1e6 * b['round_trip_p50_s']:6.0f} / {1e6 * b['round_trip_p99_s']:6.0f} us" if b else " " * 19
        hist = history_from_bag(Path(res["bag"]), 2, 1024.0)
        diff = max(float(np.abs(getattr(hist, k) - getattr(base, k)).max() / np.abs(getattr(base, k)).max())
                   for k in ("d", "v", "a", "x_meas", "f_meas", "x_true", "r_true"))
        cpu = ", ".join(f"{n} {100 * c:.0f}%" for n, c in sorted(res["cpu_share"].items()))
        print(f"   {name:12s} {res['servo_ticks'] / test_wall:9.0f}       {res['wall_time_s']:6.1f}   {lat}   "
              f"{diff:9.1e}      {cpu}")
        figs.add(f"sim rig, {name}: servo ticks/s (test phase)", res["servo_ticks"] / test_wall, "ticks/s",
                 None if name == "all-ROS" else ("all-ROS", base_tps))
        figs.add(f"sim rig, {name}: largest relative difference from all-ROS", diff, "")
        if b:
            figs.add(f"sim rig, {name}: round trip p50", 1e6 * b["round_trip_p50_s"], "us")
            figs.add(f"sim rig, {name}: round trip p99", 1e6 * b["round_trip_p99_s"], "us")
    figs.write(args.json)


if __name__ == "__main__":
    main()
