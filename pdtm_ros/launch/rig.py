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

from pdtm_ros.interfaces import PLANT_TOPICS, RESULT_TOPICS, recorded_topics
from pdtm_ros.platform.dds import remove_dead_shm
from pdtm_ros.platform.scheduling import RT_ENV, realtime_options, stat_cpu_seconds, thread_usage, usage_by_kind
from pdtm_ros.params.config import ConfigError, LabConfig
from pdtm_ros.io.files import write_text_atomic
from pdtm_ros.hil.generic_client_site import SITE_READY

NODE_ORDER = ("recorder", "building", "hydraulic_actuators", "actuator_controller", "pdtc")
# --plant bridge: the lab device (a plain process) and the hardware_bridge node replace the emulated plant
BRIDGE_PLANT = {"building": "lab_device", "hydraulic_actuators": "hardware_bridge"}
CHECKPOINT_FILE = "pdtc_checkpoint.json"  # OUT/...: the PDTC's per-step checkpoint (realistic AC)
LAUNCHER_FILE = "launcher.pid"  # OUT/...: the running launcher, for pdtm rig --resume
LOST_FILE = "pdtc_lost"  # OUT/...: present while the launcher waits for a restarted PDTC


COMPOSE_MODES = ("plant", "none", "all")
# process name of the container of each compose mode, and the nodes it would host
CONTAINERS = {"plant": ("plant", ("building", "hydraulic_actuators")),
              "all": ("lab", ("pdtc", "actuator_controller", "hydraulic_actuators", "building", "hardware_bridge"))}


def rig_nodes(ac: str, plant: str = "ros", controller: str = "pdtc") -> list[str]:
    """Nodes of a rig, in start order (the recorder first, the PDTC last); ``controller`` 'site_server':
    the OpenSees site (pdtm site) in the PDTC's place."""
    if ac == "ideal":
        return ["recorder", "building", controller]
    return [controller if n == "pdtc" else BRIDGE_PLANT.get(n, n) if plant == "bridge" else n for n in NODE_ORDER]


def rig_processes(ac: str, plant: str = "ros", compose: str = "none",
                  controller: str = "pdtc") -> list[tuple[str, tuple[str, ...]]]:
    """(process name, the nodes it hosts) of a rig, in start order.  ``compose`` 'none': one process per
    node; 'plant': building + hydraulic_actuators in one ``lab_container`` process named ``plant`` (the
    specimen and the actuators bolted to it; nothing to compose with --plant bridge or the ideal AC, which
    has no actuators node); 'all': every node but the recorder (and the lab device, not a ROS node) in one
    process named ``lab``."""
    if compose not in COMPOSE_MODES:
        raise ConfigError(f"--compose {compose!r}: choose one of {', '.join(COMPOSE_MODES)}")
    nodes = rig_nodes(ac, plant, controller)
    hosted = [n for n in nodes if compose != "none" and n in CONTAINERS[compose][1]]
    if len(hosted) < 2:
        return [(n, (n,)) for n in nodes]
    name = CONTAINERS[compose][0]
    out, placed = [], False
    for n in nodes:
        if n not in hosted:
            out.append((n, (n,)))
        elif not placed:
            out.append((name, tuple(hosted)))
            placed = True
    return out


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
    from pdtm_ros.platform.dds import localhost_profile_env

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
NICE = {"recorder": 10, "console": 10, "foxglove": 10}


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
    nodes: tuple[str, ...] = ()  # the ROS nodes it hosts (a lab_container: several)
    cpu_seen: float | None = None  # its CPU time (s) when the launcher last looked (sample_cpu)

    def __post_init__(self):
        self.nodes = self.nodes or (self.name,)

    def describe(self) -> str:
        """'node 'x'' or, for a container, 'process 'plant' (nodes building, hydraulic_actuators)'."""
        if self.nodes == (self.name,):
            return f"node '{self.name}'"
        return f"process '{self.name}' (nodes {', '.join(self.nodes)})"

    def alive(self) -> bool:
        return self.popen.poll() is None

    def cpu_seconds(self) -> float | None:
        """User + system CPU time (s) the node has used so far (Linux /proc)."""
        try:
            return stat_cpu_seconds(Path(f"/proc/{self.popen.pid}/stat").read_text())
        except OSError:
            return None

    def sample_cpu(self) -> None:
        """Keep :meth:`cpu_seconds` as of now (a process that exits is gone from /proc once reaped)."""
        cpu = self.cpu_seconds()
        if cpu is not None:
            self.cpu_seen = cpu

    def tail(self, lines: int = 12) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])


class PhaseThreads:
    """Where each node process's CPU goes in the test phase: every ``EVERY`` s from the PDTC's first completed
    step to its ``done`` (:meth:`sample`, from the supervisor's poll), each thread's CPU time and context
    switches (/proc, :func:`pdtm_ros.platform.scheduling.thread_usage`); :meth:`report` gives, per process, what
    its threads used between its first and its last sample, by thread kind (``main``: the executor, the
    nodes' Python and their synchronous DDS writes; ``dds.shm.#``, ``dds.ev.#``, ...: Fast DDS's threads),
    and that window's servo ticks.  A process started again (a resumed PDTC) counts from its new start.  The
    first call after the phase has ended samples once more, so that a phase shorter than ``EVERY`` (a fast
    machine, a short motion) still has its window."""

    EVERY = 0.5  # s between samples (~50 small /proc reads each)

    def __init__(self):
        self.first: dict[str, tuple[float, int, dict]] = {}  # process -> (monotonic s, pid, thread_usage)
        self.last: dict[str, tuple[float, dict]] = {}  # process -> (monotonic s, thread_usage), of first's pid
        self.next_at = 0.0
        self.ended = False  # the phase's last sample is taken

    def sample(self, procs: dict[str, "NodeProcess"], in_phase: bool) -> None:
        now = time.monotonic()
        if not in_phase:
            if self.first and not self.ended:  # the phase has just ended: its last sample
                self.ended = True
                self._take(procs, now)
            return
        if now < self.next_at:
            return
        self.next_at = now + self.EVERY
        self._take(procs, now)

    def _take(self, procs: dict[str, "NodeProcess"], now: float) -> None:
        for name, p in procs.items():
            use = thread_usage(p.popen.pid) if p.alive() else {}
            if not use:
                continue
            if name not in self.first or self.first[name][1] != p.popen.pid:
                self.first[name] = (now, p.popen.pid, use)
            self.last[name] = (now, use)

    def report(self, ticks_per_s: float | None) -> dict:
        """process -> {``window_s``, ``servo_ticks`` (the window's, at the test phase's rate; realistic AC),
        ``threads``: kind -> {``cpu_s``, ``voluntary_switches``, ``involuntary_switches``}}; processes sampled
        once or not at all are left out."""
        out = {}
        for name, (t0, _pid, before) in self.first.items():
            t1, after = self.last[name]
            if t1 <= t0:
                continue
            entry = {"window_s": round(t1 - t0, 3)}
            if ticks_per_s:
                entry["servo_ticks"] = round((t1 - t0) * ticks_per_s)
            entry["threads"] = usage_by_kind(before, after)
            out[name] = entry
        return out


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
    compose: str = "none"  # see rig_processes
    device_socket: socket.socket | None = None  # --plant bridge: the lab device's bound socket
    failure: str | None = None
    interrupted: str | None = None
    cpu: dict[str, float] = field(default_factory=dict)  # CPU s of each node process still there at the end
    pdtc_lost: float | None = None  # monotonic s since the PDTC died (waiting for pdtm rig --resume)
    pdtc_restarts: int = 0
    controller: str = "pdtc"  # the node in the PDTC's place: pdtc, or site_server (pdtm site)
    site_socket: socket.socket | None = None  # pdtm site: the bound listening socket the site_server serves
    started_at: float = 0.0  # time.time() at the start (what shared memory its dead processes left is newer)
    shm_removed: int = 0  # Fast DDS segments and ports of dead processes (its killed nodes') removed at the end
    threads: PhaseThreads = field(default_factory=PhaseThreads)  # the node processes' threads in the test phase

    @property
    def bag_path(self) -> Path:
        return self.out / "bag"

    def params_file(self) -> Path:
        return self.out / "params.yaml"

    def host_of(self, node: str):
        return next((h for h in self.hosts.values() if node in h.nodes), None)

    def processes(self) -> list[tuple[str, tuple[str, ...]]]:
        """(process name, nodes) in start order; a container's nodes must share a host (ConfigError)."""
        procs = rig_processes(self.ac, self.plant, self.compose, self.controller)
        for name, nodes in procs:
            where = {getattr(self.host_of(n), "netns", None) for n in nodes}
            if len(where) > 1:
                raise ConfigError(f"--compose {self.compose}: the nodes of process '{name}' ({', '.join(nodes)}) "
                                  "are placed on different --host namespaces; one process runs on one host: "
                                  "place them together or use --compose none")
        return procs

    def process_of(self, node: str) -> NodeProcess:
        return next(p for p in self.procs.values() if node in p.nodes)

    def start(self) -> None:
        from pdtm_ros.launch.operator import write_token
        from pdtm_ros.interfaces import TOKEN_ENV

        self.started_at = time.time()
        (self.out / "logs").mkdir(parents=True, exist_ok=True)
        self.env = {**self.env, TOKEN_ENV: str(write_token(self.out))}  # the nodes' operator authorization
        self.params_file().write_text(self.cfg.to_params_yaml())
        for name, nodes in self.processes():
            self._spawn(name, self.out / "logs" / f"{name}.log", nodes=nodes)
        for sock in (self.device_socket, self.site_socket):
            if sock is not None:
                sock.close()  # the device / the site_server holds it now

    def _spawn(self, name: str, log: Path, ros_args: tuple = (), nodes: tuple[str, ...] = ()) -> None:
        fh = open(log, "wb")
        nodes = nodes or (name,)
        module = [f"pdtm_ros.nodes.{name}"] if nodes == (name,) else \
            ["pdtm_ros.nodes.lab_container", "--nodes", ",".join(nodes)]
        cmd = [sys.executable, "-m", *module, "--ros-args", "--params-file", str(self.params_file()), *ros_args]
        for node in nodes:  # a container's log holds its nodes' lines: logs/<node>.log points at it
            if node != name:
                (log.parent / f"{node}.log").symlink_to(log.name)
        env, host = self.env, self.host_of(nodes[0])
        if host is not None:
            cmd, env = host.command(cmd), host.env(self.env)
        fds = ()
        if name == "lab_device":  # not a ROS node: it serves the socket bound for it
            fds = (self.device_socket.fileno(),)
            cmd = [sys.executable, "-m", "pdtm_ros.hil.device", "--params-file", str(self.params_file()),
                   "--listen-fd", str(fds[0])]
        if name == "site_server":  # serves the socket pdtm site bound (nodes/site_server.py)
            fds = (self.site_socket.fileno(),)
            env = {**env, "PDTM_SITE_FD": str(fds[0])}
        popen = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                 env=env, preexec_fn=_child_setup(name), pass_fds=fds)
        fh.close()
        self.procs[name] = NodeProcess(name, popen, log, nodes)

    def resumable(self) -> bool:
        """A dead PDTC can be started again from its checkpoint (realistic AC, one step done, the PDTC a
        process of its own: a container that hosted it took the lab's nodes with it)."""
        return self.ac == "realistic" and "pdtc" in self.procs and (self.out / CHECKPOINT_FILE).is_file()

    def lose_pdtc(self, step: int) -> str:
        """The PDTC died: keep the lab holding and wait for pdtm rig --resume; the message to show."""
        p = self.procs["pdtc"]
        self.pdtc_lost = time.monotonic()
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
        """A node process that exited although the test is not over (the PDTC's may end with code 0 when done)."""
        for p in self.procs.values():
            code = p.popen.poll()
            if code is None:
                continue
            if self.controller in p.nodes and (code == 0 or (p.name == self.controller and self.pdtc_lost is not None)):
                continue
            return p
        return None

    def stop_all(self, grace: float = 8.0, recorder_grace: float = 20.0) -> None:
        """SIGINT every node (the lab device after the bridge has said STOP to it, the recorder last),
        escalate to SIGTERM then SIGKILL; reap them all.  The recorder gets ``recorder_grace`` s: on a busy
        machine it takes what is still queued for it (up to 6 s), waits for its readers' acks (3 s) and
        compresses the bag's last chunks before it closes the bag."""
        last = ("lab_device", "recorder")
        for group in ([n for n in reversed(list(self.procs)) if n not in last], ["lab_device"], ["recorder"]):
            procs = [self.procs[n] for n in group if n in self.procs]
            for p in procs:
                if p.alive():
                    p.popen.send_signal(signal.SIGINT)
            deadline = time.monotonic() + (recorder_grace if group == ["recorder"] else grace)
            for sig in (signal.SIGTERM, signal.SIGKILL):
                while time.monotonic() < deadline and any(p.alive() for p in procs):
                    time.sleep(0.05)
                for p in procs:
                    if p.alive():
                        p.popen.send_signal(sig)
                deadline = time.monotonic() + 3.0
            for p in procs:
                p.popen.wait()
        # a node process killed (or crashed) left its Fast DDS shared memory: gone with it now
        self.shm_removed += remove_dead_shm(self.started_at)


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

        from pdtm_ros.interfaces import T_DIAGNOSTICS, T_INTERLOCK, T_STATUS
        from pdtm_ros.ros.qos import LATCHED_QOS, STEP_QOS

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
        self.site_ready = False  # pdtm site: the site_server said it can take the client's first step
        # the test phase (start-up and shut-down apart): (monotonic s, step) of the PDTC's first status after a
        # completed step, and monotonic s of its 'done'
        self.first_step: tuple[float, int] | None = None
        self.done_at: float | None = None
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
        if self.first_step is None and self.step >= 1:
            self.first_step = (time.monotonic(), self.step)
        if st.message == "done" and self.done_at is None:
            self.done_at = time.monotonic()
        self.detail = vals.get("detail", "")
        self.site_ready = self.site_ready or self.detail == SITE_READY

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


@dataclass
class Outcome:
    """How a rig run ended: ``kind`` 'done' (the PDTC finished its last step), 'failed' or 'interrupted'."""

    kind: str
    reason: str | None = None


class RigSupervisor:
    """Watches a started rig (a :class:`RigRun` and the launcher's :class:`_Watcher`): each :meth:`poll` spins
    the watcher for 0.1 s, tells the operator what happened and returns None while the test goes on, or
    the :class:`Outcome` that ends it.  A dead PDTC that can resume (see the module doc) is not an end: the
    supervisor waits ``pdtc_wait`` s for ``pdtm rig --resume`` (``resume_asked``, set by SIGUSR1)."""

    def __init__(self, run: "RigRun", watcher, stop_signal: list, resume_asked: list, quiet: bool = False,
                 timeout: float | None = None, pdtc_wait: float = 600.0, hold_timeout: float | None = None,
                 t0: float | None = None, news=None, on_ready=None):
        from tqdm import tqdm

        self.run, self.watcher = run, watcher
        self.stop_signal, self.resume_asked = stop_signal, resume_asked
        self.timeout, self.pdtc_wait, self.hold_timeout = timeout, pdtc_wait, hold_timeout
        self.bar = tqdm(total=None, unit="step", desc=f"rig ({run.clock} clock, {run.ac} AC)", disable=quiet,
                        mininterval=0.5)
        self.t0 = time.monotonic() if t0 is None else t0  # (monotonic s) the timeout counts from here
        self.last = 0
        self.held_since: float | None = None  # monotonic s since the PDTC holds (paused)
        self.news = news  # () -> lines to tell (the console's and Foxglove bridge's)
        self.on_ready = on_ready  # pdtm site: called once the site can take its client's first step

    def say(self, text: str) -> None:
        self.bar.write(f"pdtm rig: {text}", file=sys.stderr)

    def poll(self) -> Outcome | None:
        self.watcher.spin(0.1)
        for p in self.run.procs.values():
            p.sample_cpu()
        w = self.watcher
        self.run.threads.sample(self.run.procs, w.first_step is not None and w.done_at is None)
        self._progress()
        if self.on_ready is not None and self.watcher.site_ready:
            self.on_ready()
            self.on_ready = None
        for check in (self._interrupted, self._pdtc_done, self._dead_or_lost, self._held_too_long, self._timed_out):
            outcome = check()
            if outcome is not None:
                return outcome
        return None

    def close(self) -> None:
        self.bar.close()

    def _progress(self) -> None:
        w = self.watcher
        for note in self.news() if self.news else ():
            self.say(note)
        for event in w.events:
            self.say(f"{event} (operator commands: pdtm status|reset|resume {self.run.out})")
        w.events.clear()
        if w.steps and self.bar.total is None:
            self.bar.total = w.steps
        if w.step != self.last:
            self.bar.update(w.step - self.last)
            self.last = w.step
            late = _late_ticks(w.reports)
            if late is not None:
                self.bar.set_postfix(late_ticks=late)

    def _interrupted(self) -> Outcome | None:
        return Outcome("interrupted", f"launcher received {self.stop_signal[0]}") if self.stop_signal else None

    def _pdtc_done(self) -> Outcome | None:
        # the PDTC exits by itself, with code 0, only when its last step is done
        return Outcome("done") if self.run.process_of(self.run.controller).popen.poll() == 0 else None

    def _dead_or_lost(self) -> Outcome | None:
        run, step = self.run, self.watcher.step
        dead = run.dead_node()
        if dead is not None and dead.name == "pdtc" and run.resumable():
            self.say(f"{run.lose_pdtc(step)} (within {self.pdtc_wait:.0f} s)")
            dead = None
        outcome = None
        if run.pdtc_lost is not None:
            if self.resume_asked:
                self.say(f"restarting the PDTC from {run.out / CHECKPOINT_FILE}")
                run.restart_pdtc()
            elif time.monotonic() - run.pdtc_lost > self.pdtc_wait:
                outcome = Outcome("failed", f"node 'pdtc' died at step {step} and was not resumed within "
                                            f"{self.pdtc_wait:.0f} s (pdtm rig --resume {run.out})")
        self.resume_asked.clear()
        if outcome is None and dead is not None and run.controller == "site_server" \
                and "site_server" in dead.nodes and self.watcher.status == "aborted":
            self.watcher.spin(0.2)
            outcome = Outcome("failed", self.watcher.detail)  # the site refused its client: the one-line reason
        if outcome is None and dead is not None:
            outcome = Outcome("failed", f"{dead.describe()} died (exit code {dead.popen.returncode}) at step "
                                        f"{step}; last lines of {dead.log_path}:\n{dead.tail()}")
        return outcome

    def _held_too_long(self) -> Outcome | None:
        w = self.watcher
        self.held_since = (self.held_since or time.monotonic()) if w.status == "paused" else None
        if self.hold_timeout is not None and self.held_since is not None and \
                time.monotonic() - self.held_since > self.hold_timeout:
            return Outcome("failed", f"the PDTC held for {self.hold_timeout:.0f} s at step {w.step} and nobody let "
                                     f"it go on ({w.detail})")
        return None

    def _timed_out(self) -> Outcome | None:
        if self.timeout is not None and time.monotonic() - self.t0 > self.timeout:
            return Outcome("failed", f"rig timed out after {self.timeout:.0f} s at step {self.watcher.step}")
        return None


def run_rig(cfg: LabConfig, out: Path, ac: str, clock: str, quiet: bool = False,
            timeout: float | None = None, hosts: list[str] | None = None,
            host_shm: bool = False, plant: str = "ros", link: str | None = None,
            pdtc_wait: float = 600.0, hold_timeout: float | None = None, site: socket.socket | None = None,
            on_ready=None, console: tuple[str, int] | None = None, foxglove: int | None = None,
            compose: str = "plant") -> tuple[int, dict]:
    """Run the rig to the end; returns (exit code, result dict). result.json is written in ``out``.

    ``hosts``: ``NODE=NETNS`` placements (``lab`` = every node but the PDTC), see :mod:`.multihost`;
    ``host_shm``: shared memory between the nodes of one host (UDP between hosts all the same).
    ``plant`` 'bridge': a lab device process behind the hardware link (``link`` tcp | udp) instead of
    the emulated building and hydraulic_actuators nodes.  ``pdtc_wait``: s to wait for pdtm rig --resume
    after the PDTC died (see the module doc).  ``hold_timeout``: end the rig when the PDTC has held (paused,
    e.g. on a trip) this many s without going on — for runs with no operator (pdtm rehearse).  ``site``: a
    bound listening socket: the site_server node (OpenSees's genericClient site, pdtm site) serves it in the
    PDTC's place; ``on_ready()`` is called once the site can take the client's first step.  ``console``:
    (bind address, port) of a `pdtm console` of the rig, started with it (its URL with the operator token is
    printed); ``foxglove``: the port of a Foxglove WebSocket bridge of the rig's topics (127.0.0.1).  Both run
    off the loop (nice 10) and end with the rig; neither one's death stops the test.  ``compose``: which
    nodes share a process (:func:`rig_processes`)."""
    controller = "pdtc" if site is None else "site_server"
    rig_processes(ac, plant, compose, controller)  # a bad mode says so before anything starts
    if os.environ.get(RT_ENV):
        try:
            rt = realtime_options(os.environ[RT_ENV])
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        rate = float(cfg.shared["servo_rate_hz"])
        if clock == "real" and "fifo" in rt and not rt.get("loop") and rate > 1024 and (os.cpu_count() or 1) <= 2:
            print(f"pdtm rig: warning: {RT_ENV}={os.environ[RT_ENV]} at {rate:g} Hz on {os.cpu_count()} CPUs: the AC's "
                  "and the plant's real-time threads can leave the PDTC and the recorder no CPU (the AC's watchdogs "
                  f"trip); add ',loop' to {RT_ENV} to give the loop threads alone real-time priority", file=sys.stderr)
    if compose == "all" and plant == "bridge":
        raise ConfigError("--compose all with --plant bridge: not supported; use --compose plant or none (with "
                          "the bridge there is no emulated plant to compose: the lab device is its own process)")
    if compose == "all" and site is not None:
        raise ConfigError("pdtm site --compose all: not supported (the site_server serves its client's socket "
                          "in a process of its own); use --compose plant or none")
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
    rec = cfg.sections["recorder"]  # (with_overrides refused a recorder.topics naming a topic the rig does not carry)
    if rec["topics"]:  # some topics, and what the rig's result needs
        rec["topics"] = list(dict.fromkeys([*rec["topics"], *RESULT_TOPICS]))
    rec["output"] = str((out / "bag").resolve())
    if ac == "realistic" and site is None:  # (the site's client holds the test's state: no checkpoint)
        cfg.sections["pdtc"]["checkpoint"] = str((out / CHECKPOINT_FILE).resolve())
    device_socket = bridge_setup(cfg, link) if plant == "bridge" else None
    # every writer waits for the recorder's reader on the topics it records, and sees only its own section
    cfg = cfg.with_overrides(record_topics=recorded_topics(cfg))
    # Sim clock: the lockstep runs on the tick stamps of the messages, and the recorder stamps the bag with
    # them (see nodes/recorder.py); no node needs rclpy's own /clock reader, which would cost one more
    # delivery and callback per servo tick.
    run = RigRun(cfg, out, ac, clock, env, plant=plant, compose=compose, device_socket=device_socket,
                 controller=controller, site_socket=site)
    if hosts:
        from pdtm_ros.launch.multihost import plan_hosts

        run.hosts = plan_hosts(hosts, rig_nodes(ac, plant), out / "dds", shm=host_shm)
    run.processes()  # refuses a container split across hosts before anything starts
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
        sidecars = _start_sidecars(run, console, foxglove)
        sup = RigSupervisor(run, watcher, stop_signal, resume_asked, quiet=quiet, timeout=timeout,
                            pdtc_wait=pdtc_wait, hold_timeout=hold_timeout, t0=t0,
                            news=lambda: _sidecar_news(run, sidecars), on_ready=on_ready)
        outcome = None
        while outcome is None:
            outcome = sup.poll()
        sup.close()
        if outcome.kind == "interrupted":
            run.interrupted = outcome.reason
        elif outcome.kind == "failed":
            run.failure = outcome.reason
    finally:
        test_wall = time.monotonic() - t0
        run.cpu = {n: c for n, p in run.procs.items() if (c := p.cpu_seconds()) is not None}
        run.stop_all()
        _stop_sidecars(locals().get("sidecars") or {})
        (out / LOST_FILE).unlink(missing_ok=True)
        phase = None
        if watcher is not None:
            watcher.spin(0.3)
            reports = dict(watcher.reports)
            if watcher.first_step is not None and watcher.done_at is not None:
                phase = (watcher.done_at - watcher.first_step[0], watcher.first_step[1])
            watcher.close()
        else:
            reports = {}
        for s, h in old.items():
            signal.signal(s, h)
    wall = time.monotonic() - t0
    placement = {ns: {"address": h.address, "nodes": h.nodes, "dds_profile": str(h.profile)}
                 for ns, h in run.hosts.items()}
    extra = {"hosts": placement} if placement else {}
    if run.shm_removed:  # (a killed node's, a PDTC that died and was resumed, or another rig's dead process)
        extra["dead_shm_removed"] = run.shm_removed
    if run.failure or run.interrupted:
        result = {"status": "aborted", "reason": run.failure or run.interrupted, "ac": ac, "clock": clock,
                  "bag": str(run.bag_path), "wall_time_s": wall, "node_reports": reports, **extra}
        _finish(out, result)
        return 1, result
    result = rig_result(cfg, run.bag_path, ac, clock, wall, reports, phase, site=site is not None)
    result["compose"] = compose
    result["processes"] = {name: list(p.nodes) for name, p in run.procs.items()}
    result["cpu_share"] = _cpu_shares(run, reports, test_wall)
    result["test_phase_threads"] = run.threads.report(result.get("test_phase_ticks_per_s"))
    if run.pdtc_restarts:
        result["pdtc_restarts"] = run.pdtc_restarts
    result.update(extra)
    if result["status"] != "completed":
        result["reason"] = f"the bag says {result.get('bag_status')!r}: {custom_reason(run.bag_path)}"
    _finish(out, result)
    return (0 if result["status"] == "completed" else 1), result


def _cpu_shares(run: RigRun, reports: dict, test_wall: float) -> dict[str, float]:
    """CPU time of each node process over the rig's wall time (1.0: one core): read from /proc at the end,
    or, for a process that had exited by then (the PDTC, once its test is done), the later of its nodes'
    last report (PROCESS_CPU) and the launcher's last look at /proc (every 0.1 s, NodeProcess.sample_cpu:
    the report may not have reached the launcher).  A restarted PDTC's: its own, not its dead predecessor's."""
    from pdtm_ros.ros.lab_node import PROCESS_CPU

    shares = {}
    for name, p in run.procs.items():
        cpu = run.cpu.get(name)
        if cpu is None:
            reported = [float(reports[n][PROCESS_CPU]) for n in p.nodes if PROCESS_CPU in reports.get(n, {})]
            cpu = max(reported + ([p.cpu_seen] if p.cpu_seen else []), default=None)
        if cpu is not None:
            shares[name] = cpu / test_wall
    return shares


def _start_sidecars(run: RigRun, console: tuple[str, int] | None, foxglove: int | None) -> dict:
    """The rig's console and Foxglove bridge processes (name -> [Popen, what was told]); logs in OUT/logs."""
    procs = {}
    todo = []
    if console is not None:
        todo.append(("console", ["pdtm_ros.console", str(run.out), "--bind", console[0], "--port", str(console[1]),
                                 "--no-token-on-stdout"]))
    if foxglove is not None:
        todo.append(("foxglove", ["pdtm_ros.console.foxglove", str(run.out), "--port", str(foxglove)]))
    for name, args in todo:
        with open(run.out / "logs" / f"{name}.log", "wb") as fh:
            procs[name] = [subprocess.Popen([sys.executable, "-m", *args], stdout=fh, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, env=run.env, preexec_fn=_child_setup(name)),
                           False]
    return procs


def _sidecar_news(run: RigRun, procs: dict) -> list[str]:
    """What to tell about the sidecars: the console's URL once it serves, a sidecar that died."""
    from pdtm_ros.interfaces import CONSOLE_URL_FILE as URL_FILE

    news = []
    for name, entry in procs.items():
        popen, told = entry
        if told == "dead":
            continue
        if popen.poll() is not None:
            entry[1] = "dead"
            tail = (run.out / "logs" / f"{name}.log").read_text(errors="replace").splitlines()[-5:]
            news.append(f"the {name} ended (exit code {popen.returncode}); the test goes on. "
                        f"{run.out / 'logs' / (name + '.log')}:\n" + "\n".join(tail))
        elif not told:
            if name == "console" and (run.out / URL_FILE).is_file():
                news.append(f"console: {(run.out / URL_FILE).read_text().strip()} (the token is kept in a cookie; "
                            "without it: a read-only view)")
                entry[1] = True
            elif name == "foxglove" and "serving" in (run.out / "logs" / "foxglove.log").read_text(errors="replace"):
                news.append((run.out / "logs" / "foxglove.log").read_text(errors="replace").strip().splitlines()[-1])
                entry[1] = True
    return news


def _stop_sidecars(procs: dict) -> None:
    for popen, _told in procs.values():
        if popen.poll() is None:
            popen.send_signal(signal.SIGINT)
    for popen, _told in procs.values():
        try:
            popen.wait(8.0)
        except subprocess.TimeoutExpired:
            popen.kill()
            popen.wait()


def _finish(out: Path, result: dict) -> None:
    """result.json, then the launcher's pid file goes (pdtm rig --resume waits for that order)."""
    from pdtm_ros.records.results import write_outputs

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
    from pdtm_ros.interfaces import rig_topic_specs
    from pdtm_ros.params import assembly

    assembly.refuse_daq_faults(assembly.make_fault_plan(cfg, cfg.n_floors))
    hb = cfg.sections["hardware_bridge"]
    hb["link"] = link or hb["link"]
    if hb["drop_every"] and hb["link"] != "udp":
        raise ConfigError("hardware_bridge.drop_every: datagram loss is a UDP fault; use --link udp")
    sock = listener(hb["link"], "127.0.0.1", 0)
    hb.update(host="127.0.0.1", port=sock.getsockname()[1], floors=cfg.n_floors)
    rec = cfg.sections["recorder"]
    rec["topics"] = [t for t in (rec["topics"] or list(rig_topic_specs(cfg))) if t not in PLANT_TOPICS]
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


def rig_result(cfg: LabConfig, bag: Path, ac: str, clock: str, wall: float, reports: dict,
               phase: tuple[float, int] | None = None, site: bool = False) -> dict:
    """result.json of a rig run: the fields of `pdtm simulate`, from the bag, plus timing figures.
    ``phase``: (wall s, first step) of the test phase as the launcher saw it, from the PDTC's first status
    after a completed step to its 'done' (start-up and shut-down apart).  ``site``: a pdtm site run (the
    client decided how many steps ran; ``site``: how the client ended, its messages)."""
    from pdtm_ros.params import assembly
    from pdtm_ros.io.bag import custom_data
    from pdtm_ros.records.history import history_from_bag
    from pdtm_ros.records.results import summarise

    test = assembly.make_test(cfg, ac)
    hist = history_from_bag(bag, cfg.n_floors, test.servo_rate_hz)
    if ac == "realistic":
        rep = reports.get("hydraulic_actuators") or reports.get("hardware_bridge", {})
        test.actuators.saturated_ticks = int(rep.get("valve saturated ticks", 0))
        test.actuators.stroke_exceeded = int(rep.get("stroke exceeded ticks", 0))
    result = summarise(test, hist, ac, wall, cfg)
    if site:
        _site_fields(result, test, len(hist.d) - 1, reports.get("pdtc", {}))
    meta = custom_data(bag)
    result.update({
        "clock": clock,
        "bag": str(bag),
        "bag_status": meta.get("pdtm.status"),
        "dropped_messages": meta.get("pdtm.dropped"),
        "node_reports": reports,
    })
    if ac == "realistic":
        ticks = result["steps"] * test.schedule.ticks
        result["ticks_per_s"] = ticks / wall if wall > 0 else None
        if phase is not None and phase[0] > 0:
            result["test_phase_s"] = phase[0]
            result["test_phase_ticks_per_s"] = (test.steps - phase[1]) * test.schedule.ticks / phase[0]
        plant = reports.get("building", {})
        for key in ("late fraction", "tick lateness p99 s", "lab time lag s", "lab/wall ratio"):
            if key in plant:
                result[f"plant_{key.replace(' ', '_').replace('/', '_')}"] = float(plant[key])
        ac_rep = reports.get("actuator_controller", {})
        for key in ("late ticks", "late fraction", "closure latency p50 s", "closure latency p99 s",
                    "loop period mean s", "loop period p50 s", "loop period p99 s"):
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


def _site_fields(result: dict, test, steps: int, report: dict) -> None:
    """A pdtm site run's result: the steps the client ran, how it ended, its messages by kind."""
    result["steps"] = steps
    result["integrator"] = "opensees_generic_client"
    if "servo_ticks" in result:
        ticks = steps * test.schedule.ticks
        result.update(servo_ticks=ticks, lab_time_s=ticks / test.servo_rate_hz)
    result["site"] = {"client_end": report.get("client end", ""),
                      "messages": {k[len("client "):]: int(v) for k, v in report.items()
                                   if k.startswith("client ") and k != "client end"},
                      **{k.replace(" ", "_"): float(report[k]) for k in
                         ("step round trip p50 s", "step round trip p99 s") if k in report}}
