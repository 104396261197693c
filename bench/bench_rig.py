"""Benchmark of the distributed rig: prints figures and ratios (not a test).

    .venv/bin/python bench/bench_rig.py [--duration S] [--real-duration S]

1. the machine's own timing noise: a bare 1024 Hz deadline loop in one process (late-tick fraction);
2. sim clock, realistic AC: servo ticks per second through the whole rig, rig wall time / reference
   wall time for the same test, CPU share of each node;
3. real clock at 1024 Hz and 2048 Hz: late ticks of the AC and of the plant, the AC's closure latency
   (DAQ sample -> current out) p50/p99 and loop period, CPU share of each node; with the emulated plant
   nodes (building + hydraulic_actuators, a DDS round trip between them every tick) and with
   ``--plant bridge`` (the plant in one ROS-free lab device process behind the hardware link, as a real
   lab's would be).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "two_story_qhyst.yaml"


def bare_loop(seconds: float = 10.0, rate: float = 1024.0) -> dict:
    h = 1.0 / rate
    t0 = time.monotonic()
    lags = []
    k = 0
    while k < int(seconds * rate):
        now = time.monotonic()
        due = t0 + k * h
        if now < due:
            time.sleep(max(0.0, due - now - 2e-4))
            continue
        lags.append(now - due)
        k += 1
    lag = np.array(lags)
    return {"late_fraction": float((lag > h).mean()), "p99_ms": float(np.percentile(lag, 99) * 1e3),
            "max_ms": float(lag.max() * 1e3)}


def pdtm(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pdtm_ros.cli", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True)


def config_at(rate: float, tmp: Path) -> Path:
    doc = yaml.safe_load(CONFIG.read_text())
    doc["/**"]["ros__parameters"]["servo_rate_hz"] = rate
    path = tmp / f"config-{int(rate)}.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def rig(cfg: Path, out: Path, clock: str, duration: float, plant: str = "ros") -> dict:
    proc = pdtm("rig", cfg, "--clock", clock, "--duration", duration, "--out", out, "--quiet", "--plant", plant)
    if proc.returncode:
        raise SystemExit(f"rig failed:\n{proc.stdout}\n{proc.stderr}")
    return json.loads((out / "result.json").read_text())


def plant_late_fraction(result: dict, plant: str) -> float:
    """Late ticks of the plant: the building node's loop, or the lab device's (reported by the bridge)."""
    if plant == "ros":
        return float(result["node_reports"]["building"]["late fraction"])
    rep = result["node_reports"]["hardware_bridge"]
    return int(rep["device late ticks"]) / max(int(rep["device servo ticks"]), 1)


def cpu_line(result: dict) -> str:
    return ", ".join(f"{n} {100 * c:.0f}%" for n, c in sorted(result["cpu_share"].items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3.0, help="s of El Centro for the sim rig (default 3)")
    ap.add_argument("--real-duration", type=float, default=2.0, help="s of El Centro for the real-clock rigs")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="pdtm-bench-"))
    print(f"pdtm_ros rig benchmark ({time.strftime('%Y-%m-%d %H:%M')}), outputs in {tmp}")

    base = bare_loop()
    print(f"\n1. machine noise: bare 1024 Hz deadline loop, 10 s: late {100 * base['late_fraction']:.2f} %, "
          f"lag p99 {base['p99_ms']:.2f} ms, max {base['max_ms']:.1f} ms")

    ref = tmp / "reference"
    proc = pdtm("simulate", CONFIG, "--duration", args.duration, "--out", ref, "--quiet")
    if proc.returncode:
        raise SystemExit(proc.stderr)
    ref_result = json.loads((ref / "result.json").read_text())
    sim = rig(CONFIG, tmp / "sim", "sim", args.duration)
    test_wall = float(sim["node_reports"]["pdtc"]["wall time s"])
    ticks = sim["servo_ticks"]
    print(f"\n2. sim clock, realistic AC, {args.duration:g} s of El Centro ({sim['steps']} steps, {ticks} ticks)")
    print(f"   servo ticks/s through the rig: {ticks / test_wall:.0f} (test phase {test_wall:.1f} s; "
          f"{ticks / sim['wall_time_s']:.0f} including start-up and shut-down, {sim['wall_time_s']:.1f} s)")
    print(f"   target 2048 ticks/s: {'met' if ticks / test_wall >= 2048 else 'NOT met'}")
    print(f"   reference run of the same test: {ref_result['wall_time_s']:.2f} s -> rig/reference wall time "
          f"{test_wall / ref_result['wall_time_s']:.0f}x (test phase), "
          f"{sim['wall_time_s'] / ref_result['wall_time_s']:.0f}x (whole run)")
    print(f"   dropped messages: {sim['dropped_messages']}; CPU share: {cpu_line(sim)}")

    print(f"\n3. real clock, realistic AC, {args.real_duration:g} s of El Centro")
    print("   plant   rate    AC late   plant late  closure p50  closure p99  AC period mean/p99   CPU share")
    for plant, rate in (("ros", 1024.0), ("ros", 2048.0), ("bridge", 1024.0), ("bridge", 2048.0)):
        res = rig(config_at(rate, tmp), tmp / f"real-{plant}-{int(rate)}", "real", args.real_duration, plant)
        ac = res["node_reports"]["actuator_controller"]
        plant_late = plant_late_fraction(res, plant)
        print(f"   {plant:6s} {rate:5.0f}  {100 * float(ac['late fraction']):6.2f} %   {100 * plant_late:6.2f} %"
              f"   {1e3 * float(ac['closure latency p50 s']):7.3f} ms  {1e3 * float(ac['closure latency p99 s']):7.2f} ms"
              f"   {1e3 * float(ac['loop period mean s']):.3f}/{1e3 * float(ac['loop period p99 s']):.2f} ms"
              f"   {cpu_line(res)}")
    print(f"   (one servo period: 0.977 ms at 1024 Hz, 0.488 ms at 2048 Hz; machine noise above: "
          f"{100 * base['late_fraction']:.2f} % late for a bare loop)")


if __name__ == "__main__":
    main()
