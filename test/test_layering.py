"""The architecture as the README draws it, checked against the code (in the style of test_contract.py):

* every import of every module of pdtm_ros (at import time or inside a function: an AST scan) runs down the
  layer table below, never up;
* the ROS-free layers import no ROS package, and no module imports a node executable;
* the README's method table points at the functions that write the paper's equations (1), (2), (3), (5)
  and (6) in their docstrings, each equation written once.
"""
from __future__ import annotations

import ast
import importlib
import inspect
import re
from pathlib import Path

import pytest

from conftest import ROOT

PACKAGE = ROOT / "pdtm_ros"

# layer: (rank, role). A module may import its own layer and the layers of a lower rank (but NOT_ALLOWED); layers
# of one rank do not import each other unless ALSO_ALLOWED says so.
LAYERS = {
    "core": (0, "physics, the step protocol: numpy/scipy/numba, ROS-free"),
    "platform": (0, "what a rig needs of the machine: the DDS profile and environment, real-time scheduling; ROS-free"),
    "interfaces": (1, "topic / service names, message layouts: ROS-free"),
    "params": (2, "the params file: schema, validation, assembly of the core objects; ROS-free"),
    "io": (3, "files, bags, checkpoints: ROS-free (rosbags decodes CDR)"),
    "hil": (4, "the hardware link and the lab device behind it: ROS-free"),
    "ros": (4, "the rclpy layer: node base, runner, QoS, safety services, message checks, CDR, intra-process"),
    "records": (4, "a run read back: its bag as per-step arrays, result.json; ROS-free"),
    "nodes": (5, "the ROS 2 node executables, thin adapters of the core"),
    "launch": (6, "the launcher, multi-host, the operator commands, replay: start and talk to a rig"),
    "analysis": (7, "analysis, report, studies (which run rigs), rehearsals"),
    "console": (7, "the operator console (browser) and the Foxglove bridge: a rig's live view, beside analysis"),
    "cli": (8, "pdtm"),
}
ALSO_ALLOWED = {("console", "analysis")}  # the console of a finished run reads it as pdtm analyze does
NOT_ALLOWED = {("cli", "nodes"): "the CLI talks to a rig through launch/ (the names it needs: interfaces)"}
ROS_FREE = {"core", "platform", "interfaces", "params", "io", "hil", "records"}
ROS_PACKAGES = re.compile(r"^(rclpy|rosidl_\w+|builtin_interfaces|rosgraph_msgs|\w+_msgs|std_srvs|rmw\w*)$")
NODE_EXECUTABLES = {f"pdtm_ros.nodes.{n}" for n in
                    ("pdtc", "actuator_controller", "hydraulic_actuators", "building", "recorder", "hardware_bridge",
                     "site_server", "lab_container")}
# a node executable that extends another one's node class, and why
EXTENDS = {("pdtm_ros.nodes.site_server", "pdtm_ros.nodes.pdtc"): "the site server is the PDTC node with the "
           "client's displacements in the integrator's place (pdtm site)"}


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


MODULES = _modules()


def layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "cli"  # (pdtm_ros itself: the package, imports nothing)


def imports(module: str) -> list[tuple[int, str]]:
    """(line, imported name) of every import statement of ``module``, absolute names; ``from pkg import
    sub`` names the submodule when there is one."""
    tree = ast.parse(MODULES[module].read_text())
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the module's package
                base = module.split(".")[: -node.level] if not MODULES[module].name == "__init__.py" else \
                    module.split(".")[: len(module.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module
            for a in node.names:
                sub = f"{mod}.{a.name}"
                out.append((node.lineno, sub if sub in MODULES else mod))
    return sorted(set(out))


def _violations(module: str) -> list[str]:
    own = layer(module)
    rank = LAYERS[own][0]
    bad = []
    for line, name in imports(module):
        path = MODULES[module]
        where = f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}:{line}"
        top = name.split(".")[0]
        if top != "pdtm_ros":
            if own in ROS_FREE and ROS_PACKAGES.match(top):
                bad.append(f"{where}: {module} ({own}, ROS-free) imports the ROS package {name}")
            continue
        if name in NODE_EXECUTABLES and not module.startswith(name) and (module, name) not in EXTENDS:
            bad.append(f"{where}: {module} imports the node executable {name}")
        if name == "pdtm_ros" or name not in MODULES and name.count(".") < 2:
            continue  # a package (its __init__ is empty)
        other = layer(name)
        if (own, other) in NOT_ALLOWED:
            bad.append(f"{where}: {module} ({own}) imports {name} ({other}): {NOT_ALLOWED[own, other]}")
            continue
        if other == own or (own, other) in ALSO_ALLOWED:
            continue
        if LAYERS[other][0] >= rank:
            bad.append(f"{where}: {module} ({own}) imports {name} ({other}): against the layers")
    return bad


def test_every_layer_is_listed():
    assert {layer(m) for m in MODULES if m != "pdtm_ros"} <= set(LAYERS), sorted({layer(m) for m in MODULES})
    assert all(m in MODULES for m in NODE_EXECUTABLES)
    setup = (ROOT / "setup.py").read_text()
    assert set(re.findall(r'"(\w+)"', re.search(r"NODES = \[(.*?)\]", setup, re.S).group(1))) == \
        {m.rsplit(".", 1)[1] for m in NODE_EXECUTABLES}, "setup.py's NODES are the node executables"


@pytest.mark.parametrize("module", sorted(m for m in MODULES if m != "pdtm_ros"))
def test_imports_run_down_the_layers(module):
    assert not _violations(module), "\n".join(_violations(module))


def test_the_scan_sees_a_wrong_way_import(tmp_path, monkeypatch):
    """The scan finds an upward import, a ROS import in a ROS-free layer and a node executable imported (so
    the test above can fail)."""
    bad = tmp_path / "bad.py"
    bad.write_text("import rclpy\nfrom pdtm_ros.launch import rig\n\ndef f():\n"
                   "    from pdtm_ros.nodes.pdtc import PdtcNode\n")
    monkeypatch.setitem(MODULES, "pdtm_ros.core.bad", bad)
    found = _violations("pdtm_ros.core.bad")
    assert len(found) == 4, found
    assert "ROS package rclpy" in found[0] and "pdtm_ros.launch.rig (launch): against the layers" in found[1], found
    assert "node executable pdtm_ros.nodes.pdtc" in found[2] and "pdtm_ros.nodes.pdtc (nodes)" in found[3], found


# --------------------------------------------------------------------------- the paper's equations, one hop away

EQUATIONS = {  # equation number: (what its docstring must show, a second form that must not be written elsewhere)
    "1": r"u = -G\^d \(x - d\) - G\^f f",
    "2": r"M x'' \+ C x' \+ F\(x\) = f = -M iota z''",
    "3": r"f' = -Kh x' \+ Kh Kq i - Kh c_leak f",
    "5": r"Kh G\^f > G\^d > 0",
    "6": r"G\^f K << G\^d",
}


def _method_table() -> dict[str, list[str]]:
    """Equation number -> the `module.function` names the README's method table points at in its row."""
    readme = (ROOT / "README.md").read_text()
    table = readme.split("## The method, as implemented", 1)[1].split("\n\n", 2)[1]
    out: dict[str, list[str]] = {}
    for row in table.splitlines()[2:]:
        refs = re.findall(r"`(pdtm_ros\.[\w.]+)`", row)
        for num in re.findall(r"\((\d)\)", row):
            out.setdefault(num, []).extend(refs)
    return out


def _resolve(ref: str):
    parts = ref.split(".")
    for cut in range(len(parts), 1, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        for attr in parts[cut:]:
            obj = getattr(obj, attr)
        return obj
    raise ImportError(ref)


@pytest.mark.parametrize("num", sorted(EQUATIONS))
def test_the_method_table_points_at_the_function_that_writes_the_equation(num):
    refs = _method_table().get(num, [])
    assert refs, f"the README's method table names no function for eq. ({num})"
    docs = {ref: inspect.getdoc(_resolve(ref)) or "" for ref in refs}
    showing = [ref for ref, doc in docs.items() if re.search(EQUATIONS[num], doc) and f"({num})" in doc]
    assert showing, f"eq. ({num}) {EQUATIONS[num]!r} is in none of the docstrings of {refs}"


@pytest.mark.parametrize("num", sorted(EQUATIONS))
def test_each_equation_is_written_once_as_an_equation(num):
    """The equation's full form, in code and docstrings: once (in the function the README points at)."""
    hits = [f"{p.relative_to(ROOT)}:{i + 1}" for p in MODULES.values()
            for i, line in enumerate(p.read_text().splitlines()) if re.search(EQUATIONS[num] + r"\s+\(", line)]
    assert len(hits) == 1, f"eq. ({num}) written as an equation with its number {len(hits)} times: {hits}"
