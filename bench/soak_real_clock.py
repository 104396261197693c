"""Soak of the real-clock tests that must finish without an operator (issue 11): prints one line per round.

    .venv/bin/python bench/soak_real_clock.py [--rounds N] [--extra TEST ...] [--json FILE]

Each round runs, in one pytest process, the real-clock rigs of the suite that no operator attends: the
default rig at 1024 and 2048 Hz (`test_rig.py`), the rig through the TCP link (`test_bridge.py`), the two
kill tests (`test_safety.py`) and the two fault rehearsals, a biased load cell and 5 % DAQ drops (`test_faults.py`).  Rounds follow
one another until ``--rounds`` are done (default 20); the summary says how many passed and, for a round that
failed, where its pytest output is.  The machine is shared: say the load average with the result (it is
printed per round).  Not a test, and a long one: every round starts several real-clock rigs.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchjson import Figures, add_json_argument

ROOT = Path(__file__).resolve().parent.parent
TESTS = (
    "test/test_rig.py::test_real_clock_rig_completes_and_integrates_the_measured_forces",
    "test/test_bridge.py::test_real_clock_rig_through_tcp_completes_and_integrates_the_measured_forces",
    "test/test_safety.py::test_a_killed_building_trips_the_daq_watchdog_and_pauses_the_pdtc_real_clock",
    "test/test_safety.py::test_a_daq_lost_while_tripped_ramps_the_currents_down_and_says_so_real_clock",
    "test/test_faults.py::test_rehearsal_on_the_rig_reports_faults_and_completion",
    "test/test_faults.py::test_a_rehearsal_that_drops_daq_samples_counts_each_as_its_plan_draws_it",
)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=20, help="rounds in a row (default 20)")
    ap.add_argument("--extra", nargs="*", default=[], metavar="TEST", help="more pytest node ids per round")
    add_json_argument(ap)
    args = ap.parse_args()
    figs = Figures("soak_real_clock", args)
    logs = Path(tempfile.mkdtemp(prefix="pdtm-soak-"))
    print(f"soak: {args.rounds} rounds of {len(TESTS) + len(args.extra)} real-clock tests; pytest output in {logs}",
          flush=True)
    failed = []
    for i in range(1, args.rounds + 1):
        log = logs / f"round-{i}.log"
        t0 = time.monotonic()
        with log.open("w") as out:
            code = subprocess.call([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *TESTS,
                                    *args.extra], cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
        last = (log.read_text(errors="replace").strip().splitlines() or ["(no output)"])[-1]
        print(f"round {i:2d}: {'passed' if code == 0 else 'FAILED'} in {time.monotonic() - t0:5.0f} s ({last}); "
              f"load average {os.getloadavg()[0]:.2f}", flush=True)
        if code != 0:
            failed.append((i, log))
        figs.add(f"round {i}: passed", float(code == 0), "bool")
        figs.add(f"round {i}: wall", time.monotonic() - t0, "s")
    print(f"soak: {args.rounds - len(failed)} of {args.rounds} rounds passed"
          + "".join(f"\n  round {i} failed: {log}" for i, log in failed))
    figs.add("rounds passed", args.rounds - len(failed), "rounds", ("rounds run", args.rounds))
    figs.write(args.json)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
