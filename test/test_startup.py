"""Each `pdtm` command loads only what it needs (issues 13 and 33): `pdtm simulate` no matplotlib, rclpy or
Dask, and scipy only as numba's own import (its version check; not scipy's linear algebra, which numba's
BLAS probe would load); `pdtm --help`, `pdtm check` and the ideal-AC reference run no numba at all (their
kernels run as plain Python, to the same bits), the ideal-AC run nothing of the servo loop and no tqdm (a run
that short shows no bar); `pdtm analyze` no ROS."""
import os
import subprocess
import sys

import numpy as np
import pytest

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
    """Only the nodes that run compiled kernels (AC, plant) pay for loading numba (~0.4 s of CPU each), when
    they load their kernels before tick 0: not the recorder, which only stores bytes, nor `pdtm status |
    pause | estop`, which an operator wants at once."""
    code = ("import sys\n"
            "import pdtm_ros.nodes.recorder, pdtm_ros.launch.operator, pdtm_ros.ros.safety, pdtm_ros.cli\n"
            "from pdtm_ros.params.assembly import make_fault_plan\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'numba')[:3])\n"
            "import pdtm_ros.nodes.actuator_controller\n"
            "from pdtm_ros.core.controller import ac_current\n"
            "ac_current.compiled\n"  # what the AC's warm-up does first
            "print('numba' in sys.modules)\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines() == ["[]", "True"]  # (the AC does load it: the check sees numba when it is there)


HEAVY = ("numba", "llvmlite", "scipy", "rclpy", "dask", "distributed", "matplotlib")


def _imported(*args) -> list[str]:
    """The modules `pdtm ARGS` imports (``python -X importtime``), in their order."""
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "pdtm_ros.cli", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return [m for _, m in _import_tree(proc.stderr)]


def _packages(modules: list[str], among) -> list[str]:
    return sorted({m.split(".")[0] for m in modules} & set(among))


@pytest.mark.parametrize("args,sign", [(("--help",), "pdtm_ros.params.config"),
                                       (("check", CONFIG), "pdtm_ros.core.loop_design")])
def test_help_and_check_load_no_numba_scipy_ros_dask_or_plotting(args, sign):
    modules = _imported(*args)
    assert sign in modules  # the scan sees what the command imports
    assert not _packages(modules, HEAVY), _packages(modules, HEAVY)


# what the realistic AC's servo loop and the rig need and the ideal run does not: the servo loop's parts, the topic
# tables, importlib.resources (the El Centro record is a file of an installed package)
SERVO_LOOP_ONLY = ("pdtm_ros.core.actuator", "pdtm_ros.core.controller", "pdtm_ros.core.plant",
                   "pdtm_ros.core.ac_sequencer", "pdtm_ros.core.faults", "pdtm_ros.core.fused_servo",
                   "pdtm_ros.interfaces", "importlib.resources")


@pytest.mark.parametrize("quiet", [("--quiet",), ()], ids=["quiet", "bar"])
def test_the_ideal_reference_run_loads_no_numba(tmp_path, quiet):
    """`pdtm simulate --ac ideal`: the integrator and the hysteresis kernels (plain Python), nothing compiled,
    nothing of the servo loop, with --quiet (then no tqdm either: no bar) or without.  (Without --quiet,
    whether tqdm is loaded depends on how long the run lasted on this machine, analysis.simulate.BAR_DELAY_S:
    the rule itself is the test below, on a chosen delay.)"""
    modules = _imported("simulate", CONFIG, "--ac", "ideal", "--duration", "0.2", "--out", tmp_path / "s", *quiet)
    assert {"pdtm_ros.core.integrators", "pdtm_ros.core.hysteresis", "pdtm_ros.core.step_protocol"} <= set(modules)
    heavy = HEAVY + (("tqdm",) if quiet else ())
    assert not _packages(modules, heavy), _packages(modules, heavy)
    assert not set(modules) & set(SERVO_LOOP_ONLY), sorted(set(modules) & set(SERVO_LOOP_ONLY))


@pytest.mark.parametrize("user", [None, "2"])
def test_simulate_runs_on_one_blas_thread_unless_the_user_chose(tmp_path, user):
    """`pdtm simulate` (and `pdtm check`) sets OPENBLAS_NUM_THREADS=1 before numpy is imported (cli.ONE_BLAS_THREAD);
    a value the user set is kept."""
    code = ("import os, sys\nfrom pdtm_ros.cli import main\n"
            "rc = main(sys.argv[1:])\nimport numpy\nprint(rc, os.environ.get('OPENBLAS_NUM_THREADS'))\n")
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if user is not None:
        env["OPENBLAS_NUM_THREADS"] = user
    proc = subprocess.run([sys.executable, "-c", code, "simulate", str(CONFIG), "--ac", "ideal", "--duration", "0.2",
                           "--out", str(tmp_path / "s"), "--quiet"], cwd=ROOT, capture_output=True, text=True,
                          timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.splitlines()[-1] == f"0 {user or 1}"


def test_the_progress_bar_appears_once_the_run_has_lasted_its_delay(monkeypatch, capsys):
    """simulate's bar (tqdm's ``delay``, tqdm imported only then): none before BAR_DELAY_S s of run, then
    a bar from the step reached to the end."""
    from pdtm_ros.analysis import simulate

    monkeypatch.setattr(simulate, "BAR_DELAY_S", 3600.0)
    progress, close = simulate.progress_bar(100, "probe")
    for n in range(1, 101):
        progress(n)
    close()
    assert "probe" not in capsys.readouterr().err
    monkeypatch.setattr(simulate, "BAR_DELAY_S", 0.0)
    progress, close = simulate.progress_bar(100, "probe")
    for n in range(1, 101):
        progress(n)
    close()
    err = capsys.readouterr().err
    assert "probe" in err and "100/100" in err, err


def test_the_realistic_run_loads_numba_but_not_scipys_linear_algebra(tmp_path):
    modules = _imported("simulate", CONFIG, "--duration", "0.2", "--out", tmp_path / "s", "--quiet")
    assert "numba" in modules and "pdtm_ros.core.fused_servo" in modules
    heavy = [m for m in modules if m in ("scipy.linalg", "numpy.f2py")]  # (what scipy.linalg.cython_blas needs)
    assert not heavy, heavy


def test_analysis_loads_no_ros(tmp_path):
    """`pdtm analyze` of a run, with the ideal-AC reference of its test run in the same process."""
    proc = subprocess.run([sys.executable, "-m", "pdtm_ros.cli", "simulate", str(CONFIG), "--duration", "0.2",
                           "--out", str(tmp_path / "s"), "--quiet"], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    modules = _imported("analyze", tmp_path / "s", "--against-reference", "--out", tmp_path / "a")
    assert "pdtm_ros.analysis.analyze" in modules and "matplotlib" in modules
    ros = sorted(m for m in modules if m.split(".")[0] in ("rclpy", "rosidl_runtime_py", "rmw", "rcl_interfaces")
                 or m.split(".")[0].endswith("_msgs"))
    assert not ros, ros
    assert not _packages(modules, ("numba", "dask", "distributed")), _packages(modules, ("numba", "dask"))


def test_the_plain_kernels_give_the_compiled_ones_bits():
    """The ideal-AC run takes the kernels as plain Python (jit_cache.Kernel.plain): on every branch of the
    story laws (a yielding walk of drifts with many reversals) and through the DAQ's clipping and
    quantisation (readings that round to -0.0 included), the same bits as numba's compiled kernels."""
    from pdtm_ros.core.building import ShearBuilding
    from pdtm_ros.core.hysteresis import StorySpring
    from pdtm_ros.core.instruments import ChannelSpec, Instruments

    def building():
        return ShearBuilding([3e4] * 3, [StorySpring("qhyst", 24e6, 150e3, 0.05),
                                         StorySpring("bilinear", 18e6, 110e3, 0.05), StorySpring("elastic", 1e7)])

    def instruments():
        spec = ChannelSpec(np.array([5e-6, 5e-6, 0.0]), np.array([0.0, 1e-6, 0.0]), np.full(3, 0.03), 12)
        return Instruments(spec, ChannelSpec(np.full(3, 200.0), np.zeros(3), np.full(3, 2e5), 18), 7)

    rng = np.random.default_rng(3)
    x = np.zeros((5000, 3))
    for k in range(1, len(x)):  # drifts around zero, well past the stories' yield drifts both ways
        x[k] = 0.98 * x[k - 1] + 3e-3 * rng.standard_normal(3)
    x[::97] *= 1e-4  # near zero: readings that round to +-0
    (bp, ip), (bc, ic) = (building(), instruments()), (building(), instruments())
    yielded = 0
    for row in x:
        fp, fc = bp.impose(row, plain=True), bc.impose(row)
        assert fp.tobytes() == fc.tobytes()
        yp, yc = ip.read(row, fp, plain=True), ic.read(row, fc)
        assert yp[0].tobytes() + yp[1].tobytes() == yc[0].tobytes() + yc[1].tobytes()
        yielded += int(abs(fp[0] + fp[1]) > 149e3)
    assert bp.committed.tobytes() == bc.committed.tobytes()
    assert yielded > 100  # the first story did yield, many times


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
