"""Managed (lifecycle) nodes (docs/lifecycle-design.md): a lab node driven from outside by the standard
lifecycle services, as `pdtm lifecycle` and a lab driver drive it, and a rig the launcher brings up and down
by them (launch/bringup.py).

* a node whose gains break eq. (5) refuses configure, says why, and stays unconfigured (its own process);
* activate without the operator token is refused, changes nothing and is counted;
* cleanup: refused without the token (counted); with it the node releases what configure made and is
  unconfigured, and a new configure reads the parameters as they are now (one set meanwhile);
* the recorder cleaned up closes its bag as aborted and is configured again only into a new directory;
* an inactive plant publishes nothing on its servo streams (lifecycle publishers), an active one does;
* `pdtm lifecycle` against a run or a node that is not there: one line, exit 2;
* the launcher's bring-up (configure all, then activate in the lab's order) and tear-down (shutdown in the
  reverse order) of a sim-clock rig: the reference run's numbers, bit for bit; and with the AC and the PDTC
  cleaned up and configured again before the activations (the plant's container refuses its cleanup), bit
  for bit too;
* a rig whose AC's gains break (5): the AC refuses configure, the rig does not start (exit 2, the reason, no
  completed bag, nothing activated);
* deactivate mid-test (the PDTC, then the AC) holds the specimen, cleanup of the held AC is refused,
  activate resumes: bit for bit the uninterrupted run;
* the cleaned-up-and-configured-again rig and the deactivated one on both servo paths (``--servo python`` and
  ``compiled``: the AC's compiled loop is built at configure, released by cleanup, and holds while inactive).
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

from conftest import (CONFIG, OPERATOR_RUN, ROOT, SHORT, batch_scenario, batch_scenario_per_servo_path, pdtm,
                      per_servo_path, project_processes, start_rig, wait_for_tick0)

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
        client_node, executor = _standard_transition(ctx, Transition.TRANSITION_ACTIVATE)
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


def _standard_transition(ctx, transition_id: int):
    """The AC asked for transition ``transition_id`` by a standard client (as `ros2 lifecycle set`: the
    transition by id, no token) in context ``ctx``, which refuses it: (the client's node, its executor)."""
    import rclpy
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState
    from rclpy.executors import SingleThreadedExecutor

    client_node = rclpy.create_node("lifecycle_probe", context=ctx, start_parameter_services=False)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(client_node)
    client = client_node.create_client(ChangeState, f"/{AC}/change_state")
    assert client.wait_for_service(timeout_sec=60.0)
    future = client.call_async(ChangeState.Request(transition=Transition(id=transition_id)))
    executor.spin_until_future_complete(future, timeout_sec=60.0)
    assert future.done() and future.result().success is False
    return client_node, executor


def _set_parameter(ctx_node, executor, node: str, name: str, values: list[float]) -> None:
    """``node``'s parameter ``name`` (a double array) set to ``values`` by its standard parameter service,
    as `ros2 param set` does."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    client = ctx_node.create_client(SetParameters, f"/{node}/set_parameters")
    assert client.wait_for_service(timeout_sec=60.0)
    future = client.call_async(SetParameters.Request(parameters=[
        Parameter(name, Parameter.Type.DOUBLE_ARRAY, values).to_parameter_msg()]))
    executor.spin_until_future_complete(future, timeout_sec=60.0)
    assert future.done() and [r.successful for r in future.result().results] == [True], future.result()
    ctx_node.destroy_client(client)


def test_cleanup_needs_the_token_releases_and_a_new_configure_reads_the_parameters_as_they_are_now(tmp_path, ros_env):
    """An inactive AC: cleanup without the token is refused and counted; with it the AC is unconfigured; a
    force gain set meanwhile (by the standard parameter service) that breaks (5) makes the next configure
    refuse with the reason computed from it; the shipped gain set back, configure succeeds (what the first
    configure made was released: nothing is made twice, nothing refuses)."""
    import rclpy
    from lifecycle_msgs.msg import Transition

    run = _run_dir(tmp_path, ros_env)
    params = _params(tmp_path)
    gf = yaml.safe_load(params.read_text())[AC]["ros__parameters"]["gf"]
    proc = _start_node(tmp_path, ros_env, run, params)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
    try:
        got = _lifecycle(run, ros_env, AC, "configure")
        assert got.returncode == 0, got.stdout + got.stderr
        client_node, executor = _standard_transition(ctx, Transition.TRANSITION_CLEANUP)
        assert _diagnostics_of(client_node, executor, AC, "operator requests refused", "1")
        assert _lifecycle(run, ros_env, AC).stdout.strip() == f"pdtm lifecycle: {AC}: inactive"
        assert f"refused {AC} cleanup (#1): not authorized: the request carries no operator token" in \
            (tmp_path / f"{AC}.log").read_text()

        got = _lifecycle(run, ros_env, AC, "cleanup")
        assert got.returncode == 0 and got.stdout.strip() == f"pdtm lifecycle: {AC}: cleanup done; {AC} is " \
                                                             "unconfigured", got.stdout + got.stderr
        _set_parameter(client_node, executor, AC, "gf", [GF_BAD, *gf[1:]])
        got = _lifecycle(run, ros_env, AC, "configure")
        assert got.returncode == 1, got.stdout + got.stderr
        line = got.stderr.strip()
        assert f"configure refused: {AC}.gd/gf: condition (5) Kh*Gf > Gd > 0 fails on floor 1 " \
               f"(Kh*Gf = {KH * GF_BAD:.4g} A/m, Gd = {GD:.4g} A/m)" in line, line
        assert line.endswith(f"{AC} is unconfigured"), line
        _set_parameter(client_node, executor, AC, "gf", gf)
        got = _lifecycle(run, ros_env, AC, "configure")
        assert got.returncode == 0 and got.stdout.strip() == f"pdtm lifecycle: {AC}: configure done; {AC} is " \
                                                             "inactive", got.stdout + got.stderr
        assert proc.poll() is None
    finally:
        ctx.try_shutdown()
        _shut_down(proc, run, ros_env)


def test_a_recorder_cleaned_up_closes_its_bag_as_aborted_and_needs_a_new_directory(tmp_path):
    """In process: the recorder configured (its bag opened), cleaned up: the bag is closed as aborted (never
    complete); configured again into the same directory it refuses, with what to do; its output set to a new
    directory, it configures, and a second bag is opened there."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from pdtm_ros.io.bag import custom_data
    from pdtm_ros.nodes.recorder import RecorderNode
    from pdtm_ros.params.config import load_config

    first, second = tmp_path / "bag", tmp_path / "bag-2"
    cfg = load_config(CONFIG).with_overrides(clock_mode="sim", record=True).replace(recorder={"output": str(first)})
    params = tmp_path / "params.yaml"
    params.write_text(cfg.to_params_yaml())
    rclpy.init(args=["--ros-args", "--params-file", str(params)])
    try:
        node = RecorderNode()  # (self-driven: configured when made)
        assert node.state_label() == "inactive" and first.is_dir()
        node.trigger_cleanup()
        assert node.state_label() == "unconfigured"
        data = custom_data(first)
        assert data["pdtm.status"] == "aborted", data
        assert "recorder stopped by its cleanup (lifecycle), before the test started" in data["pdtm.reason"], data
        node.trigger_configure()
        assert node.state_label() == "unconfigured"
        assert node.refusal == (f"configure refused: recorder.output: {first} exists already, and a bag is never "
                                "overwritten (a bag a cleanup closed stays there, aborted); set the recorder's "
                                "output parameter to a new directory (ros2 param set /recorder output DIR) and "
                                "configure it again"), node.refusal
        node.set_parameters([Parameter("output", value=str(second))])
        node.trigger_configure()
        assert node.state_label() == "inactive" and second.is_dir() and node.bag.path == second
        executor = SingleThreadedExecutor()  # its usual stop, as the spin loop gives it (runner._spin)
        executor.add_node(node)
        node.executor_ = executor
        node.trigger_shutdown()
        node.shutdown()
        assert custom_data(second)["pdtm.status"] == "aborted"  # (stopped before any test)
        node.destroy_node()
    finally:
        rclpy.shutdown()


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


@batch_scenario("lifecycle-drive", cost=1.0)
def _the_launcher_brings_a_sim_rig_up_and_down(tmp_path, ros_env) -> Path:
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
    assert project_processes(str(out)) == []
    return out


@pytest.mark.batch_runs("lifecycle-drive")
def test_the_launcher_brings_a_sim_rig_up_and_down_by_the_lifecycle_services_bit_for_bit(batch_runs, reference):
    """The scenario above (in the session's batch): the rig driven through configure, activate and shutdown
    gives the reference run's history exactly."""
    _bit_for_bit(batch_runs["lifecycle-drive"], reference(SHORT, "realistic")[2])


RIG_CYCLED = """import json, sys
from pathlib import Path
from pdtm_ros.launch import rig
from pdtm_ros.launch.bringup import LabDrive
from pdtm_ros.params.config import load_config


class CycledDrive(LabDrive):
    # the lab's bring-up, with a cleanup of the plant's building asked once every node is configured (its
    # answer kept in argv[3]), and the AC and the PDTC cleaned up and configured again before the activations
    def bring_up(self):
        for node in self.nodes:
            self.transition(node, "configure", "inactive")
        answer = self.op.lifecycle("building", "cleanup", self.token, self.gone("building"))
        Path(sys.argv[3]).write_text(json.dumps(answer))
        for node in ("actuator_controller", "pdtc"):
            self.transition(node, "cleanup", "unconfigured")
            self.transition(node, "configure", "inactive")
        for node in self.nodes:
            self.transition(node, "activate", "active")


rig.LabDrive = CycledDrive
cfg = load_config(sys.argv[1]).replace(pdtc={"motion.duration": float(sys.argv[4])})
code, result = rig.run_rig(rig.RigSpec(cfg, Path(sys.argv[2]), quiet=True, timeout=570, servo=sys.argv[5]))
raise SystemExit(code)
"""


@batch_scenario_per_servo_path("lifecycle-cycled", cost=1.0)
def _a_rig_whose_ac_and_pdtc_were_cleaned_up_and_configured_again(tmp_path, ros_env, servo) -> Path:
    from pdtm_ros.io.bag import custom_data

    out, answer = tmp_path / "cycled", tmp_path / "building-cleanup.json"
    got = subprocess.run([sys.executable, "-c", RIG_CYCLED, str(CONFIG), str(out), str(answer), SHORT, servo],
                         env=ros_env, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert got.returncode == 0, got.stdout + got.stderr
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "completed" and custom_data(out / "bag")["pdtm.status"] == "completed"
    cycled = [[n, t, s] for n in (AC, "pdtc") for t, s in (("cleanup", "unconfigured"), ("configure", "inactive"))]
    assert result["lifecycle"] == CONFIGURED + cycled + ACTIVATED + SHUT_DOWN
    ok, line = json.loads(answer.read_text())
    built = "the direct hand-off between its nodes" + (" and the compiled plant loop" if servo == "compiled" else "")
    assert not ok and line == (f"building: cleanup refused: building runs in a container that built {built} on "
                               "its nodes' endpoints when the last of them was "
                               "configured, which cleanup does not undo; to configure building anew, shut the "
                               "container's nodes down (pdtm lifecycle RUN building shutdown) and start them "
                               "again, or run it in a process of its own (pdtm rig --compose none); building is "
                               "inactive"), line
    for node in (AC, "pdtc"):
        log = (out / "logs" / f"{node}.log").read_text()
        assert "cleaned up: what configure made is released; the node is unconfigured" in log, node
    assert project_processes(str(out)) == []
    return out


@pytest.mark.batch_runs(*per_servo_path("lifecycle-cycled"))
@pytest.mark.parametrize("job", per_servo_path("lifecycle-cycled"))
def test_a_rig_whose_ac_and_pdtc_were_cleaned_up_and_configured_again_runs_bit_for_bit(batch_runs, reference, job):
    """The launcher's library call with its bring-up changed (the scenario above, in the session's batch):
    every node configured, the AC and the PDTC cleaned up and configured again, then the activations: the
    test runs to its end and gives the reference run's history exactly.  The plant's container (the default
    --compose plant) refuses the cleanup of its building, with what to do: it linked its nodes' direct
    hand-off when the last of them was configured.  On the compiled servo path the AC's loop, built at its
    configure, is released by its cleanup and built anew by the second configure."""
    _bit_for_bit(batch_runs[job], reference(SHORT, "realistic")[2])


RIG_OF = """import json, sys
from pathlib import Path
from pdtm_ros.launch.rig import RigSpec, run_rig
from pdtm_ros.params.config import load_config
cfg = load_config(sys.argv[1]).replace(actuator_controller={"gf": json.loads(sys.argv[3])},
                                       pdtc={"motion.duration": float(sys.argv[4])})
code, result = run_rig(RigSpec(cfg, Path(sys.argv[2]), quiet=True, timeout=570))
raise SystemExit(code)
"""


@batch_scenario("lifecycle-refused", cost=0.5)
def _a_rig_whose_ac_breaks_condition_5_does_not_start(tmp_path, ros_env) -> None:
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


@pytest.mark.batch_runs("lifecycle-refused")
def test_a_rig_whose_ac_breaks_condition_5_does_not_start(batch_runs):
    """The launcher's library call (pdtm rig refuses (5) before it starts anything; a lab's driver may not): the
    AC refuses its configure, the launcher stops there and says why, exit 2; the bag, opened by the configured
    recorder, is closed as aborted; no node was activated (the scenario above, in the session's batch)."""
    batch_runs["lifecycle-refused"]


@batch_scenario_per_servo_path("lifecycle-held", cost=2.0)
def _deactivate_mid_test_holds_the_specimen_and_activate_resumes(tmp_path, ros_env, servo) -> None:
    from pdtm_ros.params.config import load_config
    from pdtm_ros.records.history import history_from_bag

    out = tmp_path / "held"
    proc = start_rig(out, ros_env, OPERATOR_RUN, timeout=840, servo=servo)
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
        got = _lifecycle(out, ros_env, AC, "cleanup")  # the held AC holds the specimen: not released
        assert got.returncode == 1 and f"cleanup refused: the test has started on {AC} (it was activated)" in \
            got.stderr and got.stderr.strip().endswith(f"{AC} is inactive"), got.stdout + got.stderr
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


@pytest.mark.batch_runs(*per_servo_path("lifecycle-held"))
@pytest.mark.parametrize("job", per_servo_path("lifecycle-held"))
def test_deactivate_mid_test_holds_the_specimen_and_activate_resumes_bit_for_bit(batch_runs, job):
    """The PDTC deactivated holds after the step in progress, the AC deactivated holds the specimen at that
    step's target (the displacement measured there within the interlock's tracking limit of it); the
    operator's resume cannot undo the PDTC's hold; activate (the AC, then the PDTC) resumes, and the test ends
    as the uninterrupted run, bit for bit (the scenario above, in the session's batch); on both servo paths,
    the compiled AC's loop holding while its node is inactive."""
    batch_runs[job]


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


def test_an_inactive_plant_publishes_nothing_on_its_servo_streams(tmp_path, ros_env):
    """The plant's servo streams are lifecycle publishers.  In process: the building and hydraulic_actuators
    configured (inactive), linked as their container links them; a reader in another DDS participant matched
    to every stream.  Inactive, their per-tick publishing of tick 0 (what their servo loop calls) puts nothing
    on the wire, hands nothing to the sibling and counts nothing; activated, ticks 0 and 1 publish one message
    each on every stream, stamped on the servo grid (tick k at k / servo rate).  The streams are reliable and
    in order per writer, so a message of the inactive tick would have come before the active ones."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from pdtm_ros.interfaces import T_CLOCK, T_DAQ, T_FORCE, T_POSITION, T_TRUE_STATE
    from pdtm_ros.io.bag import stamp_ns
    from pdtm_ros.nodes.building import BuildingNode
    from pdtm_ros.nodes.hydraulic_actuators import HydraulicActuatorsNode
    from pdtm_ros.ros.intra_process import LocalDelivery
    from pdtm_ros.ros.qos import servo_qos

    params = _params(tmp_path)
    rate = yaml.safe_load(params.read_text())["/**"]["ros__parameters"]["servo_rate_hz"]

    def tick(k: int) -> int:
        return round(k * 1e9 / rate)

    rclpy.init(args=["--ros-args", "--params-file", str(params)])
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
    try:
        building, actuators = BuildingNode(), HydraulicActuatorsNode()  # (self-driven: configured when made)
        assert [node.state_label() for node in (building, actuators)] == ["inactive", "inactive"]
        delivery = LocalDelivery(SingleThreadedExecutor())
        delivery.link([building, actuators])  # the container's direct hand-off (runner.assemble)
        pubs = {T_POSITION: building.pub_pos, T_DAQ: building.pub_daq, T_TRUE_STATE: building.pub_true,
                T_CLOCK: building.pub_clock, T_FORCE: actuators.pub}
        probe = rclpy.create_node("servo_probe", context=ctx, start_parameter_services=False)
        got = {topic: [] for topic in pubs}
        subs = {topic: probe.create_subscription(Clock if topic == T_CLOCK else JointState, topic,
                                                 lambda data, t=topic: got[t].append(stamp_ns(bytes(data))),
                                                 servo_qos(True), raw=True) for topic in pubs}
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(probe)

        def matched() -> bool:  # every stream's writer matched to every reader the graph shows, the probe's too
            for topic, pub in pubs.items():
                readers = building.get_subscriptions_info_by_topic(topic)
                if subs[topic].get_publisher_count() < 1 or "servo_probe" not in {r.node_name for r in readers} \
                        or pub.get_subscription_count() < len(readers):
                    return False
            return True

        deadline = time.monotonic() + 60.0
        while not matched():
            assert time.monotonic() < deadline, "the probe never matched the plant's servo streams"
            executor.spin_once(timeout_sec=0.05)

        def publish_tick(k: int) -> None:
            """The plant's tick k, as its servo loop publishes it (sim lockstep): the building's x_{k+1}
            (stamped tick k+1), DAQ sample k, true state and /clock; the actuators' force at x_{k+1}, from the
            AC's current of DAQ sample k-1 (none at tick 0: zero current)."""
            building.k = k
            building.publish_tick()
            if k > 0:
                actuators.on_current(actuators.current_wire.encode(tick(k - 1), effort=np.zeros(building.n)))
            actuators.on_position(actuators.position_wire.encode(tick(k + 1), position=building.specimen.x))

        publish_tick(0)
        assert not delivery.queue  # nothing handed to the sibling
        assert building.published == {} and actuators.published == {}  # nothing counted
        for node in (building, actuators):
            node.trigger_activate()
            assert node.state_label() == "active"
        publish_tick(0)
        publish_tick(1)
        assert [sub.topic_name for sub, _msg in delivery.queue] == [T_POSITION, T_FORCE] * 2  # to the sibling
        want = {T_POSITION: [tick(1), tick(2)], T_DAQ: [tick(0), tick(1)], T_TRUE_STATE: [tick(0), tick(1)],
                T_CLOCK: [tick(0), tick(1)], T_FORCE: [tick(1), tick(2)]}
        deadline = time.monotonic() + 60.0
        while any(len(got[topic]) < len(stamps) for topic, stamps in want.items()):
            assert time.monotonic() < deadline, f"the active plant's messages did not all arrive: {got}"
            executor.spin_once(timeout_sec=0.05)
        assert got == want  # (a message of the inactive tick 0 would have come first: a stamp twice)
        assert building.published == {T_POSITION: 2, T_DAQ: 2, T_TRUE_STATE: 2, T_CLOCK: 2}
        assert actuators.published == {T_FORCE: 2}
        for node in (building, actuators, probe):
            node.destroy_node()
    finally:
        ctx.try_shutdown()
        rclpy.shutdown()
