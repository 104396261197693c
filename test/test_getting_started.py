"""The getting-started walk-through (docs/getting-started.md) runs as written, on a short motion.

Its `pdtm` command lines are taken from the page's shell blocks, in order, and run for real with these
changes only: outputs go to the test's directory instead of bags/; the demo gets the default test with its
motion cut to a few tenths of a second (the page's other commands give 2 s already); the rehearsal runs in
sim clock (the page's words: then only the sensor and actuator faults apply, and the rehearsal is
deterministic; what the page shows of it, the stuck transducer's trip, is a sensor fault's) and holds 5 s,
not 30, once it has tripped.  On the real clock a loaded machine's late AC ticks add to the plan's DAQ
jitter and can trip the interlock earlier (test_faults rehearses the real clock).  The sim-clock part (demo,
check, analyze, the rig with its console and the operator commands from a second shell while it runs) is a
batch scenario; the rehearsal and the console on its record run after the batch.
"""
from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
import yaml

from conftest import CONFIG, ROOT, batch_scenario, pdtm, reset_after_the_hold_ramp, stall_tolerant
from test_docs import _command_lines

PAGE = ROOT / "docs" / "getting-started.md"
SHORT = "0.3"  # s of El Centro: the demo's
OPERATOR = ("status", "pause", "resume", "estop", "reset")  # the commands of a second shell, while a rig runs


def _walkthrough() -> list[list[str]]:
    """The page's pdtm command lines, in order, as argument lists."""
    return [shlex.split(line) for line in _command_lines(PAGE.read_text())]


def _as_run(args: list[str], out: Path) -> list[str]:
    """``args`` with bags/ in the test's directory (the demo's ``<time>`` too)."""
    return [a.replace("bags/demo-<time>", str(out / "demo")).replace("bags/", f"{out}/") for a in args]


def _short_config(d: Path) -> Path:
    doc = yaml.safe_load(CONFIG.read_text())
    doc["pdtc"]["ros__parameters"]["motion"]["duration"] = float(SHORT)
    path = d / "short.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_the_walkthrough_is_what_this_test_runs():
    """The page's commands, so that a change to the page shows here (and what the scenarios below run)."""
    kinds = [args[0] for args in _walkthrough()]
    assert kinds == ["demo", "check", "analyze", "rig", *OPERATOR, "rehearse", "console"], kinds


@batch_scenario("getting-started", cost=4.0)
def _sim_clock_part(d: Path, env: dict) -> dict:
    """demo, check, analyze, then the rig with its console while the operator commands act on it."""
    steps = _walkthrough()
    done = {}
    demo, check, analyze, rig = (_as_run(a, d) for a in steps[:4])
    res = pdtm(*demo, _short_config(d), "--out", d / "demo", "--quiet", env=env, timeout=900)
    assert res.returncode == 0, res.stdout + res.stderr
    done["demo"] = res.stdout
    res = pdtm(*check, env=env, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    done["check"] = res.stdout
    res = pdtm(*analyze, env=env, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    done["analyze"] = res.stdout
    rig_out = Path(rig[rig.index("--out") + 1])
    proc = subprocess.Popen([sys.executable, "-m", "pdtm_ros.cli", *rig, "--quiet"], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 150
        while not (rig_out / "console.url").is_file():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.2)
        done["page"] = urllib.request.urlopen((rig_out / "console.url").read_text().strip(), timeout=30).status
        answers = {}
        for args in (_as_run(a, d) for a in steps[4:4 + len(OPERATOR)]):
            # (a reset during the e-stop's hold ramp is refused: the operator gives it again)
            res = reset_after_the_hold_ramp(*args[1:], env=env) if args[0] == "reset" else pdtm(*args, env=env, timeout=60)
            answers[args[0]] = (res.returncode, res.stdout + res.stderr)
        # "clear the trip once its cause is gone, then resume"
        answers["resume after the reset"] = (lambda r: (r.returncode, r.stdout + r.stderr))(
            pdtm("resume", rig_out, env=env, timeout=60))
        stdout, stderr = proc.communicate(timeout=900)  # (a hang guard: the rig has no --timeout, as written)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    done.update(rig=(proc.returncode, stdout + stderr), answers=answers,
                result=json.loads((rig_out / "result.json").read_text()))
    return done


@pytest.mark.batch_runs("getting-started")
def test_the_sim_clock_walkthrough_runs_as_written(batch_runs):
    done = batch_runs["getting-started"]
    assert "rig vs reference, largest relative difference of d, v, a, x_meas, f_meas: 0.0e+00" in done["demo"]
    assert "condition (5)" in done["check"]
    assert re.search(r"floor 1: J1 [\d.]+ ms", done["analyze"]), done["analyze"]
    assert done["page"] == 200
    answers = done["answers"]
    assert answers["status"][0] == 0 and "pdtc: " in answers["status"][1], answers
    for name in ("pause", "resume", "estop", "reset", "resume after the reset"):
        assert answers[name][0] == 0, (name, answers[name])
    assert "interlock reset" in answers["reset"][1], answers
    code, text = done["rig"]
    assert code == 0, text
    result = done["result"]
    assert result["status"] == "completed" and result["steps"] == 199
    assert result["node_reports"]["actuator_controller"]["trips"] == "1"  # the walk-through's e-stop


def test_the_rehearsal_and_its_console_run_as_written(tmp_path, ros_env):
    """The page's rehearsal, real clock: it ends by itself (no operator: a trip ends it after its hold) with
    its report, which says whether the test completed, as its exit code does; the console serves its record.
    Its watchdogs ride out a stall of this machine (conftest.stall_tolerant); whether an interlock trips
    first depends on the machine's load as well as on the plan (the page says so), so what the stuck
    transducer does is checked below, deterministically."""
    steps = _walkthrough()
    rehearse, console = (_as_run(a, tmp_path) for a in steps[-2:])
    config = stall_tolerant(tmp_path, plant_waits=False)  # (the plan delays DAQ samples: jitter)
    res = pdtm(*rehearse, config, "--hold-timeout", 5, "--quiet", env=ros_env, timeout=600)
    out = Path(rehearse[rehearse.index("--out") + 1])
    report = json.loads((out / "rehearsal.json").read_text())
    assert res.returncode == (0 if report["completed"] else 1), res.stdout + res.stderr
    assert len(report["faults"]) == 5 and report["steps"] == 199, report
    md = (out / "rehearsal.md").read_text()
    assert md.startswith("# Rehearsal") and ("COMPLETED" if report["completed"] else "DID NOT COMPLETE") in md
    proc = subprocess.Popen([sys.executable, "-m", "pdtm_ros.cli", *console], cwd=ROOT, env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        url = re.search(r"(http://127\.0\.0\.1:\d+/\S*)", line)
        assert url, line + proc.stderr.read() if proc.poll() is not None else line
        page = urllib.request.urlopen(url.group(1), timeout=30)
        assert page.status == 200 and b"<html" in page.read().lower()
    finally:
        proc.terminate()
        proc.communicate(timeout=30)


def test_the_stuck_transducer_trips_the_force_interlock_as_the_page_says(tmp_path, ros_env):
    """The page's example plan without its topic faults, in sim clock (deterministic): the displacement
    transducer of floor 2, stuck from 20 to 21 s of lab time, leaves the AC driving that actuator on a frozen
    reading until an interlock of floor 2 trips (here the current limit, the moment the reading comes back);
    the PDTC holds and the rehearsal ends, not completed (exit 1)."""
    plan = yaml.safe_load((ROOT / "config" / "faults_example.yaml").read_text())
    plan["faults"] = [f for f in plan["faults"] if f["kind"] in ("sensor", "actuator")]
    (tmp_path / "plan.yaml").write_text(yaml.safe_dump(plan))
    out = tmp_path / "stuck"
    res = pdtm("rehearse", "--faults", tmp_path / "plan.yaml", "--clock", "sim", "--duration", 2, "--out", out,
               "--hold-timeout", 5, "--quiet", env=ros_env, timeout=600)
    assert res.returncode == 1, res.stdout + res.stderr
    md = (out / "rehearsal.md").read_text()
    trip = re.search(r"tripped: current limit on floor 2: .* at tick (\d+)", md)
    assert trip and int(trip.group(1)) >= 20 * 1024, md  # once the transducer is stuck, not before
    assert not json.loads((out / "rehearsal.json").read_text())["completed"]
