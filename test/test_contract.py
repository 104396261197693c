"""The hardware contract (docs/hardware.md): what the PDTC and AC nodes need from a lab, and nothing more.

* imports: neither controller loads any module of the emulated plant, by an AST scan of every module it
  imports inside pdtm_ros (at import time), and in a process that runs both on a DAQ sample;
* topics and services: started as processes, each controller publishes and subscribes exactly the doc's
  table (types, reliability, durability), offers exactly the standard parameter services and the doc's
  services table (types), and calls none;
* the doc's QoS and parameter tables are the code's.
"""
import ast
import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import CONFIG, ROOT, batch_scenario, wait_for_tick0
from pdtm_ros.interfaces import SERVO_ENV

pytestmark = pytest.mark.filterwarnings("ignore:module 'sre_:DeprecationWarning")

DOC = ROOT / "docs" / "hardware.md"
PACKAGE = ROOT / "pdtm_ros"
CONTROLLERS = ("pdtc", "actuator_controller")
# the emulated plant: what a lab replaces
PLANT = {"pdtm_ros.nodes.building", "pdtm_ros.nodes.hydraulic_actuators", "pdtm_ros.core.building",
         "pdtm_ros.core.actuator", "pdtm_ros.core.hysteresis", "pdtm_ros.core.instruments",
         "pdtm_ros.core.psd_test", "pdtm_ros.core.loop_design", "pdtm_ros.core.plant"}
ROS_OWN = {"/rosout", "/parameter_events"}  # every ROS 2 node's
PARAM_SERVICES = {"describe_parameters", "get_parameter_types", "get_parameters", "get_type_description",
                  "list_parameters", "set_parameters", "set_parameters_atomically"}


# --------------------------------------------------------------------------- the doc's tables

def doc_table(marker: str) -> list[dict[str, str]]:
    """Rows of the markdown table between <!-- marker --> and <!-- /marker --> (backticks stripped)."""
    text = DOC.read_text()
    m = re.search(rf"<!-- {re.escape(marker)} -->\n(.*?)\n<!-- /{re.escape(marker)} -->", text, re.S)
    assert m, f"{DOC}: no table marked {marker}"
    lines = [ln.strip() for ln in m.group(1).strip().splitlines()]
    cells = [[c.strip().replace("`", "") for c in re.split(r"(?<!\\)\|", ln.strip("|"))] for ln in lines]
    head, rows = cells[0], cells[2:]
    assert all(set(c) <= set("-: ") for c in cells[1]), "second line of a table is its rule"
    return [dict(zip(head, r)) for r in rows]


def roles(cell: str, clock: str) -> set[str]:
    """'sub, pub?' -> {'sub', 'pub?'}; '–' -> {}; 'sub (real clock)' -> {'sub'} with the real clock only."""
    out = set()
    for r in (r.strip() for r in cell.split(",")):
        m = re.fullmatch(r"(\S+) \((sim|real) clock\)", r)
        if m:
            if m.group(2) == clock:
                out.add(m.group(1))
        elif r not in ("–", "-", ""):
            out.add(r)
    return out


def topic_rows() -> dict[str, dict[str, str]]:
    return {r["topic"]: r for r in doc_table("contract:topics")}


def service_rows() -> dict[str, dict[str, str]]:
    return {r["service"]: r for r in doc_table("contract:services")}


def qos_profiles() -> dict[str, dict[str, str]]:
    return {r["profile"]: r for r in doc_table("contract:qos")}


def profile_name(cell: str, writer: bool, clock: str) -> str:
    """The profile a topic's writer (or reader) uses: 'latched / step' -> latched or step."""
    parts = [p.strip() for p in cell.split("/")]
    name = parts[0] if writer or len(parts) == 1 else parts[1]
    return f"servo ({clock} clock)" if name == "servo" else name


# --------------------------------------------------------------------------- imports

def _module_file(name: str) -> Path | None:
    rel = Path(*name.split("."))
    for cand in (ROOT / rel.with_suffix(".py"), ROOT / rel / "__init__.py"):
        if cand.is_file():
            return cand
    return None


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _import_time_nodes(body):
    """Statements executed when the module is imported: not function bodies, not `if TYPE_CHECKING:`."""
    for node in body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            yield from _import_time_nodes(node.orelse)
            continue
        yield node
        for field in ("body", "orelse", "finalbody"):  # if / try / with / for / class bodies run too
            yield from _import_time_nodes(getattr(node, field, None) or [])
        for handler in getattr(node, "handlers", None) or []:
            yield from _import_time_nodes(handler.body)


def imports_of(name: str) -> set[str]:
    """pdtm_ros modules that importing ``name`` executes an import of (its packages included)."""
    path = _module_file(name)
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in _import_time_nodes(tree.body):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parts = parts[: len(parts) - (node.level - 1)]
                base = ".".join(parts + ([node.module] if node.module else []))
            found.add(base)
            found |= {f"{base}.{a.name}" for a in node.names if _module_file(f"{base}.{a.name}")}
    out = set()
    for mod in found:
        if not mod.startswith("pdtm_ros"):
            continue
        parts = mod.split(".")
        out |= {".".join(parts[:i]) for i in range(1, len(parts) + 1) if _module_file(".".join(parts[:i]))}
    return out


def import_closure(name: str) -> set[str]:
    seen, todo = set(), [name]
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        seen.add(mod)
        todo.extend(imports_of(mod) - seen)
    return seen


@pytest.mark.parametrize("node", CONTROLLERS)
def test_controllers_import_nothing_of_the_plant(node):
    closure = import_closure(f"pdtm_ros.nodes.{node}")
    assert {"pdtm_ros.params.assembly", "pdtm_ros.core.integrators"} <= closure  # the scan follows imports
    assert not closure & PLANT, f"{node} imports the emulated plant: {sorted(closure & PLANT)}"


def test_the_scan_sees_a_plant_import():
    """The same scan finds the plant where it is imported (so the test above can fail)."""
    assert "pdtm_ros.core.building" in import_closure("pdtm_ros.nodes.building")
    assert {"pdtm_ros.core.actuator", "pdtm_ros.core.hysteresis"} <= import_closure("pdtm_ros.core.plant")


RUN_BOTH = r"""
import json, sys, time
import rclpy
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import JointState
from pdtm_ros.nodes.actuator_controller import ActuatorControllerNode
from pdtm_ros.interfaces import T_CURRENT, T_DAQ, floor_names
from pdtm_ros.ros.publishing import joint_state
from pdtm_ros.ros.qos import servo_qos
from pdtm_ros.ros.servo_time import TickClock
from pdtm_ros.nodes.pdtc import PdtcNode

rclpy.init(args=["--ros-args", "--params-file", sys.argv[1]])
pdtc, ac = PdtcNode(), ActuatorControllerNode()
lab = rclpy.create_node("contract_lab")
qos = servo_qos(True)
daq = lab.create_publisher(JointState, T_DAQ, qos)
currents = []
lab.create_subscription(JointState, T_CURRENT, currents.append, qos)
ex = SingleThreadedExecutor()
for n in (pdtc, ac, lab):
    ex.add_node(n)
deadline = time.monotonic() + 300  # (a hang guard)
readers = 1 + (pdtc.sub is not None)  # (a sim-clock PDTC takes its samples from the AC's verdict)
while daq.get_subscription_count() < readers or ac.pub.get_subscription_count() < 1:
    ex.spin_once(timeout_sec=0.05)
    assert time.monotonic() < deadline, "the controllers never matched the lab's DAQ writer"
daq.publish(joint_state(floor_names(2), TickClock(1024.0).stamp(0), position=[0.0, 0.0], effort=[0.0, 0.0]))
while not currents and time.monotonic() < deadline:
    ex.spin_once(timeout_sec=0.05)
print(json.dumps({"modules": sorted(m for m in sys.modules if m.startswith("pdtm_ros")),
                  "currents": [list(m.effort) for m in currents], "stamp": [currents[0].header.stamp.sec,
                  currents[0].header.stamp.nanosec] if currents else None, "steps": pdtc.steps}))
"""


def _params(tmp_path, clock: str) -> Path:
    from pdtm_ros.params.config import load_config

    cfg = load_config(CONFIG).with_overrides(clock_mode=clock, ac_mode="realistic", record=False,
                                             peer_timeout=60.0)
    path = tmp_path / f"params-{clock}.yaml"
    path.write_text(cfg.to_params_yaml())
    return path


def test_controllers_run_on_the_contract_alone(tmp_path, ros_env):
    """Both controllers in one process, a DAQ sample in: a valve current out, and not one plant module loaded."""
    proc = subprocess.run([sys.executable, "-c", RUN_BOTH, str(_params(tmp_path, "sim"))], env=ros_env, cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert len(out["currents"]) == 1 and len(out["currents"][0]) == 2, out
    assert out["stamp"] == [0, 0]  # the current answers DAQ sample 0
    assert "pdtm_ros.core.controller" in out["modules"] and "pdtm_ros.core.integrators" in out["modules"]
    loaded = set(out["modules"]) & PLANT
    assert not loaded, f"running the controllers loaded the plant's {sorted(loaded)}"


# --------------------------------------------------------------------------- topics, via the graph API

class _Probe:
    """A node of its own DDS participant in the domain of ``ros_env`` that looks at the graph (``with``)."""

    def __init__(self, ros_env):
        self.domain = int(ros_env["ROS_DOMAIN_ID"])

    def __enter__(self):
        import rclpy

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=self.domain)
        self.node = rclpy.create_node("contract_probe", context=self.ctx, start_parameter_services=False)
        return self

    def __exit__(self, *exc):
        self.ctx.try_shutdown()

    def snapshot(self, names, full_qos: bool) -> dict | None:
        """{node: (publishers, subscribers, services, clients, {(topic, 'pub'|'sub'): QoS})} as the probe knows
        the graph now; None while one of ``names`` is not in it."""
        probe = self.node
        present = {n for n, _ns in probe.get_node_names_and_namespaces()}
        if not set(names) <= present:
            return None
        snap = {}
        for n in names:
            pubs = {t: tuple(ty) for t, ty in probe.get_publisher_names_and_types_by_node(n, "/")}
            subs = {t: tuple(ty) for t, ty in probe.get_subscriber_names_and_types_by_node(n, "/")}
            srvs = {s: tuple(ty) for s, ty in probe.get_service_names_and_types_by_node(n, "/")}
            clients = {s for s, _ in probe.get_client_names_and_types_by_node(n, "/")}
            qos = {}
            for t in pubs:
                for info in probe.get_publishers_info_by_topic(t):
                    if info.node_name == n:
                        qos[(t, "pub")] = _qos_of(info.qos_profile, full_qos)
            for t in subs:
                for info in probe.get_subscriptions_info_by_topic(t):
                    if info.node_name == n:
                        qos[(t, "sub")] = _qos_of(info.qos_profile, full_qos)
            snap[n] = (pubs, subs, srvs, clients, qos)
        return snap


def _complete(snap: dict, columns: dict[str, str | None], clock: str) -> bool:
    """Every endpoint of ``snap`` has its QoS, and each node has the endpoints its column of the doc's table
    requires (None: no requirement)."""
    return all(len(s[4]) == len(s[0]) + len(s[1]) and (columns[n] is None or _has_required(s, columns[n], clock))
               for n, s in snap.items())


def _graph(ros_env, columns: dict[str, str | None], clock: str, timeout=300.0, full_qos=False):
    """{node: (publishers, subscribers, services, clients, {(topic, 'pub'|'sub'): (reliability, durability)})},
    publishers, subscribers and services as {name: (type, ...)}, clients as a set of names,
    once each node has the endpoints its column of the doc's table requires (a node creates them over its
    start-up, which takes seconds) and they stay the same for a second.  A column None: no required endpoints
    (nodes outside the doc's table); ``full_qos``: each endpoint's QoS also with its history and depth."""
    names = list(columns)
    with _Probe(ros_env) as probe:
        deadline = time.monotonic() + timeout
        last = None
        while time.monotonic() < deadline:
            time.sleep(1.0)
            snap = probe.snapshot(names, full_qos)
            if snap is not None and snap == last and _complete(snap, columns, clock):
                return snap
            last = snap
        raise AssertionError(f"the graph of {names} did not settle within {timeout:.0f} s: {last}")


def _qos_of(profile, full: bool) -> tuple:
    base = (profile.reliability, profile.durability)
    return base + (profile.history, profile.depth) if full else base


def _required(column: str, kind: str, clock: str) -> set[str]:
    return {t for t, r in topic_rows().items() if kind in roles(r[column], clock)}


def _has_required(entry, column: str, clock: str) -> bool:
    pubs, subs = entry[0], entry[1]
    return _required(column, "pub", clock) <= set(pubs) and _required(column, "sub", clock) <= set(subs)


def _start_nodes(names, params, env, tmp_path):
    procs = {}
    for n in names:
        log = open(tmp_path / f"{n}.log", "wb")
        procs[n] = subprocess.Popen([sys.executable, "-m", f"pdtm_ros.nodes.{n}", "--ros-args", "--params-file",
                                     str(params)], env=env, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
        log.close()
    return procs


def _stop_nodes(procs):
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in procs.values():
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _qos_enums(profile: dict[str, str]):
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    return (ReliabilityPolicy[profile["reliability"].upper()], DurabilityPolicy[profile["durability"].upper()])


def check_node_against_table(node: str, column: str, graph_entry, clock: str, optional_ok: bool) -> None:
    """The node's topics are the table's rows with ``column`` pub / sub (types and QoS too); with
    ``optional_ok`` the rows marked pub? / sub? may be there or not."""
    rows, profiles = topic_rows(), qos_profiles()
    pubs, subs, _srvs, _clients, qos = graph_entry
    for kind, have in (("pub", pubs), ("sub", subs)):
        want = _required(column, kind, clock)
        maybe = {t for t, r in rows.items() if f"{kind}?" in roles(r[column], clock)} if optional_ok else set()
        got = set(have) - ROS_OWN
        assert want <= got <= want | maybe, (f"{node} {kind}: the graph has {sorted(got)}, docs/hardware.md "
                                             f"lists {sorted(want)}" + (f" (+ optional {sorted(maybe)})" if maybe else ""))
        for t in got:
            assert have[t] == (rows[t]["type"],), f"{node} {kind} {t}: type {have[t]}, the doc says {rows[t]['type']}"
            profile = profiles[profile_name(rows[t]["QoS"], kind == "pub", clock)]
            assert qos[(t, kind)] == _qos_enums(profile), f"{node} {kind} {t}: QoS {qos[(t, kind)]} vs {profile}"


@pytest.mark.parametrize("clock", ["sim", "real"])
def test_controllers_topics_are_the_table(tmp_path, ros_env, clock):
    procs = _start_nodes(CONTROLLERS, _params(tmp_path, clock), ros_env, tmp_path)
    try:
        graph = _graph(ros_env, {n: n for n in CONTROLLERS}, clock)
        for n, p in procs.items():
            assert p.poll() is None, f"{n} exited ({p.returncode}):\n{(tmp_path / f'{n}.log').read_text()}"
    finally:
        _stop_nodes(procs)
    for node in CONTROLLERS:
        check_node_against_table(node, node, graph[node], clock, optional_ok=False)
        _pubs, _subs, srvs, clients, _qos = graph[node]
        check_services_against_table(node, srvs)
        assert not clients, f"{node} calls services: {clients}"


def check_services_against_table(node: str, srvs: dict[str, tuple]) -> None:
    """The node offers its parameter services and exactly the services table's rows it provides (types too)."""
    params = {f"/{node}/{s}" for s in PARAM_SERVICES}
    want = {s: r for s, r in service_rows().items() if r["provider"] == node}
    got = set(srvs) - params
    assert params <= set(srvs), f"{node}: parameter services missing: {sorted(params - set(srvs))}"
    assert got == set(want), f"{node} services: the graph has {sorted(got)}, docs/hardware.md lists {sorted(want)}"
    for s, r in want.items():
        assert srvs[s] == (r["type"],), f"{node} service {s}: type {srvs[s]}, the doc says {r['type']}"


def test_services_table_names_the_controllers():
    """Every row of the services table is offered by one of the controllers (so the check above covers it)."""
    rows = service_rows()
    assert rows and {r["provider"] for r in rows.values()} <= set(CONTROLLERS), rows


def test_every_rig_topic_of_the_controllers_is_in_the_table():
    """The table covers what the code's topic map gives the controllers and the lab."""
    from pdtm_ros.params.config import load_config
    from pdtm_ros.ros.qos import rig_topics

    cfg = load_config(CONFIG).with_overrides(clock_mode="sim", ac_mode="realistic")
    rows = topic_rows()
    internal = {"/actuators/force", "/building/position"}  # between the emulated plant's own nodes
    for topic, (msgtype, _qos) in rig_topics(cfg).items():
        if topic in internal:
            assert topic not in rows
            continue
        assert topic in rows and rows[topic]["type"] == msgtype, topic


# --------------------------------------------------------------------------- QoS and parameters vs the code

def test_qos_table_is_the_code():
    from rclpy.qos import HistoryPolicy

    from pdtm_ros.ros.qos import LATCHED_QOS, LIFECYCLE_QOS, STEP_QOS, servo_qos

    code = {"servo (sim clock)": servo_qos(True), "servo (real clock)": servo_qos(False), "step": STEP_QOS,
            "latched": LATCHED_QOS, "lifecycle": LIFECYCLE_QOS}
    profiles = qos_profiles()
    assert set(profiles) == set(code)
    for name, q in code.items():
        row = profiles[name]
        assert (q.reliability, q.durability) == _qos_enums(row), name
        assert q.history == HistoryPolicy[row["history"].upper()], name
        if q.history == HistoryPolicy.KEEP_LAST:
            assert str(q.depth) == row["depth"], name


def test_parameter_table_is_the_schema():
    from pdtm_ros.params.config import SCHEMA, SHARED

    doc = {(r["section"], r["key"]) for r in doc_table("contract:parameters")}
    code = {(sec, key) for sec in (SHARED, *CONTROLLERS) for key in SCHEMA[sec]}
    assert doc == code, f"only in the doc: {sorted(doc - code)}; only in the schema: {sorted(code - doc)}"


# --------------------------------------------------------------------------- the graph in every compose mode

RIG_NODES = ("recorder", "building", "hydraulic_actuators", "actuator_controller", "pdtc")


def _settled_graph(env, clock: str, cfg, expected=None, timeout=300.0):
    """The rig nodes' graph once it is complete: the controllers have their columns' endpoints, the recorder
    reads every rig topic, the graph has stayed the same for a second (a node's endpoints appear over seconds
    on a busy machine) and, given ``expected``, it equals it (or ``timeout`` s: the last one, for the assertion
    to show).  One probe throughout: what it has discovered only grows, where a new probe at each try starts
    from nothing (with CPU hogs beside the suite, probes made one after another each saw the compose-all
    container's AC without its own endpoints for 300 s).  The timeout is a hang guard."""
    from pdtm_ros.ros.qos import rig_topics

    columns = {n: (n if n in CONTROLLERS else None) for n in RIG_NODES}
    with _Probe(env) as probe:
        deadline = time.monotonic() + timeout
        last = None
        while True:
            time.sleep(1.0)
            graph = probe.snapshot(RIG_NODES, full_qos=True)
            settled = graph is not None and graph == last and _complete(graph, columns, clock) and \
                set(rig_topics(cfg)) <= set(graph["recorder"][1])
            if settled and (expected is None or graph == expected) or time.monotonic() > deadline:
                assert graph is not None, f"not every rig node in the graph within {timeout:.0f} s"
                return graph
            last = graph


def _graphs_in_every_compose_mode(tmp_path, clock: str) -> dict:
    """The rig's graph (_settled_graph) with each compose mode in turn, each rig in a DDS domain of its own."""
    from conftest import _domain_env
    from pdtm_ros.launch.rig import COMPOSE_MODES, RigRun, release_domain
    from pdtm_ros.params.config import load_config

    graphs = {}
    # sim clock: also the compiled servo loops, the composed plant's and the AC's (ros/compiled: rclpy's endpoints,
    # rcl's calls)
    for mode in (*COMPOSE_MODES, *(("plant/compiled",) if clock == "sim" else ())):
        env, domain = _domain_env()
        if mode == "plant/compiled":
            env = {**env, SERVO_ENV: "compiled"}
        cfg = load_config(CONFIG).with_overrides(clock_mode=clock, ac_mode="realistic", record=True)
        cfg = cfg.replace(pdtc={"motion.duration": 10.0})  # the test must outlast the look at the graph
        out = tmp_path / mode.replace("/", "-")
        cfg = cfg.replace(recorder={"output": str(out / "bag")})
        run = RigRun(cfg, out, "realistic", clock, env, compose=mode.split("/")[0])
        try:
            run.start()
            assert len(run.procs) == {"none": 5, "plant": 4, "all": 2}[mode.split("/")[0]], run.procs
            graphs[mode] = _settled_graph(env, clock, cfg, graphs.get("plant"))
            # and every node found its peers (a reader the graph shows but a container's hand-off did not link
            # leaves a writer waiting for it): the test got under way
            wait_for_tick0(out, run.process_of("building").popen, timeout=90.0)
            for p in run.procs.values():
                assert p.alive(), f"{p.describe()} exited ({p.popen.returncode}):\n{p.tail()}"
        finally:
            run.stop_all()
            release_domain(domain)
    return graphs


# sim clock: the graph does not depend on the machine's load, so the three rigs run in the session's batch
batch_scenario("graph-every-compose-mode-sim", cost=4.0)(
    lambda d, _env: _graphs_in_every_compose_mode(d, "sim"))


@pytest.mark.batch_runs("graph-every-compose-mode-sim")
@pytest.mark.parametrize("clock", ["sim", "real"])
def test_rig_graph_is_the_same_in_every_compose_mode(tmp_path, batch_runs, clock):
    """`pdtm rig --compose plant|none|all` puts nodes into fewer processes; what the graph shows of each node
    (name, topics with types, each endpoint's reliability, durability, history and depth, services, clients)
    must not change; nor with the composed plant and the AC on their compiled servo loops (sim clock)."""
    from pdtm_ros.launch.rig import COMPOSE_MODES

    graphs = batch_runs["graph-every-compose-mode-sim"] if clock == "sim" else \
        _graphs_in_every_compose_mode(tmp_path, clock)
    assert set(graphs) == {*COMPOSE_MODES, *(("plant/compiled",) if clock == "sim" else ())}
    for mode in [m for m in graphs if m != "plant"]:
        for n in RIG_NODES:
            assert graphs[mode][n] == graphs["plant"][n], f"{n}: --compose {mode} differs from --compose plant"
