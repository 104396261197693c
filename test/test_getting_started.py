"""The getting-started walk-through (docs/getting-started.md) runs as written, on a short motion.

Its `pdtm` command lines are taken from the page's shell blocks, in order, and run for real with these
changes only: outputs go to the test's directory instead of bags/; the demo gets the default test with its
motion cut to a few tenths of a second (the page's other commands give 2 s already); the real-clock
rehearsal runs on a config whose watchdogs ride out this machine's stalls (conftest.stall_tolerant: no
operator resets a rehearsal) and holds 5 s, not 30, once it has tripped.  The sim-clock part (demo, check,
analyze, the rig with its console and the operator commands from a second shell while it runs) is a batch
scenario; the rehearsal and the console on its record run after the batch, in real clock.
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

from conftest import CONFIG, ROOT, batch_scenario, pdtm, stall_tolerant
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
    res = pdtm(*demo, _short_config(d), "--out", d / "demo", "--quiet", env=env, timeout=400)
    assert res.returncode == 0, res.stdout + res.stderr
    done["demo"] = res.stdout
    res = pdtm(*check, env=env, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    done["check"] = res.stdout
    res = pdtm(*analyze, env=env, timeout=300)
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
            res = pdtm(*args, env=env, timeout=60)
            for _ in range(20):  # a reset during the e-stop's hold ramp is refused: the operator tries again
                if args[0] != "reset" or res.returncode == 0 or "hold ramp in progress" not in res.stderr:
                    break
                time.sleep(0.5)
                res = pdtm(*args, env=env, timeout=60)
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
    steps = _walkthrough()
    rehearse, console = (_as_run(a, tmp_path) for a in steps[-2:])
    res = pdtm(*rehearse, stall_tolerant(tmp_path), "--hold-timeout", 5, "--quiet", env=ros_env, timeout=400)
    out = Path(rehearse[rehearse.index("--out") + 1])
    # what the page says: the stuck displacement transducer of floor 2 (20-21 s of lab time) trips the force
    # interlock of floor 2, the PDTC holds, and the rehearsal ends, not completed (exit 1), with its report
    assert res.returncode == 1, res.stdout + res.stderr
    report = json.loads((out / "rehearsal.json").read_text())
    assert not report["completed"] and len(report["faults"]) == 5, report
    assert "force limit on floor 2" in (out / "rehearsal.md").read_text()
    assert "test DID NOT COMPLETE" in res.stdout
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
