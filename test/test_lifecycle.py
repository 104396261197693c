"""Managed (lifecycle) nodes (docs/lifecycle-design.md): a lab node driven from outside by the standard
lifecycle services, as `pdtm lifecycle` and a lab driver drive it, and a rig the launcher brings up and down
by them (launch/bringup.py).

* a node whose gains break eq. (5) refuses configure, says why, and stays unconfigured (its own process);
* activate without the operator token is refused, changes nothing and is counted;
* `pdtm lifecycle` against a run or a node that is not there: one line, exit 2;
* the launcher's bring-up (configure all, then activate in the lab's order) and tear-down (shutdown in the
  reverse order) of a sim-clock rig: the reference run's numbers, bit for bit;
* a rig whose AC's gains break (5): the AC refuses configure, the rig does not start (exit 2, the reason, no
  completed bag, nothing activated);
* deactivate mid-test (the PDTC, then the AC) holds the specimen, activate resumes: bit for bit the
  uninterrupted run.
"""
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import CONFIG, OPERATOR_RUN, ROOT, SHORT, pdtm, project_processes, start_rig, wait_for_tick0

AC = "actuator_controller"
KH, GD, GF_BAD = 1.2e9, 30.0, 2.0e-8  # floor 1: Kh Gf = 24 A/m < Gd = 30 A/m, so (5) Kh Gf > Gd > 0 fails


def _params(tmp_path: Path, gf1: float | None = None) -> Path:
    """The shipped test's params file (sim clock, realistic AC), the AC's floor-1 force gain ``gf1`` if given."""
    from pdtm_ros.params.config import load_config

    cfg = load_config(CONFIG).with_overrides(clock_mode="sim", ac_mode="realistic", record=False, peer_timeout=60.0)
    doc = yaml.safe_load(cfg.to_params_yaml())
    ac = doc[AC]["ros__parameters"]
    assert ac["kh"][0] == KH and ac["gd"][0] == GD  # (the numbers the expected reason is computed from)
    if gf1 is not None:
        ac["gf"][0] = gf1
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def _run_dir(tmp_path: Path, env: dict, name: str = "run") -> Path:
    """What `pdtm rig` writes for the operator's commands: RUN/ros_domain_id and RUN/operator_token."""
    from pdtm_ros.launch.domain import write_domain
    from pdtm_ros.launch.operator import write_token

    run = tmp_path / name
    run.mkdir()
    write_domain(run, env["ROS_DOMAIN_ID"])
    write_token(run)
    return run


def _start_node(tmp_path: Path, env: dict, run: Path, params: Path) -> subprocess.Popen:
    """The AC alone in its process, driven from outside (PDTM_LIFECYCLE=external), with RUN's token."""
    from pdtm_ros.interfaces import LIFECYCLE_ENV, TOKEN_ENV, TOKEN_FILE

    env = {**env, LIFECYCLE_ENV: "external", TOKEN_ENV: str(run / TOKEN_FILE)}
    log = open(tmp_path / f"{AC}.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", f"pdtm_ros.nodes.{AC}", "--ros-args", "--params-file",
                             str(params)], env=env, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    log.close()
    return proc


def _lifecycle(run: Path, env: dict, *args) -> subprocess.CompletedProcess:
    return pdtm("lifecycle", run, *args, "--timeout", 60, env=env, timeout=180)


def _shut_down(proc: subprocess.Popen, run: Path, env: dict) -> None:
    """Shutdown by the standard service (no token needed): the node's usual stop, exit 0."""
    try:
        got = _lifecycle(run, env, AC, "shutdown")
        assert got.returncode == 0, got.stdout + got.stderr
        assert proc.wait(timeout=60) == 0
    finally:
        _stop(proc)


def _stop(proc: subprocess.Popen) -> None:
    """A process still running gets SIGINT (its usual stop), then SIGKILL."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_gains_that_break_condition_5_fail_configure_with_the_reason_and_stay_unconfigured(tmp_path, ros_env):
    run = _run_dir(tmp_path, ros_env)
    proc = _start_node(tmp_path, ros_env, run, _params(tmp_path, gf1=GF_BAD))
    try:
        assert _lifecycle(run, ros_env, AC).stdout.strip() == f"pdtm lifecycle: {AC}: unconfigured"
        got = _lifecycle(run, ros_env, AC, "configure")
        assert got.returncode == 1, got.stdout + got.stderr
        line = got.stderr.strip()
        assert len(line.splitlines()) == 1, line
        # the reason, computed here from the gains: floor 1, Kh Gf = 1.2e9 * 2e-8 = 24 A/m, Gd = 30 A/m
        assert f"configure refused: {AC}.gd/gf: condition (5) Kh*Gf > Gd > 0 fails on floor 1 " \
               f"(Kh*Gf = {KH * GF_BAD:.4g} A/m, Gd = {GD:.4g} A/m)" in line, line
        assert line.endswith(f"{AC} is unconfigured"), line
        assert _lifecycle(run, ros_env, AC).stdout.strip() == f"pdtm lifecycle: {AC}: unconfigured"
        assert proc.poll() is None  # refused, not dead: the rig does not start, the operator can read why
    finally:
        _shut_down(proc, run, ros_env)


def _diagnostics_of(ctx_node, executor, name: str, key: str, want: str, timeout: float = 60.0) -> bool:
    """True once a /diagnostics status of node ``name`` has ``key`` = ``want``."""
    from diagnostic_msgs.msg import DiagnosticArray

    from pdtm_ros.interfaces import T_DIAGNOSTICS
    from pdtm_ros.ros.qos import STEP_QOS

    seen = []
    sub = ctx_node.create_subscription(DiagnosticArray, T_DIAGNOSTICS, lambda m: seen.extend(
        {kv.key: kv.value for kv in st.values}.get(key) for st in m.status if st.name == name), STEP_QOS)
    deadline = time.monotonic() + timeout
    while want not in seen and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.1)
    ctx_node.destroy_subscription(sub)
    return want in seen


def test_activate_without_the_token_is_refused_and_counted(tmp_path, ros_env):
    import rclpy
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState
    from rclpy.executors import SingleThreadedExecutor

    run = _run_dir(tmp_path, ros_env)
    other = _run_dir(tmp_path, ros_env, "another-rig")  # the same domain, another rig's token
    proc = _start_node(tmp_path, ros_env, run, _params(tmp_path))
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
    try:
        got = _lifecycle(run, ros_env, AC, "configure")  # configure needs no token
        assert got.returncode == 0 and got.stdout.strip() == f"pdtm lifecycle: {AC}: configure done; {AC} is " \
                                                               "inactive", got.stdout + got.stderr
        # a standard client (as `ros2 lifecycle set`): the transition by id, no token
        client_node = rclpy.create_node("lifecycle_probe", context=ctx, start_parameter_services=False)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(client_node)
        client = client_node.create_client(ChangeState, f"/{AC}/change_state")
        assert client.wait_for_service(timeout_sec=60.0)
        future = client.call_async(ChangeState.Request(transition=Transition(id=Transition.TRANSITION_ACTIVATE)))
        executor.spin_until_future_complete(future, timeout_sec=60.0)
        assert future.done() and future.result().success is False
        assert _diagnostics_of(client_node, executor, AC, "operator requests refused", "1")
        # pdtm with another rig's token: refused, the reason in one line, counted
        wrong = _lifecycle(other, ros_env, AC, "activate")
        assert wrong.returncode == 1, wrong.stdout + wrong.stderr
        assert wrong.stderr.strip().endswith(f"{AC} is inactive"), wrong.stderr
        assert _diagnostics_of(client_node, executor, AC, "operator requests refused", "2")
        assert _lifecycle(run, ros_env, AC).stdout.strip() == f"pdtm lifecycle: {AC}: inactive"
        log = (tmp_path / f"{AC}.log").read_text()
        assert f"refused {AC} activate (#1): not authorized: the request carries no operator token" in log, log
        assert f"refused {AC} activate (#2): not authorized: the request's operator token is not this rig's" in log
    finally:
        ctx.try_shutdown()
        _shut_down(proc, run, ros_env)


@pytest.mark.parametrize("what", ["no-node", "no-run"])
def test_lifecycle_against_what_is_not_there_is_one_line_exit_2(tmp_path, ros_env, what):
    run = _run_dir(tmp_path, ros_env) if what == "no-node" else tmp_path / "never-ran"
    got = pdtm("lifecycle", run, "pdtc", "get", "--timeout", 2, env=ros_env, timeout=120)
    assert got.returncode == 2, got.stdout + got.stderr
    lines = got.stderr.strip().splitlines()
    assert len(lines) == 1 and not got.stdout, got.stdout + got.stderr
    if what == "no-node":
        assert lines[0].startswith("pdtm lifecycle: error: no node 'pdtc' answers /pdtc/get_state on "
                                   f"ROS_DOMAIN_ID {ros_env['ROS_DOMAIN_ID']}"), lines
    else:
        assert lines[0].startswith("pdtm: error:") and "never-ran" in lines[0] and "ros_domain_id" in lines[0], lines


# -- the launcher's drive --------------------------------------------------------------------------------------
HISTORY = ("d", "v", "a", "d_cmd", "x_meas", "f_meas", "x_true", "r_true", "t", "ag")
CONFIGURED = [[n, "configure", "inactive"] for n in ("recorder", "building", "hydraulic_actuators", AC, "pdtc")]
# the lab's order: the recorder before any servo loop, then the plant, the AC, the PDTC
ACTIVATED = [[n, "activate", "active"] for n in ("recorder", "building", "hydraulic_actuators", AC, "pdtc")]
# at the end, the reverse order: the PDTC has stopped by itself (test done); the plant's container (the default
# --compose plant) stops with hydraulic_actuators, the building with it; the recorder last
SHUT_DOWN = [[n, "shutdown", "finalized"] for n in (AC, "hydraulic_actuators", "recorder")]


def _bit_for_bit(out: Path, ref_dir: Path) -> None:
    """The rig's bag gives the reference run's history (pdtm simulate's history.npz) exactly: difference 0.0."""
    from pdtm_ros.records.history import history_from_bag

    hist = history_from_bag(out / "bag", 2, 1024.0)
    with np.load(ref_dir / "history.npz") as ref:
        assert len(hist.d) == len(ref["d"])
        for key in HISTORY:
            assert np.abs(getattr(hist, key) - ref[key]).max() == 0.0, key


def test_the_launcher_brings_a_sim_rig_up_and_down_by_the_lifecycle_services_bit_for_bit(tmp_path, ros_env, reference):
    from pdtm_ros.io.bag import custom_data

    out = tmp_path / "rig"
    got = pdtm("rig", CONFIG, "--duration", SHORT, "--clock", "sim", "--out", out, "--quiet", "--timeout", 570,
               env=ros_env, timeout=600)
    assert got.returncode == 0, got.stdout + got.stderr
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "completed" and custom_data(out / "bag")["pdtm.status"] == "completed"
    assert result["lifecycle"] == CONFIGURED + ACTIVATED + SHUT_DOWN
    for node in ("recorder", "building", "hydraulic_actuators", AC):  # each stopped by its shutdown transition
        assert "stopped: lifecycle shutdown from active" in (out / "logs" / f"{node}.log").read_text(), node
    _bit_for_bit(out, reference(SHORT, "realistic")[2])
    assert project_processes(str(out)) == []


RIG_OF = """import json, sys
from pathlib import Path
from pdtm_ros.launch.rig import RigSpec, run_rig
from pdtm_ros.params.config import load_config
cfg = load_config(sys.argv[1]).replace(actuator_controller={"gf": json.loads(sys.argv[3])},
                                       pdtc={"motion.duration": float(sys.argv[4])})
code, result = run_rig(RigSpec(cfg, Path(sys.argv[2]), quiet=True, timeout=570))
raise SystemExit(code)
"""


def test_a_rig_whose_ac_breaks_condition_5_does_not_start(tmp_path, ros_env):
    """The launcher's library call (pdtm rig refuses (5) before it starts anything; a lab's driver may not): the
    AC refuses its configure, the launcher stops there and says why, exit 2; the bag, opened by the configured
    recorder, is closed as aborted; no node was activated."""
    from pdtm_ros.io.bag import custom_data

    out = tmp_path / "refused"
    got = subprocess.run([sys.executable, "-c", RIG_OF, str(CONFIG), str(out), json.dumps([GF_BAD, 7.0e-8]), SHORT],
                         env=ros_env, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert got.returncode == 2, got.stdout + got.stderr
    result = json.loads((out / "result.json").read_text())
    why = (f"{AC}: configure refused: {AC}.gd/gf: condition (5) Kh*Gf > Gd > 0 fails on floor 1 "
           f"(Kh*Gf = {KH * GF_BAD:.4g} A/m, Gd = {GD:.4g} A/m)")
    assert result["status"] == "aborted" and why in result["reason"], result["reason"]
    assert len(result["reason"].splitlines()) == 1, result["reason"]
    assert result["lifecycle"] == CONFIGURED[:3] + [[AC, "configure", "refused"]]  # nothing further, nothing active
    assert custom_data(out / "bag")["pdtm.status"] == "aborted"
    assert project_processes(str(out)) == []


def test_deactivate_mid_test_holds_the_specimen_and_activate_resumes_bit_for_bit(tmp_path, ros_env):
    """The PDTC deactivated holds after the step in progress, the AC deactivated holds the specimen at that
    step's target (the displacement measured there within the interlock's tracking limit of it); the
    operator's resume cannot undo the PDTC's hold; activate (the AC, then the PDTC) resumes, and the test ends
    as the uninterrupted run, bit for bit."""
    from pdtm_ros.params.config import load_config
    from pdtm_ros.records.history import history_from_bag

    out = tmp_path / "held"
    proc = start_rig(out, ros_env, OPERATOR_RUN, timeout=840)
    try:
        wait_for_tick0(out, proc, timeout=600)
        got = _lifecycle(out, ros_env, "pdtc", "deactivate")
        assert got.returncode == 0 and got.stdout.strip() == "pdtm lifecycle: pdtc: deactivate done; pdtc is " \
                                                             "inactive", got.stdout + got.stderr
        got = _lifecycle(out, ros_env, AC, "deactivate")
        assert got.returncode == 0, got.stdout + got.stderr
        status = _status_until(out, ros_env, "pdtc: paused")
        assert "deactivated (lifecycle)" in status, status
        held = int(status.split("holding after step ")[1].split("/")[0])
        resumed = pdtm("resume", out, env=ros_env, timeout=120)
        assert resumed.returncode == 1 and "the PDTC is inactive" in resumed.stdout + resumed.stderr, \
            resumed.stdout + resumed.stderr
        states = _lifecycle(out, ros_env).stdout.strip().splitlines()
        assert f"pdtm lifecycle: {AC}: inactive" in states and "pdtm lifecycle: pdtc: inactive" in states, states
        assert "pdtm lifecycle: building: active" in states, states
        assert f"holding after step {held}/" in _status_until(out, ros_env, "pdtc: paused")  # no step meanwhile
        for node in (AC, "pdtc"):
            got = _lifecycle(out, ros_env, node, "activate")
            assert got.returncode == 0 and got.stdout.strip().endswith(f"{node} is active"), got.stdout + got.stderr
        stdout, stderr = proc.communicate(timeout=840)
    finally:
        _stop(proc)
    assert proc.returncode == 0, stdout + stderr
    ref = tmp_path / "reference"
    pdtm("simulate", CONFIG, "--duration", OPERATOR_RUN, "--out", ref, "--quiet", check=True)
    _bit_for_bit(out, ref)
    hist = history_from_bag(out / "bag", 2, 1024.0)
    steps = len(hist.d) - 1
    assert 0 < held < steps  # held mid-test
    limit = np.asarray(load_config(CONFIG).sections[AC]["limits.tracking_error"])
    assert np.all(np.abs(hist.x_meas[held] - hist.d_cmd[held]) <= limit)


def _status_until(run: Path, env: dict, needle: str, tries: int = 120) -> str:
    """`pdtm status` of the rig until it says ``needle`` (a hang guard of ``tries`` looks)."""
    for _ in range(tries):
        text = pdtm("status", run, env=env, timeout=120).stdout
        if needle in text:
            return text
    pytest.fail(f"{needle!r} never showed in pdtm status: {text}")


def test_a_failed_node_goes_through_error_processing_to_unconfigured_with_the_trip_cause(tmp_path, ros_env):
    """An active AC that tripped (an e-stop) and then failed (an error in its servo loop: abort) takes the
    standard way out: deactivate answers ERROR, ErrorProcessing, on_error, unconfigured; its /diagnostics
    says why, with the interlock's trip cause (in process, as the spin loop does it)."""
    import rclpy
    from std_msgs.msg import String

    from pdtm_ros.nodes.actuator_controller import ActuatorControllerNode

    rclpy.init(args=["--ros-args", "--params-file", str(_params(tmp_path))])
    try:
        node = ActuatorControllerNode()  # (self-driven: configured when made)
        reports = []
        node.diagnostics = lambda level, message, values: reports.append((level, message, values))
        node.trigger_activate()
        assert node.state_label() == "active"
        node.on_estop(String(data="operator at the rig"))
        node.abort("a servo loop error")
        node.error_processing()
        assert node.state_label() == "unconfigured" and not node.configured
        level, message, values = reports[-1]
        assert (level, message) == (2, "error processing: a servo loop error"), reports[-1]
        assert values["trip cause"] == "estop" and values["error"] == "a servo loop error", values
        node.destroy_node()
    finally:
        rclpy.shutdown()
