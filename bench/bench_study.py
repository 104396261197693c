#!/usr/bin/env python
"""Benchmark of the studies on Dask (pdtm_ros/runner.py): runs/s with 1 and 2 workers, Dask's overhead per
task, and (``--full``) the whole `pdtm study error-growth --runs 100 --building both` (target <= 60 s).

Every run is the default test (El Centro, 20 s, realistic AC, no servo history), as the study runs it.
The machine is shared: the load average is printed with every figure, and the CPU time of the
in-process baseline beside its wall time.

Usage: ``.venv/bin/python bench/bench_study.py [--full] [--runs N] [--json FILE]``  (not a test).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchjson import Figures, add_json_argument  # noqa: E402
from pdtm_ros.params.config import load_config  # noqa: E402
from pdtm_ros.analysis.runner import Task, cluster, run_tasks  # noqa: E402
from pdtm_ros.analysis.study import _displacements, _with, study_tasks, warm_up  # noqa: E402

CONFIG = ROOT / "config" / "two_story_qhyst.yaml"


def load() -> str:
    return "load average " + ", ".join(f"{x:.1f}" for x in os.getloadavg())


def echo(shape):
    """A task that does nothing but return an array the size of a run's result."""
    return np.zeros(shape)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=20, help="runs per measurement (default 20)")
    ap.add_argument("--full", action="store_true", help="also time `pdtm study error-growth --runs 100 --building both`")
    add_json_argument(ap)
    args = ap.parse_args()
    figs = Figures("bench_study", args)
    cfg = load_config(CONFIG)
    print(f"pdtm_ros study benchmark (Dask), default test; {os.cpu_count()} cores; {load()}")
    warm_up(cfg, "realistic")
    t0, c0 = time.perf_counter(), time.process_time()
    for r in range(3):
        _displacements(_with(cfg, "qhyst", seed=r), "realistic")
    base_wall, base_cpu = (time.perf_counter() - t0) / 3, (time.process_time() - c0) / 3
    print(f"  one run in this process: {base_wall:.3f} s wall, {base_cpu:.3f} s CPU "
          f"({1 / base_wall:.2f} runs/s); {load()}")
    figs.add("one run in this process, wall", base_wall, "s")
    figs.add("one run in this process, CPU", base_cpu, "s")
    tasks = study_tasks(cfg, args.runs - 1, 0, "realistic", ("qhyst",))
    ref = None
    for workers in (1, 2):
        t0 = time.perf_counter()
        with cluster(None, workers) as client:
            t1 = time.perf_counter()
            res = run_tasks(tasks, client)
            t2 = time.perf_counter()
            if workers == 2:
                shape = res[0].shape
                trivial = [Task(f"echo-{i}", echo, (shape,)) for i in range(200)]
                t3 = time.perf_counter()
                run_tasks(trivial, client)
                per_task = (time.perf_counter() - t3) / len(trivial)
                t4 = time.perf_counter()
                run_tasks([Task("one", echo, (shape,))], client)
                latency = time.perf_counter() - t4
        ref = ref or res
        same = all(np.array_equal(a, b) for a, b in zip(ref, res))
        n = len(tasks)
        print(f"  {workers} worker(s): cluster start {t1 - t0:.2f} s; {n} runs in {t2 - t1:.2f} s = "
              f"{n / (t2 - t1):.2f} runs/s ({(t2 - t1) / n * workers / base_wall:.2f}x a run's in-process wall "
              f"per run and worker); results identical to 1 worker: {same}; {load()}")
        figs.add(f"{workers} worker(s): runs/s", n / (t2 - t1), "runs/s", ("in-process", 1 / base_wall))
        figs.add(f"{workers} worker(s): cluster start", t1 - t0, "s")
        figs.add(f"{workers} worker(s): results identical to 1 worker", float(same), "bool")
    print(f"  Dask overhead: {1e3 * per_task:.1f} ms per task at 200 trivial tasks on 2 workers (a run's result "
          f"array {shape} returned), {1e3 * latency:.1f} ms round trip of one task; a run is "
          f"{base_wall * 1e3:.0f} ms: overhead {100 * per_task / base_wall:.1f} % of it")
    figs.add("Dask overhead per task (200 trivial tasks, 2 workers)", 1e3 * per_task, "ms",
             ("one run in this process", base_wall * 1e3))
    figs.add("round trip of one task", 1e3 * latency, "ms")
    if args.full:
        with tempfile.TemporaryDirectory() as tmp:
            l0 = load()
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, "-m", "pdtm_ros.cli", "study", "error-growth", str(CONFIG), "--runs",
                                   "100", "--building", "both", "--out", str(Path(tmp) / "s"), "--quiet"],
                                  capture_output=True, text=True)
            wall = time.perf_counter() - t0
            print(f"  `pdtm study error-growth --runs 100 --building both` (202 runs, default workers): {wall:.1f} s "
                  f"(target <= 60 s: {'ok' if wall <= 60 else 'NOT MET'}), exit {proc.returncode}; {l0} before, "
                  f"{load()} after")
            figs.add("pdtm study error-growth --runs 100 --building both", wall, "s", ("target", 60.0))
    figs.write(args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
