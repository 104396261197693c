#!/usr/bin/env python
"""Benchmark of the single-process reference run (`pdtm simulate`) on the shipped default test.

Prints, for the whole configured test (El Centro, the configured duration), with the load average
(the machine is shared: wall times depend on it; CPU time of this process is printed beside them):

* ideal and realistic AC: wall and CPU time, PsD steps/s, servo ticks/s (realistic: the fused kernel,
  one compiled call per PsD step, core/fused_servo.py; target >= 1 000 000/s with the servo history);
* the whole `pdtm simulate` process, warm (target <= 1.5 s), and which heavy packages its start-up
  imports (``python -X importtime``: none of scipy.linalg, matplotlib, rclpy, dask is wanted);
  peak memory (tracemalloc peak of a separate traced run, and the process's ru_maxrss);
* the default test's total lab time (servo ticks / servo rate);
* what the per-tick path costs (the rig nodes' calls, one jitted call per piece): each piece timed in
  isolation over many calls (perf_counter), against the fused run's time per tick, plus a cProfile view;
* for the noise-free realistic run (transducer and load-cell sigma = 0), the share of the
  load-cell reading at the end of the hold that is not restoring force,
  ``max|f_meas - r_true| / max|r_true|`` per floor, for several (ramp, hold) schedules.

Usage: ``.venv/bin/python bench/bench_reference.py [CONFIG] [--json FILE]``  (not a test).
Numba compiles on first use (and caches to __pycache__): a warm-up run on a short motion comes
first so compile time is never counted.
"""
from __future__ import annotations

import argparse
import copy
import cProfile
import gc
import io
import os
import platform
import pstats
import resource
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchjson import Figures, add_json_argument  # noqa: E402
from pdtm_ros.params import assembly  # noqa: E402
from pdtm_ros.params.config import load_config  # noqa: E402
from pdtm_ros.core.psd_test import run  # noqa: E402

TICKS_TARGET = 1_000_000.0
SIMULATE_TARGET_S = 1.5
SCHEDULES = [(64, 32), (64, 64), (64, 96), (96, 96)]


def maxrss_mb() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / (1024.0 * 1024.0) if sys.platform == "darwin" else r / 1024.0  # bytes on macOS, KiB on Linux


def build(cfg, ac, motion):
    return assembly.make_test(cfg, ac, motion)


def timed_run(cfg, ac, motion, keep_servo=True):
    test, hist, wall, _cpu = timed_run_cpu(cfg, ac, motion, keep_servo)
    return test, hist, wall


def timed_run_cpu(cfg, ac, motion, keep_servo=True):
    """(test, history, wall s, CPU s of this process) of one run."""
    test = build(cfg, ac, motion)
    gc.collect()
    c0 = time.process_time()
    hist, wall = run(test, ac, keep_servo=keep_servo)
    return test, hist, wall, time.process_time() - c0


def load() -> str:
    return "load average " + ", ".join(f"{x:.1f}" for x in os.getloadavg())


def simulate_process(cfg_path: str, repeats: int = 3) -> tuple[list[str], float]:
    """Wall and CPU (user + sys) time of whole `pdtm simulate` processes (warm numba cache), and the heavy
    packages its start-up imports: the lines to print and the best wall time."""
    import subprocess
    import tempfile

    out = []
    cmd = [sys.executable, "-m", "pdtm_ros.cli", "simulate", cfg_path, "--quiet"]
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run(cmd + ["--out", tmp], check=True, capture_output=True)  # warm the cache
        walls, cpus = [], []
        for _ in range(repeats):
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            subprocess.run(cmd + ["--out", tmp], check=True, capture_output=True)
            walls.append(time.perf_counter() - t0)
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpus.append(r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime)
        imp = subprocess.run([sys.executable, "-X", "importtime"] + cmd[1:] + ["--out", tmp], check=True,
                             capture_output=True, text=True).stderr
    heavy = sorted({ln.split("|")[-1].strip() for ln in imp.splitlines() if "|" in ln
                    and ln.split("|")[-1].strip().split(".")[0] in ("scipy", "matplotlib", "rclpy", "dask",
                                                                    "distributed")
                    and ln.split("|")[-1].strip().count(".") <= 1})
    best = min(walls)
    out.append(f"  wall s {', '.join(f'{w:.2f}' for w in walls)} (best {best:.2f}; target <= {SIMULATE_TARGET_S:g}: "
               f"{'ok' if best <= SIMULATE_TARGET_S else 'NOT MET'}); CPU (user+sys) s "
               f"{', '.join(f'{c:.2f}' for c in cpus)}; {load()}")
    out.append(f"  heavy packages imported: {', '.join(heavy) if heavy else 'none'}"
               + ("  (scipy: numba's own BLAS probe when its compiler target starts, test_startup.py; no pdtm_ros "
               "module imports it)" if heavy and all(h.startswith("scipy") for h in heavy) else ""))
    return out, best


def traced_peak_mb(cfg, ac, motion, keep_servo=True) -> float:
    test = build(cfg, ac, motion)
    gc.collect()
    tracemalloc.start()
    try:
        run(test, ac, keep_servo=keep_servo)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak / 1e6


def per_call_ns(fn, n: int) -> float:
    """Mean wall time (ns) of fn() over n calls, minus the cost of an empty loop calling a no-op."""
    def noop():
        return None

    def loop(f):
        t0 = time.perf_counter()
        for _ in range(n):
            f()
        return time.perf_counter() - t0

    best = min(loop(fn) for _ in range(5))
    base = min(loop(noop) for _ in range(5))
    return max(best - base, 0.0) / n * 1e9


def hot_path_breakdown(cfg, motion, wall_per_tick_ns: float, n: int = 100_000) -> list[str]:
    """Each piece of the realistic servo tick timed in isolation on a loop in a live state."""
    test = build(cfg, "realistic", motion)
    loop = test.servo_loop()
    sched = test.schedule
    # bring the loop into a representative (moving, yielded) state: a few PsD steps of the record
    integ = test.integrator
    ag = test.motion.accel
    x_m, f_m = loop.sample()
    integ.start(f_m, ag[0])
    d_prev = np.zeros(test.building.n)
    for step in range(min(300, test.steps)):
        d_next = integ.predict(ag[step + 1])
        for j in range(sched.ticks):
            loop.advance(x_m, f_m, sched.command(d_prev, d_next, j))
            x_m, f_m = loop.sample()
        integ.correct(f_m)
        d_prev = d_next
    d_next = integ.predict(ag[min(301, test.steps)])

    spec, act, ctl, ins = loop.specimen, loop.actuators, loop.controller, loop.instruments
    saved = copy.deepcopy((spec.x, spec.v, spec.a, spec.x_prev, spec.restoring, test.building.committed,
                           test.building.trial, act.valve, act.force))

    def restore():
        (spec.x[:], spec.v[:], spec.a[:], spec.x_prev[:], spec.restoring[:]) = saved[:5]
        test.building.committed[:] = saved[5]
        test.building.trial[:] = saved[6]
        act.valve[:], act.force[:] = saved[7], saved[8]

    u = ctl.current(x_m, f_m, d_next).copy()
    dx = np.full(test.building.n, 1e-7)
    force = act.force.copy()
    servo = {k: np.zeros((n, test.building.n)) for k in ("d_cmd", "x_meas", "f_meas", "u", "x_true", "f_true")}
    sd, sx, sf, su, sxt, sft = (servo[k] for k in ("d_cmd", "x_meas", "f_meas", "u", "x_true", "f_true"))
    jj = [0]
    kk = [0]

    def command():
        j = jj[0]
        jj[0] = j + 1 if j + 1 < sched.ticks else 0
        return sched.command(d_prev, d_next, j)

    def record():
        k = kk[0]
        kk[0] = k + 1 if k + 1 < n else 0
        sd[k], sx[k], sf[k] = d_next, x_m, f_m
        sxt[k], sft[k] = spec.x, act.force
        su[k] = u

    pieces = [
        ("instruments.read (DAQ, 2 channels x n)", lambda: ins.read(spec.x, act.force)),
        ("ServoLoop.sample copies (.copy() x2)", lambda: (x_m.copy(), f_m.copy())),
        ("controller.current (eq. 1)", lambda: ctl.current(x_m, f_m, d_next)),
        ("specimen.predict (+ increment)", spec.predict),
        ("actuators.step (eq. 3, ZOH)", lambda: act.step(u, dx, spec.x)),
        ("specimen.correct (F(x), a, v)", lambda: spec.correct(force)),
        ("StepSchedule.command (ramp+hold mix)", command),
        ("servo history rows (keep_servo=True)", record),
    ]
    rows = []
    total = 0.0
    for name, fn in pieces:
        restore()
        ns = per_call_ns(fn, n)
        total += ns
        rows.append((name, ns))
    restore()

    # Python overhead of the tick itself: the inner loop of run_realistic (keep_servo=False) driven
    # through a real ServoLoop whose components are stubs, minus the stubs' own call cost and the
    # two sample() copies (already counted above).
    class Stub:
        def __init__(self):
            self.x = spec.x
            self.force = act.force

        def predict(self):
            return dx

        def correct(self, f):
            return None

        def step(self, u_, dx_, x_):
            return None

        def current(self, x_, f_, d_):
            return u

        def read(self, x_, f_):
            return x_, f_

        def command(self, a_, b_, j_):
            return d_next

    stub = Stub()
    skel = type(loop)(stub, stub, stub, stub)

    def skeleton(count):
        x_s, f_s = skel.sample()
        t0 = time.perf_counter()
        k = 0
        for _ in range(count // sched.ticks):
            for j in range(sched.ticks):
                d = stub.command(d_prev, d_next, j)
                skel.advance(x_s, f_s, d)
                x_s, f_s = skel.sample()
                k += 1
        return (time.perf_counter() - t0) / k * 1e9

    skel_ns = min(skeleton(n) for _ in range(3))
    stub_call_ns = per_call_ns(lambda: stub.correct(force), n)  # one bound-method call, measured
    copies_ns = rows[1][1]
    loop_ns = max(skel_ns - 6 * stub_call_ns - copies_ns, 0.0)
    rows.append(("Python loop + advance()/sample() dispatch", loop_ns))
    total += loop_ns

    # once per PsD step: PDTC predict + correct and the per-step history row, shared by its ticks
    from pdtm_ros.core.psd_test import _new_history, _store

    hist = _new_history(1, test.building.n, ag, integ.dt)
    state0 = integ.state
    a_next = float(ag[min(302, test.steps)])

    def pdtc_step():
        integ.predict(a_next)
        st = integ.correct(f_m)
        _store(hist, 1, st, d_next, x_m, f_m, spec.x, spec.restoring)

    step_ns = per_call_ns(pdtc_step, max(n // 10, 1000))
    integ.state = state0
    rows.append((f"PDTC predict+correct+history row (/{sched.ticks})", step_ns / sched.ticks))
    total += step_ns / sched.ticks

    out = [f"  {'piece (one servo tick)':<46} {'ns/call':>8} {'% of tick':>9}"]
    for name, ns in sorted(rows, key=lambda r: -r[1]):
        out.append(f"  {name:<46} {ns:>8.0f} {100 * ns / wall_per_tick_ns:>8.1f}%")
    out.append(f"  {'sum of pieces':<46} {total:>8.0f} {100 * total / wall_per_tick_ns:>8.1f}%")
    out.append(f"  {'measured per tick (full realistic run)':<46} {wall_per_tick_ns:>8.0f} {100.0:>8.1f}%")
    out.append(f"  {'measured minus sum (in-loop effects + noise)':<46} {wall_per_tick_ns - total:>8.0f} "
               f"{100 * (wall_per_tick_ns - total) / wall_per_tick_ns:>8.1f}%")
    from numba import njit

    @njit
    def _empty(a, b, c, d, e, f, g):
        return None

    arrs = [np.zeros(test.building.n) for _ in range(7)]
    _empty(*arrs)  # compile (tiny, not cached)
    empty_ns = per_call_ns(lambda: _empty(arrs[0], arrs[1], arrs[2], arrs[3], arrs[4], arrs[5], arrs[6]), n)
    out.append(f"  reference: an EMPTY njit function with 7 array arguments costs {empty_ns:.0f} ns per call "
               "(numba dispatch/unboxing);")
    out.append("  a tick makes 6 jitted calls (2x _read, ac_current, specimen_predict, actuator_step, "
               "specimen_correct) with n = 2 floors,")
    out.append("  so dispatch and Python call/attribute overhead, not arithmetic, dominate a per-tick loop: the")
    out.append("  reference runs the ticks of a PsD step in one compiled call instead (core/fused_servo.py)")
    return out


def profile_realistic(cfg, motion_short, top: int = 14) -> list[str]:
    test = build(cfg, "realistic", motion_short)
    prof = cProfile.Profile()
    prof.enable()
    run(test, "realistic", keep_servo=True)
    prof.disable()
    s = io.StringIO()
    st = pstats.Stats(prof, stream=s).strip_dirs().sort_stats("tottime")
    st.print_stats(top)
    lines = [ln for ln in s.getvalue().splitlines() if ln.strip()]
    start = next(i for i, ln in enumerate(lines) if ln.lstrip().startswith("ncalls"))
    return ["  " + ln for ln in lines[start:start + top + 1]]


def noise_free(cfg):
    c = copy.deepcopy(cfg)
    b = c.sections["building"]
    b["displacement.sigma"] = [0.0] * c.n_floors
    b["force.sigma"] = [0.0] * c.n_floors
    return c


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default=str(ROOT / "config" / "two_story_qhyst.yaml"))
    add_json_argument(ap)
    args = ap.parse_args(argv)
    figs = Figures("bench_reference", args)
    cfg_path = args.config
    cfg = load_config(cfg_path)
    rate = cfg.shared["servo_rate_hz"]
    print(f"pdtm_ros reference-run benchmark: {cfg_path}")
    print(f"python {platform.python_version()}, numpy {np.__version__}, "
          f"numba {__import__('numba').__version__}, {platform.machine()}")

    # ---- warm-up: numba compile (or cache load) on a short motion; not counted anywhere below
    t0 = time.perf_counter()
    short = assembly.make_motion(cfg, {"duration": 0.3})
    for ac in ("ideal", "realistic"):
        timed_run(cfg, ac, short)
    print(f"warm-up (numba JIT compile / cache load, 0.3 s motion, both ACs, NOT counted): "
          f"{time.perf_counter() - t0:.2f} s")

    motion = assembly.make_motion(cfg)
    sched_ticks = round((cfg.shared["ramp_time"] + cfg.shared["hold_time"]) * rate)
    steps = motion.npts - 1
    ticks = steps * sched_ticks
    print(f"\ndefault test: {motion.name}, {motion.duration:g} s at T_e = {motion.dt:g} s -> {steps} PsD steps; "
          f"{round(cfg.shared['ramp_time'] * rate)} ramp + {round(cfg.shared['hold_time'] * rate)} hold = "
          f"{sched_ticks} ticks/step at {rate:g} Hz")
    print(f"  servo ticks {ticks}, total lab time {ticks / rate:.1f} s ({ticks / rate / 60:.2f} min) "
          f"for {motion.duration:g} s of earthquake (time scale {ticks / rate / motion.duration:.1f}x)")

    # ---- whole-test timings
    print(f"\nwhole configured test (best of 3 runs; fresh objects each run; {load()})")
    print(f"  {'mode':<34} {'wall s':>8} {'CPU s':>7} {'steps/s':>10} {'ticks/s':>10} {'CPU ticks/s':>11} {'vs 1M':>7}")
    results = {}
    for label, ac, keep in (("ideal AC", "ideal", True), ("realistic AC (keep_servo, as CLI)", "realistic", True),
                            ("realistic AC (keep_servo=False)", "realistic", False)):
        best = None
        for _ in range(3):
            test, hist, wall, cpu = timed_run_cpu(cfg, ac, motion, keep)
            if best is None or wall < best[2]:
                best = (test, hist, wall, cpu)
        test, hist, wall, cpu = best
        results[label] = best[:3]
        tps = ticks / wall if ac == "realistic" else float("nan")
        flag = ("ok" if tps >= TICKS_TARGET else "BELOW") if ac == "realistic" else ""
        print(f"  {label:<34} {wall:>8.3f} {cpu:>7.3f} {test.steps / wall:>10.0f} "
              f"{(f'{tps:.0f}' if ac == 'realistic' else '-'):>10} "
              f"{(f'{ticks / cpu:.0f}' if ac == 'realistic' and cpu > 0 else '-'):>11} {flag:>7}")
        figs.add(f"whole test, {label}: wall", wall, "s")
        figs.add(f"whole test, {label}: PsD steps/s", test.steps / wall, "steps/s")
        if ac == "realistic":
            figs.add(f"whole test, {label}: servo ticks/s", tps, "ticks/s", ("target", TICKS_TARGET))
    print(f"\nwhole `pdtm simulate` process of the default test, warm numba cache (3 runs)")
    lines, sim_best = simulate_process(cfg_path)
    for line in lines:
        print(line)
    figs.add("whole `pdtm simulate` process, best wall", sim_best, "s", ("target", SIMULATE_TARGET_S))
    real_wall = results["realistic AC (keep_servo, as CLI)"][2]
    figs.add("lab time of the test", ticks / rate, "s")
    figs.add("realistic run, lab time / wall time", ticks / rate / real_wall, "x")
    print(f"  realistic run is {ticks / rate / real_wall:.0f}x faster than the lab "
          f"({ticks / rate:.1f} s lab time in {real_wall:.2f} s)")
    h = results["ideal AC"][1]
    hr = results["realistic AC (keep_servo, as CLI)"][1]
    print(f"  peak floor displacement ideal {np.array2string(np.abs(h.d).max(0) * 1e3, precision=2)} mm, "
          f"realistic {np.array2string(np.abs(hr.d).max(0) * 1e3, precision=2)} mm")

    # ---- memory
    print("\npeak memory (separate runs under tracemalloc, which slows them; numpy buffers are traced)")
    for label, ac, keep in (("ideal AC", "ideal", True), ("realistic AC (keep_servo, as CLI)", "realistic", True),
                            ("realistic AC (keep_servo=False)", "realistic", False)):
        peak_mb = traced_peak_mb(cfg, ac, motion, keep)
        print(f"  {label:<34} tracemalloc peak {peak_mb:8.1f} MB")
        figs.add(f"tracemalloc peak, {label}", peak_mb, "MB")
    servo_mb = hr.servo and sum(a.nbytes for a in hr.servo.values()) / 1e6
    print(f"  per-tick servo arrays of the realistic history: {servo_mb:.1f} MB "
          f"({len(hr.servo)} arrays x {ticks} ticks)")
    print(f"  process ru_maxrss so far: {maxrss_mb():.0f} MB (includes numpy/scipy/numba/llvmlite)")

    # ---- hot path
    wall_tick_ns = real_wall / ticks * 1e9
    print(f"\nthe per-tick path of the rig nodes (one jitted call per piece) against the fused run's "
          f"{wall_tick_ns:.0f} ns per servo tick (keep_servo=True, as CLI); pieces timed in "
          "isolation (perf_counter, 100k calls, best of 5, minus an empty-call loop)")
    for line in hot_path_breakdown(cfg, motion, wall_tick_ns):
        print(line)
    print("\ncProfile of a 3 s realistic run (tottime; profiling inflates Python-call costs)")
    for line in profile_realistic(cfg, assembly.make_motion(cfg, {"duration": 3.0})):
        print(line)

    # ---- inertia in the load-cell reading vs schedule
    print("\nnoise-free realistic run (displacement and force sigma = 0; 18-bit quantisation kept), whole test:")
    print("  ratio max|f_meas - r_true| / max|r_true| per floor at the end of the hold "
          "(specimen inertia + damping in the load cell)")
    base = noise_free(cfg)
    ideal_peak = np.abs(timed_run(base, "ideal", motion)[1].d).max(0)  # noise-free ideal AC reference
    print("  (peak d vs ideal AC: PDTC peak floor displacement against the noise-free ideal-AC run)")
    print(f"  {'ramp+hold ticks':<16} {'lab time s':>10} {'wall s':>7} {'floor 1':>9} {'floor 2':>9}"
          f" {'peak d vs ideal AC':>22}  note")
    for ramp, hold in SCHEDULES:
        c = base.with_overrides(ramp_time=ramp / rate, hold_time=hold / rate)
        test, hist, wall = timed_run(c, "realistic", motion, keep_servo=False)
        peak_r = np.maximum(np.abs(hist.r_true).max(0), 1e-30)
        ratio = np.abs(hist.f_meas - hist.r_true).max(0) / peak_r
        dev = (np.abs(hist.d).max(0) - ideal_peak) / ideal_peak
        note = "shipped default" if (ramp, hold) == (64, 96) else ""
        cols = " ".join(f"{100 * r:>8.2f}%" for r in ratio)
        devs = ", ".join(f"{100 * x:+.1f}%" for x in dev)
        print(f"  {f'{ramp}+{hold}':<16} {test.steps * (ramp + hold) / rate:>10.1f} {wall:>7.2f} {cols} "
              f"{devs:>22}  {note}")
        for i, r in enumerate(ratio):
            figs.add(f"noise-free, {ramp}+{hold} ticks: inertia force ratio at the end of the hold, floor {i + 1}",
                     100 * r, "%")
    print(f"\nprocess ru_maxrss at exit: {maxrss_mb():.0f} MB; {load()}")
    figs.add("process ru_maxrss at exit", maxrss_mb(), "MB")
    figs.write(args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
