"""A crashed PDTC, restarted from its per-step checkpoint (`pdtm rig --resume`), loses and repeats no step.

Core: the integrator's checkpoint restores it bit for bit (through JSON); the checkpoint file refuses
another test.  Rig (real processes, sim clock): the PDTC is SIGKILLed mid-test, the lab holds, `pdtm rig
--resume` starts it again; the bag has every step once and the result equals the reference run's.
"""
import json
import os
import signal
import time

import numpy as np
import pytest

from conftest import (CONFIG, batch_scenario, checkpoint_step, node_pid, operate, pdtm, project_processes, stall_tolerant,
                      start_rig, wait_for_tick0)
from pdtm_ros.io import checkpoint
from pdtm_ros.io.bag import custom_data, deserialize, read_messages
from pdtm_ros.params.config import load_config
from pdtm_ros.core.integrators import make_integrator
from pdtm_ros.records.history import history_from_bag
from pdtm_ros.launch.rig import LOST_FILE


@pytest.mark.parametrize("name", ["explicit_newmark", "alpha_os"])
def test_integrator_checkpoint_restores_it_bit_for_bit(name):
    m, k = np.array([2.0e5, 1.5e5]), np.array([[6.0e7, -2.5e7], [-2.5e7, 2.5e7]])
    c = 0.02 * m[:, None] * np.eye(2) * 10.0
    rng = np.random.default_rng(4)
    ag, forces = rng.normal(0.0, 2.0, 60), rng.normal(0.0, 1.0e5, (60, 2))

    def run(stop_at=None):
        integ = make_integrator(name, np.diag(m), c, k, 0.01)
        integ.start(np.zeros(2), ag[0])
        out = []
        for n in range(1, 60):
            out.append(integ.predict(ag[n]))
            if n == stop_at:  # what the PDTC writes after predicting the next command
                ck = json.loads(json.dumps(integ.checkpoint()))
                integ = make_integrator(name, np.diag(m), c, k, 0.01)
                integ.restore(ck)
            out.append(integ.correct(forces[n]).d.copy())
        return np.array(out)

    np.testing.assert_array_equal(run(stop_at=23), run())
    other = make_integrator("alpha_os" if name == "explicit_newmark" else "explicit_newmark", np.diag(m), c, k, 0.01)
    integ = make_integrator(name, np.diag(m), c, k, 0.01)
    integ.start(np.zeros(2), 0.0)
    with pytest.raises(ValueError, match="does not fit"):
        other.restore(integ.checkpoint())


def test_checkpoint_file_refuses_what_it_cannot_resume(tmp_path):
    cfg = load_config(CONFIG)
    fp = checkpoint.fingerprint_of(cfg.shared, cfg.sections["pdtc"])
    path = tmp_path / "ck.json"
    with pytest.raises(checkpoint.CheckpointError, match="no PDTC checkpoint"):
        checkpoint.read(path, fp)
    checkpoint.write(path, fp, step=3, value=0.1 + 0.2)
    assert checkpoint.read(path, fp)["value"] == 0.1 + 0.2 and not (tmp_path / "ck.json.partial").exists()
    other = dict(cfg.sections["pdtc"], **{"motion.scale": 2.0})
    with pytest.raises(checkpoint.CheckpointError, match="another test"):
        checkpoint.read(path, checkpoint.fingerprint_of(cfg.shared, other))
    assert checkpoint.fingerprint_of(cfg.shared, dict(cfg.sections["pdtc"], checkpoint="/x", resume=True)) == fp
    path.write_text("{half")
    with pytest.raises(checkpoint.CheckpointError, match="unreadable"):
        checkpoint.read(path, fp)


def test_interlock_message_carries_the_verified_sample_exactly():
    from pdtm_ros.core.step_protocol import Interlock
    from pdtm_ros.ros.codecs import decode_interlock, encode_interlock
    from pdtm_ros.ros.servo_time import TickClock

    lock = Interlock(checked_ns=123, command_ns=99, checked_x=[0.1 + 0.2, -1e-300], checked_f=[5.0e5 / 3, 0.0])
    back = decode_interlock(encode_interlock(lock, TickClock(1024.0).stamp(0)))
    assert back == lock and back.checked_x == (0.1 + 0.2, -1e-300) and back.checked_f == (5.0e5 / 3, 0.0)
    assert decode_interlock(encode_interlock(Interlock(), TickClock(1024.0).stamp(0))).checked_x == ()


_checkpoint_step = checkpoint_step  # (conftest)


_pid_of = node_pid  # (conftest: its own process or the lab_container hosting it)


def _steps_in_bag(bag) -> list[int]:
    return sorted(int(deserialize(raw, "std_msgs/msg/Float64MultiArray").data[0])
                  for _t, _s, raw in read_messages(bag, ["/pdtc/state"]))


def _operate(out, env, operator: list) -> None:
    """One look of the operator (conftest.operate); ``operator`` collects what the commands answered."""
    _text, answer = operate(env, out)
    if answer is not None:
        operator.append(answer)


def _kill_pdtc_mid_test(out, proc, env, at_step=30, operator: list | None = None) -> int:
    """SIGKILL the rig's PDTC once it has checkpointed ``at_step``; wait until the launcher says the lab
    holds for a resume. The step of the checkpoint it left.  With ``operator`` (real clock), a rig that
    stands still for 2 s on the way is operated (:func:`_operate`)."""
    wait_for_tick0(out, proc)
    res = pdtm("rig", "--resume", out, env=env, timeout=60)
    assert res.returncode == 2 and "its PDTC is running" in res.stderr, res.stderr
    deadline = time.monotonic() + 300  # (a hang guard)
    step, moved = _checkpoint_step(out), time.monotonic()
    while step < at_step and time.monotonic() < deadline:
        time.sleep(0.05)
        if _checkpoint_step(out) != step:
            step, moved = _checkpoint_step(out), time.monotonic()
        elif operator is not None and time.monotonic() - moved > 2.0:
            _operate(out, env, operator)
            moved = time.monotonic()
    assert step >= at_step, f"the rig stood at step {step} for 300 s: {pdtm('status', out, env=env).stdout}"
    os.kill(_pid_of(out, "pdtc"), signal.SIGKILL)
    killed_after = _checkpoint_step(out)
    deadline = time.monotonic() + 60
    while not (out / LOST_FILE).exists() and time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    assert (out / LOST_FILE).exists(), "the launcher did not notice the dead PDTC"
    for node in ("building", "hydraulic_actuators", "actuator_controller", "recorder"):
        _pid_of(out, node)  # the lab holds: every other node still runs
    return killed_after


def _resumed_result(out, proc, killed_after) -> dict:
    """The launcher's end after the resume: completed, one restart, every step once, nothing dropped."""
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    assert "node 'pdtc' died" in stderr and f"pdtm rig --resume {out}" in stderr
    result = json.loads((out / "result.json").read_text())
    print("pdtc report:", result["node_reports"]["pdtc"])
    assert result["status"] == "completed" and result["pdtc_restarts"] == 1
    assert json.loads(result["dropped_messages"]) == {}
    meta = custom_data(out / "bag")
    assert meta["pdtm.status"] == "completed"
    print("re-sent by the restarted PDTC, already in the bag:", meta["pdtm.resent_not_recorded_twice"])
    assert 30 <= killed_after < result["steps"]
    assert _steps_in_bag(out / "bag") == list(range(result["steps"] + 1))  # none lost, none doubled
    log = (out / "logs" / "pdtc.restart-1.log").read_text()
    assert f"after step {killed_after}/" in log or f"after step {killed_after + 1}/" in log, log
    assert project_processes(str(out)) == []
    from pdtm_ros.analysis.analyze import load_run

    assert len(load_run(out).hist.d) == result["steps"] + 1  # the bag reads back whole, commands and all
    return result


@batch_scenario("resume-sim", cost=3.0)
def _killed_pdtc_resumes_from_its_checkpoint_exactly_sim_clock(tmp_path, ros_env):
    out = tmp_path / "rig"
    proc = start_rig(out, ros_env, "1.0", timeout=400)
    try:
        killed_after = _kill_pdtc_mid_test(out, proc, ros_env)
        # the lab holds longer than the heartbeat limit: in sim clock the AC does not watch the PDTC's heartbeat
        # (a dead PDTC holds the lockstep), so it must not trip meanwhile (asserted below: trips 0)
        time.sleep(1.5 * load_config(CONFIG).shared["heartbeat_timeout"])
        res = pdtm("rig", "--resume", out, env=ros_env, timeout=300)
        assert res.returncode == 0, res.stdout + res.stderr
        result = _resumed_result(out, proc, killed_after)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert result["node_reports"]["actuator_controller"]["trips"] == "0"
    # the result is the uninterrupted reference run's, bit for bit as the sim rig always is
    ref = tmp_path / "reference"
    pdtm("simulate", CONFIG, "--duration", "1.0", "--out", ref, "--quiet", check=True)
    ref_hist = np.load(ref / "history.npz")
    hist = history_from_bag(out / "bag", 2, 1024.0)
    for key in ("d", "v", "a", "d_cmd", "x_meas", "f_meas", "x_true", "r_true"):
        scale = max(np.abs(ref_hist[key]).max(), 1e-300)
        assert np.abs(getattr(hist, key) - ref_hist[key]).max() <= 1e-9 * scale, key
    res = pdtm("rig", "--resume", out, env=ros_env, timeout=60)
    assert res.returncode == 2 and "that rig has ended" in res.stderr


@pytest.mark.batch_runs("resume-sim")
def test_killed_pdtc_resumes_from_its_checkpoint_exactly_sim_clock(batch_runs):
    """The scenario above (a sim-clock rig whose result does not depend on the load), in the session's batch."""
    batch_runs["resume-sim"]


def test_killed_pdtc_resumes_after_a_reset_real_clock(tmp_path, ros_env):
    """Real clock: the AC's watchdogs trip it into its hold while the PDTC is dead; the restarted PDTC
    holds until the operator resets (and resumes, if a watchdog paused it), then ends the test with every
    step once; the step in progress at the crash is integrated from the sample the AC verified."""
    import subprocess
    import sys

    from conftest import ROOT

    out = tmp_path / "rig"
    proc = start_rig(out, ros_env, "1.0", config=stall_tolerant(tmp_path), clock="real", timeout=400)
    resume = None
    try:
        operator = []  # what the operator had to do: nothing before the kill (stall_tolerant), a reset after it
        killed_after = _kill_pdtc_mid_test(out, proc, ros_env, operator=operator)
        assert operator == [], f"the rig tripped or paused before its PDTC was killed: {operator}"
        ac_log, deadline = out / "logs" / "actuator_controller.log", time.monotonic() + 60
        while "command late" not in ac_log.read_text(errors="replace"):  # the AC holds the lab of the dead PDTC
            assert time.monotonic() < deadline and proc.poll() is None, ac_log.read_text(errors="replace")[-3000:]
            time.sleep(0.2)
        resume = subprocess.Popen([sys.executable, "-m", "pdtm_ros.cli", "rig", "--resume", str(out),
                                   "--timeout", "240"], cwd=ROOT, env=ros_env, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 240
        while resume.poll() is None and time.monotonic() < deadline:
            _operate(out, ros_env, operator)
            time.sleep(1.0)
        _out, err = resume.communicate(timeout=60)
        assert resume.returncode == 0, err
        result = _resumed_result(out, proc, killed_after)
    finally:
        for p in (proc, resume):
            if p is not None and p.poll() is None:
                p.kill()
                p.communicate()
    print("operator:", operator)
    resets = [line for line in operator if "interlock reset" in line]
    # the AC held the lab of the dead PDTC (nothing resumed by itself): the step in progress at the crash ended
    # and was verified, then the AC's command watchdog tripped (its watchdogs outlast a stall of the machine:
    # conftest.stall_tolerant); the restarted PDTC integrates that verified sample
    assert resets and "(was: command late" in resets[0], operator
    assert int(result["node_reports"]["pdtc"]["end samples from the AC's verdict"]) >= 1


def test_resume_refuses_without_a_running_rig(tmp_path, ros_env):
    res = pdtm("rig", "--resume", tmp_path, env=ros_env, timeout=60)
    assert res.returncode == 2 and "no `pdtm rig` is running" in res.stderr, res.stderr


def test_pdtc_resume_refuses_the_ideal_ac_and_a_foreign_checkpoint(tmp_path, ros_env):
    """The PDTC node itself, started with pdtc.resume: one clear line and exit 2."""
    import subprocess
    import sys

    cfg = load_config(CONFIG)
    ck = tmp_path / "ck.json"
    checkpoint.write(ck, "not this test", step=1)
    for ac, needle in (("ideal", "needs the realistic AC"), ("realistic", "another test")):
        c = cfg.with_overrides(ac_mode=ac)
        c = c.replace(pdtc={"checkpoint": str(ck)})
        params = tmp_path / f"{ac}.yaml"
        c = c.replace(pdtc={"resume": True})
        params.write_text(c.to_params_yaml())
        res = subprocess.run([sys.executable, "-m", "pdtm_ros.nodes.pdtc", "--ros-args", "--params-file",
                              str(params)], env=ros_env, capture_output=True, text=True, timeout=120)
        assert res.returncode == 2 and needle in res.stdout + res.stderr, res.stdout + res.stderr
