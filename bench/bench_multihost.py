"""Benchmark of the multi-host rig: prints figures (not a test).  Needs root (ip netns).

    .venv/bin/python bench/bench_multihost.py [--duration S] [--real-duration S] [--repeat N] [--json FILE]

Two network namespaces joined by a veth pair (made here, removed at the end), the PDTC in one, the
lab (AC, actuators, building, recorder) in the other, DDS over UDP unicast between them:

1. sim clock, realistic AC: servo ticks per second through the rig on one host (shared memory),
   across the two namespaces (UDP only, the `pdtm rig --host` default) and across them with shared
   memory inside each (``--host-shm``); the extra time per servo tick; datagrams and bytes over the
   veth per tick; the largest difference of the per-step results from the one-host rig.
2. real clock, realistic AC, the same three rigs: the AC's closure latency (DAQ sample -> valve
   current; the AC and the plant share the lab host either way) and late ticks, and the PDTC's
   turnaround per PsD step: the recorder's arrival time of the command that answers a DAQ sample minus
   that of the sample (lab -> PDTC host -> lab, plus the PDTC's step), p50 / p99.

Each rig runs ``--repeat`` times, the three kinds interleaved (the machine's load drifts); every run
is printed.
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
sys.path.insert(0, str(ROOT))
CONFIG = ROOT / "config" / "two_story_qhyst.yaml"

from benchjson import Figures, add_json_argument  # noqa: E402
from pdtm_ros.io.bag import read_messages, stamp_ns  # noqa: E402
from pdtm_ros.records.history import history_from_bag  # noqa: E402
from pdtm_ros.launch.multihost import create_host_pair, delete_hosts  # noqa: E402

KEYS = ("d", "v", "a", "d_cmd", "x_meas", "f_meas")


def pdtm(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pdtm_ros.cli", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True)


def veth_stats(netns: str) -> dict:
    out = subprocess.run(["ip", "-n", netns, "-s", "-j", "link", "show", "veth0"], capture_output=True,
                         text=True, check=True)
    return json.loads(out.stdout)[0]["stats64"]


def rig(out: Path, clock: str, duration: float, hosts: tuple[str, str] | None = None, shm: bool = False) -> dict:
    """One `pdtm rig` run (on this host, or PDTC / lab on ``hosts``); adds the veth's traffic."""
    args = ["rig", CONFIG, "--clock", clock, "--duration", duration, "--out", out, "--quiet"]
    if hosts:
        args += ["--host", f"pdtc={hosts[0]}", "--host", f"lab={hosts[1]}"] + (["--host-shm"] if shm else [])
        before = veth_stats(hosts[0])
    proc = pdtm(*args)
    if proc.returncode:
        raise SystemExit(f"rig failed:\n{proc.stdout}\n{proc.stderr}")
    result = json.loads((out / "result.json").read_text())
    if hosts:
        after = veth_stats(hosts[0])
        result["veth"] = {d: {k: after[d][k] - before[d][k] for k in ("bytes", "packets")} for d in ("rx", "tx")}
    return result


def tps(result: dict) -> float:
    """Servo ticks per second of the test phase (the PDTC's first DAQ sample to its last step)."""
    return result["servo_ticks"] / float(result["node_reports"]["pdtc"]["wall time s"])


def turnaround(bag: Path) -> np.ndarray:
    """Per PsD step: arrival (recorder clock) of the command minus that of the DAQ sample it answers (s)."""
    daq, cmd = {}, []
    for topic, t, raw in read_messages(bag, ["/daq/measurement", "/pdtc/command"]):
        if topic == "/daq/measurement":
            daq[stamp_ns(raw)] = t
        else:
            cmd.append((stamp_ns(raw), t))
    return np.array([t - daq[s] for s, t in cmd if s in daq]) * 1e-9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=2.0, help="s of El Centro for the sim rigs (default 2)")
    ap.add_argument("--real-duration", type=float, default=1.0, help="s of El Centro for the real-clock rigs")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each rig (default 2)")
    add_json_argument(ap)
    args = ap.parse_args()
    figs = Figures("bench_multihost", args)
    if os.geteuid() != 0:
        raise SystemExit("bench_multihost: needs root (it creates network namespaces with ip netns)")
    tmp = Path(tempfile.mkdtemp(prefix="pdtm-bench-mh-"))
    names = (f"pdtmb{os.getpid() % 100000}a", f"pdtmb{os.getpid() % 100000}b")
    create_host_pair(names)
    print(f"pdtm_ros multi-host benchmark ({time.strftime('%Y-%m-%d %H:%M')}), namespaces {names[0]} "
          f"(pdtc, 10.231.0.1) and {names[1]} (lab, 10.231.0.2), outputs in {tmp}; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    kinds = {"one host (SHM)": {}, "two hosts, UDP only": {"hosts": names},
             "two hosts, SHM in each": {"hosts": names, "shm": True}}
    try:
        runs = [(kind, rig(tmp / f"sim-{i}-{n}", "sim", args.duration, **kw))
                for n in range(args.repeat) for i, (kind, kw) in enumerate(kinds.items())]
        ones = [res for kind, res in runs if kind == "one host (SHM)"]
        base_tps = np.median([tps(res) for res in ones])
        ref = history_from_bag(Path(ones[0]["bag"]), 2, 1024.0)
        print(f"\n1. sim clock, realistic AC, {args.duration:g} s of El Centro ({ones[0]['steps']} steps, "
              f"{ones[0]['servo_ticks']} ticks); extra per tick against the median of the one-host runs")
        print("   rig                       ticks/s   extra per tick   veth datagrams/tick  bytes/tick   max |diff|")
        for kind, res in runs:
            ticks = res["servo_ticks"]
            hist = history_from_bag(Path(res["bag"]), 2, 1024.0)
            diff = max(float(np.abs(getattr(hist, k) - getattr(ref, k)).max()) for k in KEYS)
            if "veth" in res:
                v = res["veth"]
                wire = (f"{(v['rx']['packets'] + v['tx']['packets']) / ticks:8.1f}         "
                        f"{(v['rx']['bytes'] + v['tx']['bytes']) / ticks:7.0f}")
            else:
                wire = f"{'-':>8}         {'-':>7}"
            print(f"   {kind:24s} {tps(res):7.0f}   {1e6 * (1 / tps(res) - 1 / base_tps):+8.0f} us      {wire}"
                  f"     {diff:.1e}")
            figs.add(f"sim clock, {kind}: servo ticks/s", tps(res), "ticks/s", ("one host, median", base_tps))
            figs.add(f"sim clock, {kind}: largest difference from one host", diff, "")

        print(f"\n2. real clock, realistic AC, {args.real_duration:g} s of El Centro")
        print("   rig                       AC late   plant late  closure p50/p99      PDTC turnaround p50/p99")
        for n in range(args.repeat):
            for i, (kind, kw) in enumerate(kinds.items()):
                res = rig(tmp / f"real-{i}-{n}", "real", args.real_duration, **kw)
                ac, plant = res["node_reports"]["actuator_controller"], res["node_reports"]["building"]
                turn = turnaround(Path(res["bag"]))
                print(f"   {kind:24s} {100 * float(ac['late fraction']):6.2f} %   "
                      f"{100 * float(plant['late fraction']):6.2f} %"
                      f"   {1e3 * float(ac['closure latency p50 s']):6.3f}/{1e3 * float(ac['closure latency p99 s']):7.2f} ms"
                      f"   {1e3 * np.percentile(turn, 50):6.2f}/{1e3 * np.percentile(turn, 99):7.2f} ms"
                      f" ({len(turn)} steps)")
                figs.add(f"real clock, {kind}: AC late ticks", 100 * float(ac["late fraction"]), "%")
                figs.add(f"real clock, {kind}: AC closure latency p99", 1e3 * float(ac["closure latency p99 s"]), "ms")
                figs.add(f"real clock, {kind}: PDTC turnaround p50", 1e3 * np.percentile(turn, 50), "ms")
        print("   (one servo period: 0.977 ms; the PDTC's turnaround includes its integrator step)")
    finally:
        delete_hosts(names)
    figs.write(args.json)


if __name__ == "__main__":
    main()
