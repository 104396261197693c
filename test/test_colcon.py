"""The package as ROS 2 users get it: `colcon build`, then `ros2 run pdtm_ros <node> --ros-args --params-file ...`.

The build runs once per module, in a throw-away workspace holding a copy of
what an ament_python build needs (package.xml, setup.py, setup.cfg,
resource/, pdtm_ros/, config/).  The nodes are then started from the install
tree exactly where `ros2 run` finds them (``install/pdtm_ros/lib/pdtm_ros``),
with the venv's interpreter: the scripts' shebang is whatever python ran
colcon, and rclpy/numpy come from the venv's site-packages.

The venv also holds an editable install of /work/main, which would quietly
supply any module the colcon install lacks; the import-origin test below makes
sure the nodes really run from ``install/``.
"""
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from conftest import ROOT

# rclpy (imported here to query the node's parameters) pulls in lark, which imports deprecated sre_* modules
pytestmark = pytest.mark.filterwarnings("ignore:module 'sre_:DeprecationWarning")

PACKAGE = "pdtm_ros"
NODES = ["pdtc", "actuator_controller", "hydraulic_actuators", "building", "recorder", "hardware_bridge",
         "site_server", "lab_container"]
EXECUTABLES = NODES + ["pdtm", "lab_device"]
CONFIG_NAME = "two_story_qhyst.yaml"
BUILD_INPUTS = ["package.xml", "setup.py", "setup.cfg", "resource", PACKAGE, "config"]
COLCON = Path(sys.executable).parent / "colcon"
BUILD_TIMEOUT = 180
SITE = f"lib/python{sys.version_info.major}.{sys.version_info.minor}/site-packages"
# Hang guards, not timing (the machine's speed is a bench figure): a node that has not done what is awaited
# by then is stuck.
STARTUP_DEADLINE_S = 120.0  # answer a parameter query, say it waits for its peers
SIGINT_EXIT_S = 60.0
BAD_EXIT_S = 120.0


def _log_tail(ws: Path) -> str:
    log = ws / "log" / "latest_build" / PACKAGE / "stdout_stderr.log"
    return log.read_text(errors="replace")[-8000:] if log.exists() else f"(no {log})"


@pytest.fixture(scope="module")
def colcon_ws(tmp_path_factory):
    """A colcon workspace with pdtm_ros built into ws/install (built once for the module)."""
    if not COLCON.exists():
        pytest.skip(f"colcon is not installed next to {sys.executable} (pip install colcon-common-extensions)")
    ws = tmp_path_factory.mktemp("colcon") / "ws"
    src = ws / "src" / PACKAGE
    src.mkdir(parents=True)
    junk = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in BUILD_INPUTS:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=junk)
        else:
            shutil.copy2(ROOT / name, src / name)
    env = dict(os.environ)
    env["COLCON_HOME"] = str(ws.parent / "colcon_home")  # no user defaults.yaml / mixins
    try:
        proc = subprocess.run([str(COLCON), "build", "--base-paths", "src"], cwd=ws, env=env,
                              capture_output=True, text=True, timeout=BUILD_TIMEOUT)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"colcon build did not finish within {BUILD_TIMEOUT} s:\n{exc.stdout}\n{exc.stderr}\n"
                    f"{_log_tail(ws)}")
    assert proc.returncode == 0, (f"colcon build failed ({proc.returncode}):\n--- stdout\n{proc.stdout}\n"
                                  f"--- stderr\n{proc.stderr}\n--- {PACKAGE} log\n{_log_tail(ws)}")
    return ws


@pytest.fixture(scope="module")
def prefix(colcon_ws) -> Path:
    return colcon_ws / "install" / PACKAGE


@pytest.fixture
def node_env(ros_env, prefix):
    """What `source install/setup.bash` gives `ros2 run`: the install first on PYTHONPATH and the ament
    prefix path; plus ros_env's localhost-only DDS in a domain of its own."""
    env = dict(ros_env)
    env["PYTHONPATH"] = os.pathsep.join([str(prefix / SITE)] + [p for p in [env.get("PYTHONPATH")] if p])
    env["AMENT_PREFIX_PATH"] = os.pathsep.join([str(prefix)] + [p for p in [env.get("AMENT_PREFIX_PATH")] if p])
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["RCUTILS_COLORIZED_OUTPUT"] = "0"
    return env


def test_install_has_the_ament_layout(prefix):
    share = prefix / "share"
    assert (share / "ament_index" / "resource_index" / "packages" / PACKAGE).is_file()
    assert (share / PACKAGE / "package.xml").is_file()
    assert (share / PACKAGE / "config" / CONFIG_NAME).is_file()
    assert (prefix / SITE / PACKAGE / "fastdds_localhost.xml").is_file(), "package_data not installed"
    for exe in EXECUTABLES:
        path = prefix / "lib" / PACKAGE / exe
        assert path.is_file(), f"{path} missing; installed: {sorted(p.name for p in path.parent.glob('*'))}"
        assert os.access(path, os.X_OK), f"{path} is not executable"


def test_ros2_run_finds_every_node(prefix, monkeypatch):
    """`ros2 run pdtm_ros <node>` = ament index prefix of the package + lib/pdtm_ros/<node>."""
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    monkeypatch.setenv("AMENT_PREFIX_PATH", str(prefix))
    assert Path(get_package_prefix(PACKAGE)) == prefix
    assert (Path(get_package_share_directory(PACKAGE)) / "config" / CONFIG_NAME).is_file()
    lib = Path(get_package_prefix(PACKAGE)) / "lib" / PACKAGE
    found = sorted(p.name for p in lib.iterdir() if p.is_file() and os.access(p, os.X_OK))
    assert set(EXECUTABLES) <= set(found), found


def test_nodes_run_from_the_install(prefix, node_env):
    """Every node module is installed, and the node environment imports it from install/, not from the
    editable checkout (which would hide a module missing from the colcon install)."""
    site = prefix / SITE
    missing = [n for n in NODES if not (site / PACKAGE / "nodes" / f"{n}.py").is_file()]
    assert not missing, (f"not installed by colcon: {[f'{PACKAGE}.nodes.{n}' for n in missing]} "
                         f"(installed: {sorted({str(p.parent.relative_to(site)) for p in site.rglob('*.py')})}; "
                         "a package directory without __init__.py is skipped by find_packages)")
    code = ("import importlib, sys\n"
            f"for n in {NODES!r}:\n"
            f"    print(importlib.import_module('{PACKAGE}.nodes.' + n).__file__)\n")
    proc = subprocess.run([sys.executable, "-c", code], env=node_env, capture_output=True, text=True,
                          timeout=120, cwd=prefix)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    files = proc.stdout.split()
    assert len(files) == len(NODES), proc.stdout
    outside = [f for f in files if not Path(f).resolve().is_relative_to(site.resolve())]
    assert not outside, f"node modules imported from outside the colcon install: {outside}"


def _start(prefix: Path, env: dict, params: Path, out: Path) -> subprocess.Popen:
    exe = prefix / "lib" / PACKAGE / "actuator_controller"
    with open(out, "wb") as fh:
        return subprocess.Popen([sys.executable, str(exe), "--ros-args", "--params-file", str(params)],
                                stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                cwd=out.parent, start_new_session=True)


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(timeout=10)


def _get_parameters(domain: int, node: str, names: list[str], deadline: float, alive):
    """Values of ``names`` from the node's parameter service; None if it does not answer before ``deadline``
    or ``alive()`` turns false."""
    import rclpy
    from rcl_interfaces.srv import GetParameters
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import parameter_value_to_python

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    try:
        probe = rclpy.create_node("test_colcon_probe", context=ctx, start_parameter_services=False)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(probe)
        client = probe.create_client(GetParameters, f"/{node}/get_parameters")
        while time.monotonic() < deadline and alive():
            if client.wait_for_service(timeout_sec=0.5):
                fut = client.call_async(GetParameters.Request(names=names))
                ex.spin_until_future_complete(fut, timeout_sec=max(deadline - time.monotonic(), 0.1))
                if fut.done() and fut.result() is not None:
                    return [parameter_value_to_python(v) for v in fut.result().values]
        return None
    finally:
        ctx.try_shutdown()


def _bad_output(text: str) -> list[str]:
    low = text.lower()
    return [w for w in ("traceback", "error:", "[error]") if w in low]


def test_actuator_controller_starts_from_the_install(prefix, node_env, tmp_path):
    params = prefix / "share" / PACKAGE / "config" / CONFIG_NAME
    ac = yaml.safe_load(params.read_text())["actuator_controller"]["ros__parameters"]
    out = tmp_path / "actuator_controller.log"
    t0 = time.monotonic()
    proc = _start(prefix, node_env, params, out)
    try:
        # it answers on its parameter service once it has validated them and waits for its peers
        got = _get_parameters(int(node_env["ROS_DOMAIN_ID"]), "actuator_controller", ["gd", "gf", "kh"],
                              t0 + STARTUP_DEADLINE_S, lambda: proc.poll() is None)
        log = out.read_text(errors="replace")
        assert proc.poll() is None, f"actuator_controller exited with {proc.returncode}:\n{log}"
        assert got is not None, f"actuator_controller did not answer a parameter query:\n{log}"
        assert [list(v) for v in got] == [ac["gd"], ac["gf"], ac["kh"]], got
        while "waiting for peers: " not in out.read_text(errors="replace"):  # it keeps waiting, and says so
            assert proc.poll() is None, f"actuator_controller exited with {proc.returncode}:\n{out.read_text()}"
            assert time.monotonic() < t0 + STARTUP_DEADLINE_S, f"no 'waiting for peers' line:\n{out.read_text()}"
            time.sleep(0.2)
        assert proc.poll() is None
        log = out.read_text(errors="replace")
        assert not _bad_output(log), log
        proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=SIGINT_EXIT_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"actuator_controller still running {SIGINT_EXIT_S} s after SIGINT:\n{out.read_text()}")
        log = out.read_text(errors="replace")
        assert code == 0, f"exit code {code} after SIGINT:\n{log}"
        assert not _bad_output(log), log
    finally:
        _kill(proc)


def test_actuator_controller_refuses_condition_5(prefix, node_env, tmp_path):
    """Gd larger than Kh*Gf violates condition (5) Kh Gf > Gd > 0: the AC exits by itself, saying why."""
    cfg = yaml.safe_load((prefix / "share" / PACKAGE / "config" / CONFIG_NAME).read_text())
    ac = dict(cfg["actuator_controller"]["ros__parameters"])
    ac["gd"] = [2.0 * ac["kh"][0] * ac["gf"][0]] + list(ac["gd"][1:])  # floor 1: Gd = 2 Kh Gf
    params = tmp_path / "bad_gains.yaml"
    params.write_text(yaml.safe_dump({"/**": cfg["/**"], "actuator_controller": {"ros__parameters": ac}}))
    out = tmp_path / "actuator_controller.log"
    proc = _start(prefix, node_env, params, out)
    try:
        try:
            code = proc.wait(timeout=BAD_EXIT_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"actuator_controller with Gd > Kh*Gf still running after {BAD_EXIT_S} s:\n"
                        f"{out.read_text()}")
        log = out.read_text(errors="replace")
        assert code == 2, f"exit code {code} (a bad parameter: exit 2, docs/hardware.md):\n{log}"
        assert "condition (5)" in log, log
        assert "floor 1" in log, log
    finally:
        _kill(proc)


def test_lab_container_hosts_the_plant_from_the_install(prefix, node_env, tmp_path):
    """`ros2 run pdtm_ros lab_container --nodes building,hydraulic_actuators --ros-args --params-file ...`:
    one process, two nodes, each with its own name and parameters; SIGINT stops both, exit code 0."""
    params = prefix / "share" / PACKAGE / "config" / CONFIG_NAME
    doc = yaml.safe_load(params.read_text())
    exe = prefix / "lib" / PACKAGE / "lab_container"
    out = tmp_path / "lab_container.log"
    t0 = time.monotonic()
    with open(out, "wb") as fh:
        proc = subprocess.Popen([sys.executable, str(exe), "--nodes", "building,hydraulic_actuators", "--ros-args",
                                 "--params-file", str(params)], stdout=fh, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=node_env, cwd=tmp_path, start_new_session=True)
    try:
        domain = int(node_env["ROS_DOMAIN_ID"])
        alive = lambda: proc.poll() is None  # noqa: E731
        # (its nodes are built one after the other before the executor spins: twice a node's start-up)
        got_b = _get_parameters(domain, "building", ["mass", "story_stiffness"], t0 + 2 * STARTUP_DEADLINE_S, alive)
        got_h = _get_parameters(domain, "hydraulic_actuators", ["kh", "kq"], t0 + 2 * STARTUP_DEADLINE_S, alive)
        log = out.read_text(errors="replace")
        assert proc.poll() is None, f"lab_container exited with {proc.returncode}:\n{log}"
        b, h = doc["building"]["ros__parameters"], doc["hydraulic_actuators"]["ros__parameters"]
        assert got_b is not None and [list(v) for v in got_b] == [b["mass"], b["story_stiffness"]], (got_b, log)
        assert got_h is not None and [list(v) for v in got_h] == [h["kh"], h["kq"]], (got_h, log)
        assert not _bad_output(log), log
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=SIGINT_EXIT_S)
        log = out.read_text(errors="replace")
        assert code == 0, f"exit code {code} after SIGINT:\n{log}"
        assert "[building]" in log and "[hydraulic_actuators]" in log, log
        assert not _bad_output(log), log
    finally:
        _kill(proc)


def test_lab_container_refuses_an_unknown_node(prefix, node_env):
    proc = subprocess.run([sys.executable, str(prefix / "lib" / PACKAGE / "lab_container"), "--nodes", "building,oven",
                           "--ros-args"], env=node_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "lab_container: error: --nodes" in proc.stderr and "oven" in proc.stderr, proc.stderr
