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
