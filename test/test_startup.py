"""`pdtm simulate` loads only what it needs (issue 13): no matplotlib, rclpy or Dask, and scipy only as
numba's own import (numba looks for scipy's BLAS when its compiler target starts)."""
import subprocess
import sys

from conftest import CONFIG, ROOT


def _import_tree(stderr: str) -> list[tuple[int, str]]:
    """(depth, module) of `python -X importtime`, in its order (a module after everything it imported)."""
    out = []
    for ln in stderr.splitlines():
        if ln.startswith("import time:") and ln.count("|") == 2:
            name = ln.rsplit("|", 1)[-1]
            out.append(((len(name) - len(name.lstrip())) // 2, name.strip()))
    return out


def _importer(tree, i: int) -> int | None:
    """The index of the module that imported tree[i] (the next one listed at a smaller depth)."""
    depth = tree[i][0]
    return next((j for j in range(i + 1, len(tree)) if tree[j][0] < depth), None)


def test_simulate_imports_no_plotting_ros_or_dask_and_scipy_only_through_numba(tmp_path):
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "pdtm_ros.cli", "simulate", str(CONFIG),
                           "--duration", "0.2", "--out", str(tmp_path / "s"), "--quiet"], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    tree = _import_tree(proc.stderr)
    modules = [m for _, m in tree]
    assert "pdtm_ros.core.fused_servo" in modules  # the scan sees what the run imports
    unwanted = sorted(m for m in modules if m.split(".")[0] in ("matplotlib", "rclpy", "dask", "distributed"))
    assert not unwanted, unwanted
    for i, (_, name) in enumerate(tree):
        if name.split(".")[0] == "scipy":
            j = _importer(tree, i)
            while j is not None and tree[j][1].split(".")[0] == "scipy":
                j = _importer(tree, j)
            assert j is not None and tree[j][1].split(".")[0] == "numba", (name, j and tree[j][1])


def test_the_recorder_and_the_operators_commands_load_no_numba():
    """Only the nodes with compiled kernels (AC, PDTC, plant) pay for loading numba (~0.4 s of CPU each): not
    the recorder, which only stores bytes, nor `pdtm status | pause | estop`, which an operator wants at once."""
    code = ("import sys\n"
            "import pdtm_ros.nodes.recorder, pdtm_ros.launch.operator, pdtm_ros.ros.safety, pdtm_ros.cli\n"
            "from pdtm_ros.params.assembly import make_fault_plan\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'numba')[:3])\n"
            "import pdtm_ros.nodes.actuator_controller\n"
            "print('numba' in sys.modules)\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines() == ["[]", "True"]  # (the AC does load it: the check sees numba when it is there)


def test_the_nodes_logger_names_its_caller_and_keeps_rclpys_filters(tmp_path, ros_env):
    """ros/node_log.NodeLogger: rcutils gets the caller's function, file and line (not the logger's own),
    and a `once` call still logs once."""
    caller = tmp_path / "caller.py"
    caller.write_text("def tell(logger, k):\n"
                      "    logger.warning(f'tick {k} late')\n"
                      "\n"
                      "def tell_once(logger):\n"
                      "    logger.info('first only', once=True)\n")
    code = (f"import sys; sys.path.insert(0, {str(tmp_path)!r})\n"
            "import rclpy\n"
            "from caller import tell, tell_once\n"
            "from pdtm_ros.ros.node_log import NodeLogger\n"
            "rclpy.init()\n"
            "log = NodeLogger(rclpy.create_node('probe').get_logger().name)\n"
            "for k in range(3):\n"
            "    tell(log, k)\n"
            "    tell_once(log)\n"
            "log.debug('not shown')\n")
    env = {**ros_env, "RCUTILS_CONSOLE_OUTPUT_FORMAT":
           "{severity} {name} {function_name} {file_name}:{line_number} {message}"}
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                          env=env)
    assert proc.returncode == 0, proc.stderr
    lines = [ln for ln in (proc.stdout + proc.stderr).splitlines() if " probe " in ln]
    assert lines == [f"WARN probe tell {caller}:2 tick 0 late", f"INFO probe tell_once {caller}:5 first only",
                     f"WARN probe tell {caller}:2 tick 1 late", f"WARN probe tell {caller}:2 tick 2 late"], lines
