"""`pdtm rig`: start every lab node as its own OS process, watch the test, stop everything.

What ``ros2 launch`` would do, plus what a lab rehearsal needs: DDS kept on
this machine (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a fresh
``ROS_DOMAIN_ID`` unless the user set them), a progress bar (step n/N, late
ticks), a clean stop of every node, and ``result.json`` next to the bag.
Ctrl-C, SIGTERM or any node dying stops the rest (the recorder last, so the
bag is finalised as aborted), names the node with its last log lines, and
exits non-zero.  Every child gets PR_SET_PDEATHSIG, so none outlives the
launcher even if it is killed.
"""
from __future__ import annotations

import ctypes
import fcntl
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import ConfigError, LabConfig

NODE_ORDER = ("recorder", "building", "hydraulic_actuators", "actuator_controller", "pdtc")


def rig_nodes(ac: str) -> list[str]:
    """Nodes of a rig, in start order (the recorder first, the PDTC last)."""
    if ac == "ideal":
        return ["recorder", "building", "pdtc"]
    return list(NODE_ORDER)


def domain_in_use(domain: int) -> bool:
    """True if some DDS participant of this machine already holds ``domain``'s first discovery port."""
    port = 7400 + 250 * domain + 10  # RTPS well-known unicast metatraffic port of participant 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return True
    return False


_DOMAIN_LOCKS: dict[int, object] = {}


def free_domain(rng: random.Random | None = None) -> int:
    """A ROS_DOMAIN_ID (1..100) that no running participant of this machine uses, reserved for this
    process (an flock on /tmp/pdtm_ros-domain-N.lock, held until it exits) so that two rigs started
    at the same moment never share a domain."""
    rng = rng or random.Random()
    candidates = list(range(1, 101))
    rng.shuffle(candidates)
    for d in candidates:
        if d in _DOMAIN_LOCKS or domain_in_use(d):
            continue
        fh = open(Path(tempfile.gettempdir()) / f"pdtm_ros-domain-{d}.lock", "a")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            continue
        _DOMAIN_LOCKS[d] = fh
        return d
    raise ConfigError("every ROS_DOMAIN_ID from 1 to 100 is in use on this machine: set ROS_DOMAIN_ID yourself")


def release_domain(domain: int) -> None:
    """Give back a domain reserved by :func:`free_domain`."""
    fh = _DOMAIN_LOCKS.pop(domain, None)
    if fh is not None:
        fh.close()


def ros_environment(base: dict | None = None) -> dict:
    """Environment for rig processes: DDS on localhost and a fresh domain unless the user chose."""
    from .nodes.dds import localhost_profile_env

    env = dict(os.environ if base is None else base)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if "ROS_DOMAIN_ID" not in env:
        env["ROS_DOMAIN_ID"] = str(free_domain())
    env.update(localhost_profile_env(env))
    env.setdefault("PYTHONUNBUFFERED", "1")
    env.setdefault("RCUTILS_COLORIZED_OUTPUT", "0")
    return env


# Nodes off the servo loop's critical path run at a lower CPU priority, as a lab's logging PC would:
# on a small machine they must not steal the core the building -> AC -> actuators chain needs.
NICE = {"recorder": 10}


def _child_setup(name: str):
    """preexec_fn: SIGTERM the child when the launcher dies (Linux PR_SET_PDEATHSIG); priority."""
    def setup():
        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)
        except OSError:
            pass
        if NICE.get(name):
            os.nice(NICE[name])
    return setup


@dataclass
class NodeProcess:
    name: str
    popen: subprocess.Popen
    log_path: Path

    def alive(self) -> bool:
        return self.popen.poll() is None

    def cpu_seconds(self) -> float | None:
        """User + system CPU time (s) the node has used so far (Linux /proc)."""
        try:
            fields = Path(f"/proc/{self.popen.pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return None
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def tail(self, lines: int = 12) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])


@dataclass
class RigRun:
    """One rig run: its processes, where it writes, and how it ended."""

    cfg: LabConfig
    out: Path
    ac: str
    clock: str
    env: dict
    procs: dict[str, NodeProcess] = field(default_factory=dict)
    failure: str | None = None
    interrupted: str | None = None
    cpu: dict[str, float] = field(default_factory=dict)

    @property
    def bag_path(self) -> Path:
        return self.out / "bag"

    def params_file(self) -> Path:
        return self.out / "params.yaml"

    def start(self) -> None:
        (self.out / "logs").mkdir(parents=True, exist_ok=True)
        self.params_file().write_text(self.cfg.to_params_yaml())
        for name in rig_nodes(self.ac):
            log = self.out / "logs" / f"{name}.log"
            fh = open(log, "wb")
            cmd = [sys.executable, "-m", f"pdtm_ros.nodes.{name}", "--ros-args",
                   "--params-file", str(self.params_file())]
            popen = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     env=self.env, preexec_fn=_child_setup(name))
            fh.close()
            self.procs[name] = NodeProcess(name, popen, log)

    def dead_node(self) -> NodeProcess | None:
        """A node that exited although the test is not over (the PDTC may end with code 0 when done)."""
        for p in self.procs.values():
            code = p.popen.poll()
            if code is None:
                continue
            if p.name == "pdtc" and code == 0:
                continue
            return p
        return None

    def stop_all(self, grace: float = 8.0) -> None:
        """SIGINT every node (the recorder last), escalate to SIGTERM then SIGKILL; reap them all."""
        order = [n for n in reversed(list(self.procs)) if n != "recorder"] + \
            (["recorder"] if "recorder" in self.procs else [])
        for group in ([n for n in order if n != "recorder"], ["recorder"]):
            procs = [self.procs[n] for n in group if n in self.procs]
            for p in procs:
                if p.alive():
                    p.popen.send_signal(signal.SIGINT)
            deadline = time.monotonic() + grace
            for sig in (signal.SIGTERM, signal.SIGKILL):
                while time.monotonic() < deadline and any(p.alive() for p in procs):
                    time.sleep(0.05)
                for p in procs:
                    if p.alive():
                        p.popen.send_signal(sig)
                deadline = time.monotonic() + 3.0
            for p in procs:
                p.popen.wait()


class _Watcher:
    """A small ROS node in the launcher: the PDTC's status and the nodes' diagnostics for progress."""

    def __init__(self, env: dict):
        for key in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID", "FASTRTPS_DEFAULT_PROFILES_FILE",
                    "FASTDDS_DEFAULT_PROFILES_FILE"):
            if key in env:
                os.environ[key] = env[key]
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.experimental import EventsExecutor

        from .nodes.common import LATCHED_QOS, STEP_QOS, T_DIAGNOSTICS, T_INTERLOCK, T_STATUS

        self.rclpy = rclpy
        rclpy.init(args=[], signal_handler_options=rclpy.SignalHandlerOptions.NO)
        self.node = rclpy.create_node("pdtm_rig_watcher")
        self.status = "starting"
        self.step = 0
        self.steps = 0
        self.reports: dict[str, dict[str, str]] = {}
        self.events: list[str] = []  # trips, resets, pauses: told to the operator as they happen
        self._interlock = "armed"
        self.node.create_subscription(DiagnosticArray, T_STATUS, self._on_status, LATCHED_QOS)
        self.node.create_subscription(DiagnosticArray, T_DIAGNOSTICS, self._on_diag, STEP_QOS)
        self.node.create_subscription(DiagnosticArray, T_INTERLOCK, self._on_interlock, LATCHED_QOS)
        self.executor = EventsExecutor()
        self.executor.add_node(self.node)

    def _on_status(self, msg) -> None:
        st = msg.status[0]
        vals = {kv.key: kv.value for kv in st.values}
        if st.message == "paused" or self.status == "paused" and st.message != "paused":
            self.events.append(f"PDTC {st.message}: {vals.get('detail', '')}")
        self.status = st.message
        self.step, self.steps = int(vals.get("step", 0)), int(vals.get("steps", 0))
        self.detail = vals.get("detail", "")

    def _on_interlock(self, msg) -> None:
        st = msg.status[0]
        state = "armed" if st.message == "armed" else "tripped"
        if state != self._interlock:
            detail = {kv.key: kv.value for kv in st.values}.get("detail", "")
            self.events.append(f"INTERLOCK TRIPPED: {detail}" if state == "tripped" else f"interlock {detail}")
        self._interlock = state

    def _on_diag(self, msg) -> None:
        for st in msg.status:
            self.reports[st.name] = {kv.key: kv.value for kv in st.values}

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=max(0.0, min(0.05, end - time.monotonic())))

    def close(self) -> None:
        self.node.destroy_node()
        self.rclpy.shutdown()


def run_rig(cfg: LabConfig, out: Path, ac: str, clock: str, quiet: bool = False,
            timeout: float | None = None) -> tuple[int, dict]:
    """Run the rig to the end; returns (exit code, result dict). result.json is written in ``out``."""
    from tqdm import tqdm

    from .results import write_outputs

    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"--out {out}: exists and is not empty; choose a new directory (runs never overwrite)")
    env = ros_environment()
    _write_domain(out, env["ROS_DOMAIN_ID"])
    if not quiet:
        print(f"pdtm rig: ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}; operator commands: pdtm pause|resume|estop|reset|status "
              f"{out}", file=sys.stderr)
    cfg = cfg.with_overrides(clock_mode=clock, ac_mode=ac, record=True)
    cfg.sections["recorder"]["output"] = str((out / "bag").resolve())
    if clock == "sim":
        # The lockstep runs on the tick stamps of the messages; ROS time from /clock is what the recorder
        # stamps the bag with. (Every other subscriber of /clock would cost
        # a callback per servo tick.)
        for node in ("recorder",):
            cfg.sections[node]["use_sim_time"] = True
    run = RigRun(cfg, out, ac, clock, env)
    stop_signal: list[str] = []

    def on_signal(signum, _frame):
        stop_signal.append(signal.Signals(signum).name)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    watcher = None
    t0 = time.monotonic()
    try:
        watcher = _Watcher(env)  # first, so that it has discovered the nodes before a short test ends
        run.start()
        bar = tqdm(total=None, unit="step", desc=f"rig ({clock} clock, {ac} AC)", disable=quiet, mininterval=0.5)
        last = 0
        while True:
            watcher.spin(0.1)
            for event in watcher.events:
                bar.write(f"pdtm rig: {event} (operator commands: pdtm status|reset|resume {out})", file=sys.stderr)
            watcher.events.clear()
            if watcher.steps and bar.total is None:
                bar.total = watcher.steps
            if watcher.step != last:
                bar.update(watcher.step - last)
                last = watcher.step
                late = _late_ticks(watcher.reports)
                if late is not None:
                    bar.set_postfix(late_ticks=late)
            if stop_signal:
                run.interrupted = f"launcher received {stop_signal[0]}"
                break
            if run.procs["pdtc"].popen.poll() == 0:
                break  # the PDTC exits by itself, with code 0, only when its last step is done
            dead = run.dead_node()
            if dead is not None:
                code = dead.popen.returncode
                run.failure = (f"node '{dead.name}' died (exit code {code}) at step {watcher.step}; "
                               f"last lines of {dead.log_path}:\n{dead.tail()}")
                break
            if timeout is not None and time.monotonic() - t0 > timeout:
                run.failure = f"rig timed out after {timeout:.0f} s at step {watcher.step}"
                break
        bar.close()
    finally:
        test_wall = time.monotonic() - t0
        run.cpu = {n: c / test_wall for n, p in run.procs.items() if (c := p.cpu_seconds()) is not None}
        run.stop_all()
        if watcher is not None:
            watcher.spin(0.3)
            reports = dict(watcher.reports)
            watcher.close()
        else:
            reports = {}
        for s, h in old.items():
            signal.signal(s, h)
    wall = time.monotonic() - t0
    if run.failure or run.interrupted:
        result = {"status": "aborted", "reason": run.failure or run.interrupted, "ac": ac, "clock": clock,
                  "bag": str(run.bag_path), "wall_time_s": wall, "node_reports": reports}
        write_outputs(out, result)
        return 1, result
    result = rig_result(cfg, run.bag_path, ac, clock, wall, reports)
    result["cpu_share"] = run.cpu
    if result["status"] != "completed":
        result["reason"] = f"the bag says {result.get('bag_status')!r}: {custom_reason(run.bag_path)}"
    write_outputs(out, result)
    return (0 if result["status"] == "completed" else 1), result


def _write_domain(out: Path, domain: str) -> None:
    """OUT/ros_domain_id: the rig's DDS domain, for the operator commands (pdtm pause OUT, ...)."""
    from .operator import DOMAIN_FILE

    out.mkdir(parents=True, exist_ok=True)
    tmp = out / f"{DOMAIN_FILE}.partial"
    tmp.write_text(f"{domain}\n")
    os.replace(tmp, out / DOMAIN_FILE)


def custom_reason(bag: Path) -> str:
    from .bag import custom_data

    return custom_data(bag).get("pdtm.reason", "no reason recorded")


def _late_ticks(reports: dict) -> int | None:
    vals = [int(r["late ticks"]) for r in reports.values() if "late ticks" in r]
    return sum(vals) if vals else None


def rig_result(cfg: LabConfig, bag: Path, ac: str, clock: str, wall: float, reports: dict) -> dict:
    """result.json of a rig run: the fields of `pdtm simulate`, from the bag, plus timing figures."""
    from . import assembly
    from .bag import custom_data
    from .history import history_from_bag
    from .results import summarise

    test = assembly.make_test(cfg, ac)
    hist = history_from_bag(bag, cfg.n_floors, test.servo_rate_hz)
    if ac == "realistic":
        rep = reports.get("hydraulic_actuators", {})
        test.actuators.saturated_ticks = int(rep.get("valve saturated ticks", 0))
        test.actuators.stroke_exceeded = int(rep.get("stroke exceeded ticks", 0))
    result = summarise(test, hist, ac, wall, cfg.path)
    meta = custom_data(bag)
    result.update({
        "clock": clock,
        "bag": str(bag),
        "bag_status": meta.get("pdtm.status"),
        "dropped_messages": meta.get("pdtm.dropped"),
        "node_reports": reports,
    })
    if ac == "realistic":
        ticks = test.steps * test.schedule.ticks
        result["ticks_per_s"] = ticks / wall if wall > 0 else None
        ac_rep = reports.get("actuator_controller", {})
        for key in ("late ticks", "late fraction", "closure latency p50 s", "closure latency p99 s",
                    "loop period mean s", "loop period p99 s"):
            if key in ac_rep:
                result[f"ac_{key.replace(' ', '_')}"] = float(ac_rep[key])
    if result["status"] == "completed" and meta.get("pdtm.status") != "completed":
        result["status"] = "aborted"
    if np.isnan(result["peak_displacement"]).any():
        result["status"] = "aborted"
    return result
