"""Operator authorization (the operator token), the browser console (`pdtm console`) and the Foxglove bridge.

Each test runs a real sim-clock rig in its own DDS domain (``ros_env``).  The operator token: a DDS
request without it is refused, counted and logged, and changes nothing; with it (`pdtm reset RUN`) the
test goes on.
"""
import json
import stat
import subprocess
import sys
import time

import pytest

from conftest import ROOT, pdtm, start_rig, wait_for_tick0

OPERATOR_RUN = "0.5"  # s of El Centro: 49 PsD steps, time for operator actions mid-test

_CALL = """
import sys
from pdtm_ros.launch.operator import Operator
op = Operator(sys.argv[1], 20.0)
try:
    ok, message = op.call(sys.argv[2], sys.argv[3])
finally:
    op.close()
print(("OK " if ok else "REFUSED ") + message)
"""


def _raw_call(env, service: str, token: str) -> str:
    """One operator service request over DDS carrying ``token`` (any string), as any process in the
    rig's domain could send it: what it answered."""
    res = subprocess.run([sys.executable, "-c", _CALL, env["ROS_DOMAIN_ID"], service, token], env=env, cwd=ROOT,
                         capture_output=True, text=True, timeout=90)
    assert res.returncode == 0, res.stdout + res.stderr
    return res.stdout.strip()


def _status(env, out) -> str:
    res = pdtm("status", out, env=env, timeout=60)
    assert res.returncode == 0, res.stderr
    return res.stdout


def _wait_status(env, out, needle, timeout=120.0) -> str:
    deadline = time.monotonic() + timeout
    while True:
        text = _status(env, out)
        if needle in text:
            return text
        if time.monotonic() > deadline:
            pytest.fail(f"{needle!r} never showed in pdtm status: {text}")
        time.sleep(0.5)


def _finish(proc, out) -> dict:
    _stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "completed", result
    return result


def test_operator_requests_without_the_token_are_refused_counted_and_change_nothing(tmp_path, ros_env):
    from pdtm_ros.nodes.safety import S_PAUSE, S_RESET, S_RESUME

    out = tmp_path / "auth"
    proc = start_rig(out, ros_env, OPERATOR_RUN, timeout=400)
    try:
        wait_for_tick0(out, proc)
        token_file = out / "operator_token"
        assert stat.S_IMODE(token_file.stat().st_mode) == 0o600
        token = token_file.read_text().strip()
        assert len(token) >= 40
        # e-stop: no token needed
        res = pdtm("estop", out, "--reason", "auth test", env=ros_env, timeout=60)
        assert res.returncode == 0 and "interlock tripped: e-stop: auth test" in res.stdout, res.stdout + res.stderr
        _wait_status(ros_env, out, "pdtc: paused")
        time.sleep(1.0)  # the hold ramp (128 ticks) is over: a reset with the token would now clear the trip
        # no token, a wrong one: "not authorized", and the interlock stays tripped
        for token_sent in ("", "x" * len(token)):
            answer = _raw_call(ros_env, S_RESET, token_sent)
            assert answer.startswith("REFUSED /pdtm/reset not authorized:"), answer
            assert token not in answer
        answer = _raw_call(ros_env, S_PAUSE, "")
        assert answer.startswith("REFUSED /pdtm/pause not authorized: the request carries no operator token"), answer
        assert "TRIPPED" in _status(ros_env, out)
        # pdtm reads the token from RUN: reset and resume go through
        for _ in range(10):
            res = pdtm("reset", out, env=ros_env, timeout=60)
            if res.returncode == 0 or "hold ramp in progress" not in res.stderr:
                break
            time.sleep(1.0)
        assert res.returncode == 0 and "interlock reset" in res.stdout, res.stdout + res.stderr
        answer = _raw_call(ros_env, S_RESUME, token)
        assert answer.startswith("OK "), answer
        result = _finish(proc, out)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    reports = result["node_reports"]
    assert reports["actuator_controller"]["operator requests refused"] == "2", reports["actuator_controller"]
    assert reports["pdtc"]["operator requests refused"] == "1", reports["pdtc"]
    assert reports["actuator_controller"]["trips"] == "1"
    log = (out / "logs" / "actuator_controller.log").read_text()
    assert "refused /pdtm/reset (#2): not authorized" in log and token not in log
    # the token is nowhere in what the rig keeps but its own file
    for path in out.rglob("*"):
        if path.is_file() and path.name != "operator_token":
            assert token.encode() not in path.read_bytes(), path
