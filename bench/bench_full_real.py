"""The whole shipped test in real clock (not a test: 312 s of lab time at 1024 Hz, 5+ min), against the
sim-clock rig of the same test, with the machine's noise measured in the same run.

    .venv/bin/python bench/bench_full_real.py [--compose plant|none|all] [--sim RUN] [--out DIR] [--json FILE]

Prints: a bare 1024 Hz deadline loop's late fraction and the load average (before and after); the
real-clock rig's status, drops, test phase, AC and plant late ticks, tick lateness and closure latency
(p50 / p99), the plant's lab time / wall time and lag; the RSS of every node process when the test starts
(tick 0) and when it ends; the Figure 2 numbers (`pdtm analyze --against-reference`: RMS and peak error per
floor against the ideal-AC test) and the peak floor displacements, next to the sim-clock rig's
(``--sim RUN`` reuses a finished sim-clock rig of the default test instead of running one, ~4 min).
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_rig import CONFIG, ROOT, bare_loop, load, pdtm  # noqa: E402
from benchjson import Figures, add_json_argument  # noqa: E402


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def rig_processes(out: Path) -> dict[int, str]:
    """pid -> process name ('recorder', 'plant', ...) of the rig writing to ``out``."""
    found = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        text = [c.decode(errors="replace") for c in cmd]
        if str(out) not in " ".join(text) or "pdtm_ros.nodes." not in " ".join(text) and "hil.device" not in " ".join(text):
            continue
        module = next((t for t in text if t.startswith("pdtm_ros.")), "?")
        name = module.rsplit(".", 1)[-1]
        if name == "lab_container":
            name = "container " + text[text.index("--nodes") + 1]
        found[int(d.name)] = name
    return found


def run_real(cfg: Path, out: Path, compose: str) -> tuple[dict, dict]:
    """The real-clock rig, sampling its processes' RSS: {name: (kB at tick 0, kB at the end)}."""
    proc = subprocess.Popen([sys.executable, "-m", "pdtm_ros.cli", "rig", str(cfg), "--clock", "real", "--compose",
                             compose, "--out", str(out), "--quiet"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    start: dict[str, int] = {}
    end: dict[str, int] = {}
    building_log = out / "logs" / "building.log"
    while proc.poll() is None:
        started = building_log.exists() and "tick 0" in building_log.read_text(errors="replace")
        for pid, name in rig_processes(out).items():
            kb = rss_kb(pid)
            if kb is None:
                continue
            if started and name not in start:
                start[name] = kb
            if started:
                end[name] = kb
        time.sleep(2.0)
    stdout, stderr = proc.communicate()
    if proc.returncode:
        print(f"real-clock rig failed ({proc.returncode}):\n{stdout}\n{stderr}")
    return json.loads((out / "result.json").read_text()), {n: (start.get(n), end.get(n)) for n in end}


def figure2(run: Path, out: Path) -> dict:
    proc = pdtm("analyze", run, "--against-reference", "--out", out)
    if proc.returncode:
        raise SystemExit(f"pdtm analyze {run} failed:\n{proc.stderr}")
    return json.loads((out / "metrics.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--compose", default="plant", choices=["plant", "none", "all"])
    ap.add_argument("--sim", type=Path, help="a finished sim-clock rig of the default test to compare with")
    ap.add_argument("--out", type=Path, help="where to write (default: a new temporary directory)")
    add_json_argument(ap)
    args = ap.parse_args()
    figs = Figures("bench_full_real", args)
    tmp = args.out or Path(tempfile.mkdtemp(prefix="pdtm-bench-full-"))
    tmp.mkdir(parents=True, exist_ok=True)
    print(f"full default test in real clock ({time.strftime('%Y-%m-%d %H:%M')}), outputs in {tmp}; {load()}")
    base = bare_loop(10.0, 1024.0)
    print(f"bare 1024 Hz deadline loop, 10 s: late {100 * base['late_fraction']:.2f} %, lag p99 "
          f"{base['p99_ms']:.2f} ms, max {base['max_ms']:.1f} ms; {load()}")
    real, rss = run_real(CONFIG, tmp / "real", args.compose)
    print(f"\nreal clock, --compose {args.compose}: {real['status']}, drops {real.get('dropped_messages')}, "
          f"wall {real['wall_time_s']:.1f} s, test phase {real.get('test_phase_s', float('nan')):.1f} s "
          f"({real.get('test_phase_ticks_per_s', float('nan')):.1f} ticks/s; lab time {real.get('lab_time_s')} s); "
          f"{load()}")
    ac = real["node_reports"].get("actuator_controller", {})
    b = real["node_reports"].get("building", {})
    print(f"   AC late {100 * float(ac.get('late fraction', 'nan')):.2f} %, tick lateness p99 "
          f"{1e3 * float(ac.get('tick lateness p99 s', 'nan')):.2f} ms, closure p50/p99 "
          f"{1e3 * float(ac.get('closure latency p50 s', 'nan')):.2f}/{1e3 * float(ac.get('closure latency p99 s', 'nan')):.2f} ms")
    print(f"   plant late {100 * float(b.get('late fraction', 'nan')):.2f} %, tick lateness p99 "
          f"{1e3 * float(b.get('tick lateness p99 s', 'nan')):.2f} ms, waits for forces "
          f"{b.get('ticks waiting for actuator forces')}, lab/wall {b.get('lab/wall ratio')}, lag {b.get('lab time lag s')} s")
    ac_late, plant_late = float(ac.get("late fraction", "nan")), float(b.get("late fraction", "nan"))
    figs.add("AC late ticks", 100 * ac_late, "%", ("bare 1024 Hz deadline loop, before", 100 * base["late_fraction"]))
    figs.add("plant late ticks", 100 * plant_late, "%",
             ("bare 1024 Hz deadline loop, before", 100 * base["late_fraction"]))
    figs.add("AC closure latency p99", 1e3 * float(ac.get("closure latency p99 s", "nan")), "ms")
    figs.add("test phase", real.get("test_phase_ticks_per_s"), "ticks/s")
    print("   RSS per process (MB) at tick 0 -> at the end: " + ", ".join(
        f"{n} {(s or 0) / 1024:.0f} -> {(e or 0) / 1024:.0f}" for n, (s, e) in sorted(rss.items())))
    sim_dir = args.sim
    if sim_dir is None:
        sim_dir = tmp / "sim"
        proc = pdtm("rig", CONFIG, "--clock", "sim", "--out", sim_dir, "--quiet")
        if proc.returncode:
            raise SystemExit(f"sim rig failed:\n{proc.stderr}")
    sim = json.loads((sim_dir / "result.json").read_text())
    f_real, f_sim = figure2(tmp / "real", tmp / "fig2-real"), figure2(sim_dir, tmp / "fig2-sim")
    print("\nFigure 2 (against the ideal-AC test), per floor: RMS error % / peak error %")
    for label, f in (("real clock", f_real), ("sim clock", f_sim)):
        print(f"   {label:10s}: " + "; ".join(f"floor {g['floor']} {g['rms_error_pct']:.2f} / {g['peak_error_pct']:.2f}"
                                              for g in f.get("global_errors", [])))
    for g_real, g_sim in zip(f_real.get("global_errors", []), f_sim.get("global_errors", [])):
        figs.add(f"Figure 2 RMS error, real clock, floor {g_real['floor']}", g_real["rms_error_pct"], "%",
                 ("sim clock", g_sim["rms_error_pct"]))
    pr, ps = real["peak_displacement"], sim["peak_displacement"]
    for i, (a, s) in enumerate(zip(pr, ps)):
        figs.add(f"peak floor displacement, real clock, floor {i + 1}", 1e3 * a, "mm", ("sim clock", 1e3 * s))
    print("   peak floor displacement (mm), real vs sim: " + ", ".join(
        f"{1e3 * a:.2f} vs {1e3 * s:.2f} ({100 * (a - s) / s:+.2f} %)" for a, s in zip(pr, ps)))
    base2 = bare_loop(10.0, 1024.0)
    print(f"\nbare 1024 Hz deadline loop after: late {100 * base2['late_fraction']:.2f} %, lag p99 "
          f"{base2['p99_ms']:.2f} ms; {load()}")
    figs.add("bare 1024 Hz deadline loop after: late", 100 * base2["late_fraction"], "%",
             ("before", 100 * base["late_fraction"]))
    figs.write(args.json)
    os.sync()


if __name__ == "__main__":
    main()
