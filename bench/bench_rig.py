"""Benchmark of the distributed rig: prints figures and ratios against baselines measured in the same run
(not a test).

    .venv/bin/python bench/bench_rig.py [--duration S] [--real-duration S] [--more] [--real-compose M,M] [--json FILE]
                                        [--rates R,R] [--rt SPEC] [--skip-sim] [--skip-real]
                                        [--sim-compose M,M] [--repeat N]

1. the machine's own timing noise: bare deadline loops at 1024 and 2048 Hz in one process (late-tick
   fraction, lag p99), and the load average (the machine is shared);
2. sim clock, realistic AC: servo ticks per second in the test phase with the plant composed (the default,
   target >= 4096) and with its compiled loop (``--servo compiled``, target >= 6000) against ``--compose
   none`` (and ``all``, and the composed plant with Fast DDS's intra-process delivery instead of the direct
   hand-off), rig/reference wall time, CPU share per process (``--sim-compose plant,plant/compiled`` picks
   the modes; ``--repeat N`` runs them N times, each time in the other order, and prints each mode's median),
   and where it goes: each process's CPU per servo tick of the test phase by thread (the main thread: the
   executor, the nodes' Python, their DDS writes; Fast DDS's receiver and event threads) and its context
   switches per tick (result.json ``test_phase_threads``);
3. real clock, composed plant, recorder on, at 1024 and 2048 Hz: late ticks of the AC and of the plant
   against the bare loop's at the same rate (target: within 0.5 percentage points), the AC's closure
   latency (DAQ sample -> current out) p50/p99 against one servo period (target p99 < 1 period), the
   plant's lab time / wall time (target >= 0.999) and lag; ``--more`` adds ``--compose none`` and
   ``--plant bridge`` at both rates; ``--real-compose plant,all`` picks the compose modes of these runs;
   ``--rt fifo:50`` runs them (and the bare loops of part 1, in the bench's own thread) under that
   ``PDTM_RT`` (:mod:`pdtm_ros.platform.scheduling`; what the OS refuses is logged by the nodes and skipped); each
   run with its CPU per servo tick by process and thread, as in part 2.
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
import yaml
from benchjson import Figures, add_json_argument

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "two_story_qhyst.yaml"


def bare_loop(seconds: float = 10.0, rate: float = 1024.0, rt: str = "") -> dict:
    """A deadline loop doing nothing at ``rate`` Hz for ``seconds`` s, under the ``PDTM_RT`` settings ``rt``
    (this thread's scheduling is put back afterwards)."""
    if rt:
        from pdtm_ros.platform.scheduling import apply_realtime, realtime_options
        policy, param, cpus = os.sched_getscheduler(0), os.sched_getparam(0), os.sched_getaffinity(0)
        applied = apply_realtime(realtime_options(rt), print)
        try:
            return {**bare_loop(seconds, rate), "applied": applied}
        finally:
            os.sched_setscheduler(0, policy, param)
            os.sched_setaffinity(0, cpus)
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


def pdtm(*args, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pdtm_ros.cli", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, env={**os.environ, **(env or {})})


def config_at(rate: float, tmp: Path) -> Path:
    doc = yaml.safe_load(CONFIG.read_text())
    doc["/**"]["ros__parameters"]["servo_rate_hz"] = rate
    path = tmp / f"config-{int(rate)}.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def load() -> str:
    return "load average " + " ".join(f"{x:.1f}" for x in os.getloadavg())


def rig(cfg: Path, out: Path, clock: str, duration: float, plant: str = "ros", compose: str = "plant",
        delivery: str = "handoff", rt: str = "", timeout: float = 900.0, servo: str = "python") -> dict:
    """result.json of a `pdtm rig`; a real-clock rig that trips (its PDTC holds for an operator) is aborted at
    ``timeout`` s and its result returned with the reason (``status`` != completed), a sim rig must complete."""
    env = {"PDTM_CONTAINER_DELIVERY": delivery, **({"PDTM_RT": rt} if rt else {})}
    proc = pdtm("rig", cfg, "--clock", clock, "--duration", duration, "--out", out, "--quiet", "--plant", plant,
                "--compose", compose, "--servo", servo, "--timeout", timeout, env=env)
    result = out / "result.json"
    if proc.returncode and (clock == "sim" or not result.is_file()):
        raise SystemExit(f"rig failed:\n{proc.stdout}\n{proc.stderr}")
    return json.loads(result.read_text())


def plant_late_fraction(result: dict, plant: str) -> float:
    """Late ticks of the plant: the building node's loop, or the lab device's (reported by the bridge)."""
    if plant == "ros":
        return float(result["node_reports"]["building"]["late fraction"])
    rep = result["node_reports"]["hardware_bridge"]
    return int(rep["device late ticks"]) / max(int(rep["device servo ticks"]), 1)


def cpu_line(result: dict) -> str:
    return ", ".join(f"{n} {100 * c:.0f}%" for n, c in sorted(result.get("cpu_share", {}).items()))


def tick_cost_lines(result: dict) -> list[str]:
    """Where each process's CPU goes per servo tick of the test phase (result.json ``test_phase_threads``):
    µs of CPU per tick by thread kind (main: the executor, the nodes' Python and their synchronous DDS writes;
    dds.*: Fast DDS's receiver and event threads), and context switches per tick (voluntary / involuntary) of
    its whole process."""
    lines = []
    for name, entry in sorted(result.get("test_phase_threads", {}).items()):
        ticks = entry.get("servo_ticks")
        if not ticks:
            continue
        threads = entry["threads"]
        kinds = sorted(threads, key=lambda k: -threads[k]["cpu_s"])
        cost = ", ".join(f"{k} {1e6 * threads[k]['cpu_s'] / ticks:.0f}" for k in kinds if threads[k]["cpu_s"] > 0)
        total = sum(t["cpu_s"] for t in threads.values())
        vol = sum(t["voluntary_switches"] for t in threads.values()) / ticks
        invol = sum(t["involuntary_switches"] for t in threads.values()) / ticks
        lines.append(f"{name}: {1e6 * total / ticks:.0f} µs CPU/tick ({cost}); switches/tick {vol:.1f} voluntary, "
                     f"{invol:.1f} involuntary")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3.0, help="s of El Centro for the sim rigs (default 3)")
    ap.add_argument("--real-duration", type=float, default=2.0, help="s of El Centro for the real-clock rigs")
    ap.add_argument("--more", action="store_true", help="real clock also with --compose none and --plant bridge")
    ap.add_argument("--real-compose", default="plant", metavar="M,M",
                    help="compose modes of the real-clock runs (default plant)")
    ap.add_argument("--rates", default="1024,2048", metavar="R,R", help="servo rates of the real-clock runs")
    ap.add_argument("--rt", default="", metavar="SPEC", help="PDTM_RT of the real-clock runs and bare loops")
    ap.add_argument("--skip-sim", action="store_true", help="leave out part 2 (sim clock)")
    ap.add_argument("--skip-real", action="store_true", help="leave out part 3 (real clock)")
    ap.add_argument("--sim-compose", default="plant,plant/compiled,none,all,plant/dds", metavar="M,M",
                    help="the sim rigs of part 2 (plant/compiled: --servo compiled; plant/dds: Fast DDS delivery)")
    ap.add_argument("--repeat", type=int, default=1, help="part 2's rigs N times, alternating their order")
    add_json_argument(ap)
    args = ap.parse_args()
    figs = Figures("bench_rig", args)
    tmp = Path(tempfile.mkdtemp(prefix="pdtm-bench-"))
    print(f"pdtm_ros rig benchmark ({time.strftime('%Y-%m-%d %H:%M')}), outputs in {tmp}; {load()}")

    base = {rate: bare_loop(5.0, rate, args.rt) for rate in sorted({1024.0, *map(float, args.rates.split(","))})}
    print(f"\n1. machine noise: bare deadline loop, 5 s each{f' under PDTM_RT={args.rt}' if args.rt else ''}")
    for rate, b in base.items():
        print(f"   {rate:5.0f} Hz: late {100 * b['late_fraction']:.2f} %, lag p99 {b['p99_ms']:.2f} ms, "
              f"max {b['max_ms']:.1f} ms{'; applied: ' + ', '.join(b['applied']) if 'applied' in b else ''}")
        figs.add(f"bare {rate:g} Hz deadline loop: late", 100 * b["late_fraction"], "%")
        figs.add(f"bare {rate:g} Hz deadline loop: lag p99", b["p99_ms"], "ms")
    print(f"   {load()}")
    if not args.skip_sim:
        sim_part(args, tmp, figs)
    if not args.skip_real:
        real_part(args, tmp, base, figs)
    figs.write(args.json)


def sim_part(args, tmp: Path, figs: Figures) -> None:

    ref = tmp / "reference"
    proc = pdtm("simulate", CONFIG, "--duration", args.duration, "--out", ref, "--quiet")
    if proc.returncode:
        raise SystemExit(proc.stderr)
    ref_result = json.loads((ref / "result.json").read_text())
    print(f"\n2. sim clock, realistic AC, recorder on, {args.duration:g} s of El Centro; reference run "
          f"{ref_result['wall_time_s']:.2f} s")
    rate_of = {}
    modes = args.sim_compose.split(",")
    for n in range(args.repeat):
        for compose in (modes if n % 2 == 0 else modes[::-1]):
            # plant/compiled: the composed plant's and the AC's compiled loops (--servo compiled); plant/dds: the
            # composed plant with Fast DDS's intra-process delivery instead of the hand-off
            mode, _, variant = compose.partition("/")
            servo = "compiled" if variant == "compiled" else "python"
            delivery = "dds" if variant == "dds" else "handoff"
            sim = rig(CONFIG, tmp / f"sim-{mode}-{variant or 'python'}-{n}", "sim", args.duration, compose=mode,
                      delivery=delivery, servo=servo)
            test_wall = float(sim["node_reports"]["pdtc"]["wall time s"])
            ticks = sim["servo_ticks"]
            rate_of.setdefault(compose, []).append(ticks / test_wall)
            print(f"   --compose {compose:9s}: {ticks / test_wall:5.0f} servo ticks/s in the test phase ({test_wall:.1f} s; "
                  f"{ticks / sim['wall_time_s']:.0f} with start-up and shut-down), rig/reference "
                  f"{test_wall / ref_result['wall_time_s']:.0f}x, drops {sim['dropped_messages']}, {load()}")
            print(f"      CPU share: {cpu_line(sim)}")
            figs.add(f"sim rig, --compose {compose}: servo ticks/s (test phase)", ticks / test_wall, "ticks/s",
                     ("reference run", ticks / ref_result["wall_time_s"]))
            for line in tick_cost_lines(sim):
                print(f"      {line}")
    rate_of = {compose: float(np.median(rates)) for compose, rates in rate_of.items()}
    if args.repeat > 1:
        print("   medians: " + ", ".join(f"{compose} {rate:.0f}" for compose, rate in rate_of.items()))
    if {"plant", "plant/compiled"} <= set(rate_of):
        print(f"   composed plant, compiled loops / Python path: {rate_of['plant/compiled'] / rate_of['plant']:.2f}x "
              f"(target >= 6000 ticks/s: {'met' if rate_of['plant/compiled'] >= 6000 else 'NOT met'})")
    if {"plant", "none", "plant/dds"} <= set(rate_of):
        print(f"   composed plant / one process per node: {rate_of['plant'] / rate_of['none']:.2f}x; hand-off / "
              f"Fast DDS intra-process: {rate_of['plant'] / rate_of['plant/dds']:.2f}x; "
              f"target 4096 ticks/s with the plant composed: {'met' if rate_of['plant'] >= 4096 else 'NOT met'}")


def real_part(args, tmp: Path, base: dict, figs: Figures) -> None:
    print(f"\n3. real clock, realistic AC, recorder on, {args.real_duration:g} s of El Centro"
          f"{f', PDTM_RT={args.rt}' if args.rt else ''}")
    print("   plant/compose   rate   AC late  plant late  (bare)  closure p50/p99 (period)   lab/wall  lag      load")
    rates = [float(r) for r in args.rates.split(",")]
    runs = [("ros", compose, rate) for compose in args.real_compose.split(",") for rate in rates]
    if args.more:
        runs += [(plant, compose, rate) for plant, compose in (("ros", "none"), ("bridge", "plant")) for rate in rates]
    for plant, compose, rate in runs:
        res = rig(config_at(rate, tmp), tmp / f"real-{plant}-{compose}-{int(rate)}", "real", args.real_duration,
                  plant, compose, rt=args.rt, timeout=60.0 + 40.0 * args.real_duration)
        ac = res["node_reports"]["actuator_controller"]
        if res["status"] != "completed":
            print(f"   {plant + '/' + compose:14s} {rate:5.0f}  {res['status'].upper()}: {res.get('reason')}; "
                  f"{ac.get('trip detail', '')}")
        plant_late = plant_late_fraction(res, plant)
        bare = base[rate]["late_fraction"]
        b = res["node_reports"].get("building", {})
        ratio = f"{float(b['lab/wall ratio']):.4f}" if "lab/wall ratio" in b else "  -   "
        lag = f"{1e3 * float(b['lab time lag s']):.1f} ms" if "lab time lag s" in b else "-"
        print(f"   {plant + '/' + compose:14s} {rate:5.0f}  {100 * float(ac['late fraction']):6.2f} %  "
              f"{100 * plant_late:6.2f} %  ({100 * bare:.2f} %)  {1e3 * float(ac['closure latency p50 s']):.2f}/"
              f"{1e3 * float(ac['closure latency p99 s']):.2f} ms ({1e3 / rate:.3f})   {ratio}  {lag}  {load()}")
        what = f"real clock, {plant}/{compose}, {rate:g} Hz"
        figs.add(f"{what}: AC late ticks", 100 * float(ac["late fraction"]), "%", ("bare loop", 100 * bare))
        figs.add(f"{what}: plant late ticks", 100 * plant_late, "%", ("bare loop", 100 * bare))
        figs.add(f"{what}: AC closure latency p99", 1e3 * float(ac["closure latency p99 s"]), "ms",
                 ("one servo period", 1e3 / rate))
        print(f"      AC period p50/mean/p99 {1e3 * float(ac['loop period p50 s']):.3f}/"
              f"{1e3 * float(ac['loop period mean s']):.3f}/"
              f"{1e3 * float(ac['loop period p99 s']):.2f} ms; CPU share: {cpu_line(res)}")
        for line in tick_cost_lines(res):
            print(f"      {line}")
        act = res["node_reports"].get("hydraulic_actuators", {})
        if "waits for a fresher current" in act:
            print(f"      the valves waited for a fresher current (hydraulic_actuators.current_lag_max) at "
                  f"{act['waits for a fresher current']} of {act['ticks']} ticks, p99 "
                  f"{1e3 * float(act['wait for a current p99 s']):.2f} ms, max {1e3 * float(act['wait for a current max s']):.1f} ms; "
                  f"peak displacement {', '.join(f'{1e3 * v:.2f}' for v in res.get('peak_displacement', []))} mm")
        late_ok = float(ac["late fraction"]) - bare <= 0.005 and plant_late - bare <= 0.005
        closure_ok = float(ac["closure latency p99 s"]) < 1.0 / rate
        print(f"      targets: late within 0.5 pp of the bare loop {'met' if late_ok else 'NOT met'}; "
              f"closure p99 < one period {'met' if closure_ok else 'NOT met'}")


if __name__ == "__main__":
    main()
