"""Managed (lifecycle) nodes (docs/lifecycle-design.md): a lab node driven from outside by the standard
lifecycle services, as `pdtm lifecycle` and a lab driver drive it.

* a node whose gains break eq. (5) refuses configure, says why, and stays unconfigured (its own process);
* activate without the operator token is refused, changes nothing and is counted;
* `pdtm lifecycle` against a run or a node that is not there: one line, exit 2.
"""
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from conftest import CONFIG, ROOT, pdtm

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
