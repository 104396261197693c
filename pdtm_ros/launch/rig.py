"""`pdtm rig`: start every lab node as its own OS process, watch the test, stop everything.

What ``ros2 launch`` would do, plus what a lab rehearsal needs: DDS kept on
this machine (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a fresh
``ROS_DOMAIN_ID`` unless the user set them), a progress bar (step n/N, late
ticks), a clean stop of every node, and ``result.json`` next to the bag.
Ctrl-C, SIGTERM or any node dying stops the rest (the recorder last, so the
bag is finalised as aborted), names the node with its last log lines, and
exits non-zero.  Every child gets PR_SET_PDEATHSIG, so none outlives the
launcher even if it is killed.  ``hosts`` places nodes on network namespaces (multi-host rig,
:mod:`pdtm_ros.launch.multihost`): each such node runs under ``ip netns exec`` with its host's DDS profile.

A PDTC that crashes (realistic AC, after its first checkpoint) does not end the rig: the lab holds
(sim clock: the lockstep waits at the step boundary; real clock: the AC's watchdogs trip it into its
hold), the launcher says so and waits up to ``pdtc_wait`` s for ``pdtm rig --resume OUT``
(:func:`request_resume`, a SIGUSR1 to the launcher), which starts the PDTC again from its checkpoint
into the same bag (see nodes/pdtc.py).  Any other node dying still stops the rig.
"""
from __future__ import annotations

import ctypes
import fcntl
import json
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

from pdtm_ros.params.config import ConfigError, LabConfig
from pdtm_ros.io.files import write_text_atomic

NODE_ORDER = ("recorder", "building", "hydraulic_actuators", "actuator_controller", "pdtc")
# --plant bridge: the lab device (a plain process) and the hardware_bridge node replace the emulated plant
BRIDGE_PLANT = {"building": "lab_device", "hydraulic_actuators": "hardware_bridge"}
PLANT_TOPICS = ("/actuators/force", "/building/position")  # between the emulated plant's two nodes only
CHECKPOINT_FILE = "pdtc_checkpoint.json"  # OUT/...: the PDTC's per-step checkpoint (realistic AC)
LAUNCHER_FILE = "launcher.pid"  # OUT/...: the running launcher, for pdtm rig --resume
LOST_FILE = "pdtc_lost"  # OUT/...: present while the launcher waits for a restarted PDTC


def rig_nodes(ac: str, plant: str = "ros") -> list[str]:
    """Nodes of a rig, in start order (the recorder first, the PDTC last)."""
    if ac == "ideal":
        return ["recorder", "building", "pdtc"]
    return [BRIDGE_PLANT.get(n, n) if plant == "bridge" else n for n in NODE_ORDER]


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
    from pdtm_ros.nodes.dds import localhost_profile_env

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
    hosts: dict = field(default_factory=dict)  # netns -> multihost.Host; empty: every node here
    plant: str = "ros"
    device_socket: socket.socket | None = None  # --plant bridge: the lab device's bound socket
    failure: str | None = None
    interrupted: str | None = None
    cpu: dict[str, float] = field(default_factory=dict)
    pdtc_lost: float | None = None  # monotonic s since the PDTC died (waiting for pdtm rig --resume)
    pdtc_restarts: int = 0
    cpu_done: float = 0.0  # CPU s of node processes that have been replaced

    @property
    def bag_path(self) -> Path:
        return self.out / "bag"

    def params_file(self) -> Path:
        return self.out / "params.yaml"

    def host_of(self, node: str):
        return next((h for h in self.hosts.values() if node in h.nodes), None)

    def start(self) -> None:
        (self.out / "logs").mkdir(parents=True, exist_ok=True)
        self.params_file().write_text(self.cfg.to_params_yaml())
        for name in rig_nodes(self.ac, self.plant):
            self._spawn(name, self.out / "logs" / f"{name}.log")
        if self.device_socket is not None:
            self.device_socket.close()  # the device holds it now

    def _spawn(self, name: str, log: Path, ros_args: tuple = ()) -> None:
        fh = open(log, "wb")
        cmd = [sys.executable, "-m", f"pdtm_ros.nodes.{name}", "--ros-args",
               "--params-file", str(self.params_file()), *ros_args]
        env, host = self.env, self.host_of(name)
        if host is not None:
            cmd, env = host.command(cmd), host.env(self.env)
        fds = ()
        if name == "lab_device":  # not a ROS node: it serves the socket bound for it
            fds = (self.device_socket.fileno(),)
            cmd = [sys.executable, "-m", "pdtm_ros.hil.device", "--params-file", str(self.params_file()),
                   "--listen-fd", str(fds[0])]
        popen = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                 env=env, preexec_fn=_child_setup(name), pass_fds=fds)
        fh.close()
        self.procs[name] = NodeProcess(name, popen, log)

    def resumable(self) -> bool:
        """A dead PDTC can be started again from its checkpoint (realistic AC, one step done)."""
        return self.ac == "realistic" and (self.out / CHECKPOINT_FILE).is_file()

    def lose_pdtc(self, step: int) -> str:
        """The PDTC died: keep the lab holding and wait for pdtm rig --resume; the message to show."""
        p = self.procs["pdtc"]
        self.pdtc_lost = time.monotonic()
        self.cpu_done += p.cpu_seconds() or 0.0
        write_text_atomic(self.out / LOST_FILE, f"{p.popen.returncode}\n")
        return (f"node 'pdtc' died (exit code {p.popen.returncode}) at step {step}; last lines of {p.log_path}:\n"
                f"{p.tail(6)}\nthe lab holds; continue the test with: pdtm rig --resume {self.out}")

    def restart_pdtc(self) -> None:
        """Start the PDTC again from its checkpoint (nodes/pdtc.py, pdtc.resume)."""
        self.pdtc_restarts += 1
        resume = self.out / "params.resume.yaml"  # after params.yaml: its pdtc.resume wins
        resume.write_text("pdtc:\n  ros__parameters:\n    resume: true\n")
        self._spawn("pdtc", self.out / "logs" / f"pdtc.restart-{self.pdtc_restarts}.log",
                    ("--params-file", str(resume)))
        self.pdtc_lost = None
        (self.out / LOST_FILE).unlink(missing_ok=True)

    def dead_node(self) -> NodeProcess | None:
        """A node that exited although the test is not over (the PDTC may end with code 0 when done)."""
        for p in self.procs.values():
            code = p.popen.poll()
            if code is None:
                continue
            if p.name == "pdtc" and (code == 0 or self.pdtc_lost is not None):
                continue
            return p
        return None

    def stop_all(self, grace: float = 8.0) -> None:
        """SIGINT every node (the lab device after the bridge has said STOP to it, the recorder last),
        escalate to SIGTERM then SIGKILL; reap them all."""
        last = ("lab_device", "recorder")
        for group in ([n for n in reversed(list(self.procs)) if n not in last], ["lab_device"], ["recorder"]):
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

        from pdtm_ros.nodes.common import LATCHED_QOS, STEP_QOS, T_DIAGNOSTICS, T_INTERLOCK, T_STATUS

        self.rclpy = rclpy
        rclpy.init(args=[], signal_handler_options=rclpy.SignalHandlerOptions.NO)
        self.node = rclpy.create_node("pdtm_rig_watcher")
        self.status = "starting"
        self.detail = ""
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
            timeout: float | None = None, hosts: list[str] | None = None,
            host_shm: bool = False, plant: str = "ros", link: str | None = None,
            pdtc_wait: float = 600.0, hold_timeout: float | None = None) -> tuple[int, dict]:
    """Run the rig to the end; returns (exit code, result dict). result.json is written in ``out``.

    ``hosts``: ``NODE=NETNS`` placements (``lab`` = every node but the PDTC), see :mod:`.multihost`;
    ``host_shm``: shared memory between the nodes of one host (UDP between hosts all the same).
    ``plant`` 'bridge': a lab device process behind the hardware link (``link`` tcp | udp) instead of
    the emulated building and hydraulic_actuators nodes.  ``pdtc_wait``: s to wait for pdtm rig --resume
    after the PDTC died (see the module doc).  ``hold_timeout``: end the rig when the PDTC has held (paused,
    e.g. on a trip) this many s without going on — for runs with no operator (pdtm rehearse)."""
    from tqdm import tqdm

    if plant == "bridge" and ac != "realistic":
        raise ConfigError("--plant bridge: needs --ac realistic (the lab device runs the servo-rate plant)")
    if plant != "bridge" and link is not None:
        raise ConfigError("--link: only with --plant bridge")
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"--out {out}: exists and is not empty; choose a new directory (runs never overwrite)")
    if host_shm and not hosts:
        raise ConfigError("--host-shm applies to a multi-host rig only: give the --host placements too")
    if hosts and plant == "bridge":
        raise ConfigError("--host with --plant bridge: not supported (the lab device is reached on 127.0.0.1); "
                          "run the multi-host rig with the emulated plant nodes")
    env = ros_environment()
    cfg = cfg.with_overrides(clock_mode=clock, ac_mode=ac, record=True)
    cfg.sections["recorder"]["output"] = str((out / "bag").resolve())
    if ac == "realistic":
        cfg.sections["pdtc"]["checkpoint"] = str((out / CHECKPOINT_FILE).resolve())
    device_socket = bridge_setup(cfg, link) if plant == "bridge" else None
    # Sim clock: the lockstep runs on the tick stamps of the messages, and the recorder stamps the bag with
    # them (see nodes/recorder.py); no node needs rclpy's own /clock reader, which would cost one more
    # delivery and callback per servo tick.
    run = RigRun(cfg, out, ac, clock, env, plant=plant, device_socket=device_socket)
    if hosts:
        from pdtm_ros.launch.multihost import plan_hosts

        run.hosts = plan_hosts(hosts, rig_nodes(ac, plant), out / "dds", shm=host_shm)
    _write_domain(out, env["ROS_DOMAIN_ID"])  # only once the rig is sure to start: a refused rig writes nothing
    if not quiet:
        print(f"pdtm rig: ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}; operator commands: pdtm pause|resume|estop|reset|status "
              f"{out}", file=sys.stderr)
    write_text_atomic(out / LAUNCHER_FILE, f"{os.getpid()}\n")
    stop_signal: list[str] = []
    resume_asked: list[int] = []

    def on_signal(signum, _frame):
        stop_signal.append(signal.Signals(signum).name)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    old[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, lambda *_: resume_asked.append(1))
    watcher = None
    t0 = time.monotonic()
    try:
        watcher = _make_watcher(run)  # first, so that it has discovered the nodes before a short test ends
        run.start()
        bar = tqdm(total=None, unit="step", desc=f"rig ({clock} clock, {ac} AC)", disable=quiet, mininterval=0.5)
        last = 0
        held_since = None  # monotonic s since the PDTC holds (paused)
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
            if dead is not None and dead.name == "pdtc" and run.resumable():
                bar.write(f"pdtm rig: {run.lose_pdtc(watcher.step)} (within {pdtc_wait:.0f} s)", file=sys.stderr)
                dead = None
            if run.pdtc_lost is not None:
                if resume_asked:
                    bar.write(f"pdtm rig: restarting the PDTC from {out / CHECKPOINT_FILE}", file=sys.stderr)
                    run.restart_pdtc()
                elif time.monotonic() - run.pdtc_lost > pdtc_wait:
                    run.failure = (f"node 'pdtc' died at step {watcher.step} and was not resumed within "
                                   f"{pdtc_wait:.0f} s (pdtm rig --resume {out})")
                    break
            resume_asked.clear()
            if dead is not None:
                code = dead.popen.returncode
                run.failure = (f"node '{dead.name}' died (exit code {code}) at step {watcher.step}; "
                               f"last lines of {dead.log_path}:\n{dead.tail()}")
                break
            held_since = (held_since or time.monotonic()) if watcher.status == "paused" else None
            if hold_timeout is not None and held_since is not None and time.monotonic() - held_since > hold_timeout:
                run.failure = (f"the PDTC held for {hold_timeout:.0f} s at step {watcher.step} and nobody let it go "
                               f"on ({watcher.detail})")
                break
            if timeout is not None and time.monotonic() - t0 > timeout:
                run.failure = f"rig timed out after {timeout:.0f} s at step {watcher.step}"
                break
        bar.close()
    finally:
        test_wall = time.monotonic() - t0
        run.cpu = {n: c / test_wall for n, p in run.procs.items() if (c := p.cpu_seconds()) is not None}
        if "pdtc" in run.cpu:
            run.cpu["pdtc"] += run.cpu_done / test_wall
        run.stop_all()
        (out / LOST_FILE).unlink(missing_ok=True)
        if watcher is not None:
            watcher.spin(0.3)
            reports = dict(watcher.reports)
            watcher.close()
        else:
            reports = {}
        for s, h in old.items():
            signal.signal(s, h)
    wall = time.monotonic() - t0
    placement = {ns: {"address": h.address, "nodes": h.nodes, "dds_profile": str(h.profile)}
                 for ns, h in run.hosts.items()}
    if run.failure or run.interrupted:
        result = {"status": "aborted", "reason": run.failure or run.interrupted, "ac": ac, "clock": clock,
                  "bag": str(run.bag_path), "wall_time_s": wall, "node_reports": reports}
        if placement:
            result["hosts"] = placement
        _finish(out, result)
        return 1, result
    result = rig_result(cfg, run.bag_path, ac, clock, wall, reports)
    result["cpu_share"] = run.cpu
    if run.pdtc_restarts:
        result["pdtc_restarts"] = run.pdtc_restarts
    if placement:
        result["hosts"] = placement
    if result["status"] != "completed":
        result["reason"] = f"the bag says {result.get('bag_status')!r}: {custom_reason(run.bag_path)}"
    _finish(out, result)
    return (0 if result["status"] == "completed" else 1), result


def _finish(out: Path, result: dict) -> None:
    """result.json, then the launcher's pid file goes (pdtm rig --resume waits for that order)."""
    from pdtm_ros.io.results import write_outputs

    write_outputs(out, result)
    (out / LAUNCHER_FILE).unlink(missing_ok=True)


def _make_watcher(run: RigRun):
    """The launcher's watcher, on the recorder's host (the lab's console) in a multi-host rig."""
    host = run.host_of("recorder")
    if host is None:
        return _Watcher(run.env)
    from pdtm_ros.launch.multihost import NetnsWatcher

    return NetnsWatcher(lambda: _Watcher(host.env(run.env)), host.netns)


def bridge_setup(cfg: LabConfig, link: str | None) -> socket.socket:
    """--plant bridge: bind the lab device's socket on 127.0.0.1 (handed to the device process, so the
    port is known before either end starts), point the bridge at it, and record only the topics that
    exist without the emulated plant."""
    from pdtm_ros.hil.link import listener
    from pdtm_ros.nodes.common import rig_topics
    from pdtm_ros.params import assembly

    assembly.refuse_daq_faults(assembly.make_fault_plan(cfg, cfg.n_floors))
    hb = cfg.sections["hardware_bridge"]
    hb["link"] = link or hb["link"]
    if hb["drop_every"] and hb["link"] != "udp":
        raise ConfigError("hardware_bridge.drop_every: datagram loss is a UDP fault; use --link udp")
    sock = listener(hb["link"], "127.0.0.1", 0)
    hb.update(host="127.0.0.1", port=sock.getsockname()[1], floors=cfg.n_floors)
    rec = cfg.sections["recorder"]
    rec["topics"] = [t for t in (rec["topics"] or list(rig_topics(cfg))) if t not in PLANT_TOPICS]
    return sock


def _write_domain(out: Path, domain: str) -> None:
    """OUT/ros_domain_id: the rig's DDS domain, for the operator commands (pdtm pause OUT, ...)."""
    from pdtm_ros.launch.operator import DOMAIN_FILE

    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / DOMAIN_FILE, f"{domain}\n")


def _launcher_of(out: Path) -> int | None:
    """pid of the `pdtm rig` that is running with output ``out`` (None: none is)."""
    try:
        pid = int((out / LAUNCHER_FILE).read_text())
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except (OSError, ValueError):
        return None
    return pid if b"rig" in cmd else None  # (a stale file's pid reused by another program: not a rig)


def request_resume(out: Path, quiet: bool = False, timeout: float | None = None) -> int:
    """`pdtm rig --resume OUT`: have the running rig of OUT start its PDTC again from the checkpoint,
    then follow the test to its end; exit code 0 if it completed.  ConfigError when there is nothing
    to resume."""
    from pdtm_ros.io.checkpoint import CheckpointError, read

    out = Path(out)
    pid = _launcher_of(out)
    if pid is None:
        done = out / "result.json"
        if done.is_file():
            raise ConfigError(f"--resume {out}: that rig has ended (result.json says "
                              f"{json.loads(done.read_text()).get('status')!r}); nothing to resume")
        raise ConfigError(f"--resume {out}: no `pdtm rig` is running with that output directory. Only a PDTC "
                          "that died inside a running rig can be resumed: the emulated specimen's state goes with "
                          "the rig's processes, so a whole-rig restart starts the test again")
    if not (out / LOST_FILE).exists():
        raise ConfigError(f"--resume {out}: its PDTC is running (pdtm status {out}); nothing to resume")
    try:
        ck = read(out / CHECKPOINT_FILE)
    except CheckpointError as exc:
        raise ConfigError(f"--resume: {exc}") from None
    if not quiet:
        print(f"pdtm rig: resuming {out} after step {ck['step']}/{ck['steps']}", file=sys.stderr)
    os.kill(pid, signal.SIGUSR1)
    t0 = time.monotonic()
    while _launcher_of(out) == pid:  # the launcher ends with the test
        if timeout is not None and time.monotonic() - t0 > timeout:
            raise ConfigError(f"--resume {out}: the rig did not finish within {timeout:.0f} s (it runs on)")
        time.sleep(0.5)
    result = json.loads((out / "result.json").read_text()) if (out / "result.json").is_file() else {}
    if not quiet:
        print(f"pdtm rig: {out}: {result.get('status', 'no result.json')}"
              + (f" ({result['reason']})" if result.get("reason") else ""), file=sys.stderr)
    return 0 if result.get("status") == "completed" else 1


def custom_reason(bag: Path) -> str:
    from pdtm_ros.io.bag import custom_data

    return custom_data(bag).get("pdtm.reason", "no reason recorded")


def _late_ticks(reports: dict) -> int | None:
    vals = [int(r["late ticks"]) for r in reports.values() if "late ticks" in r]
    return sum(vals) if vals else None


def rig_result(cfg: LabConfig, bag: Path, ac: str, clock: str, wall: float, reports: dict) -> dict:
    """result.json of a rig run: the fields of `pdtm simulate`, from the bag, plus timing figures."""
    from pdtm_ros.params import assembly
    from pdtm_ros.io.bag import custom_data
    from pdtm_ros.io.history import history_from_bag
    from pdtm_ros.io.results import summarise

    test = assembly.make_test(cfg, ac)
    hist = history_from_bag(bag, cfg.n_floors, test.servo_rate_hz)
    if ac == "realistic":
        rep = reports.get("hydraulic_actuators") or reports.get("hardware_bridge", {})
        test.actuators.saturated_ticks = int(rep.get("valve saturated ticks", 0))
        test.actuators.stroke_exceeded = int(rep.get("stroke exceeded ticks", 0))
    result = summarise(test, hist, ac, wall, cfg)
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
        bridge = reports.get("hardware_bridge")
        if bridge is not None:
            result["bridge"] = {"link": bridge.get("link"), **{
                key.replace(" ", "_"): float(bridge[key]) for key in
                ("round trip p50 s", "round trip p99 s", "round trips", "resends", "frames rejected",
                 "device late ticks", "device waits for a current") if key in bridge}}
    if result["status"] == "completed" and meta.get("pdtm.status") != "completed":
        result["status"] = "aborted"
    if np.isnan(result["peak_displacement"]).any():
        result["status"] = "aborted"
    return result
