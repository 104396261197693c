"""The rig's OS processes: spawning each node process (its log, nice level, PR_SET_PDEATHSIG, host namespace,
inherited sockets), a dead node, the stop of them all (the recorder last), and the PDTC's restart from its
checkpoint (:mod:`.resume`)."""
from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from pdtm_ros.interfaces import LIFECYCLE_ENV, SERVO_ENV
from pdtm_ros.io.files import write_text_atomic
from pdtm_ros.launch.profiling import PhaseThreads
from pdtm_ros.launch.resume import CHECKPOINT_FILE, LOST_FILE
from pdtm_ros.launch.topology import rig_processes
from pdtm_ros.params.config import ConfigError, LabConfig
from pdtm_ros.platform.dds import remove_dead_shm
from pdtm_ros.platform.scheduling import stat_cpu_seconds
from pdtm_ros.ros.compiled import process_servo_path

# Processes off the servo loop's critical path run at a lower CPU priority, as a lab's logging PC would: on a
# small machine they must not steal the core the building -> AC -> actuators chain needs.  The recorder only in
# real clock: in sim clock it is on the lockstep's path (its reliable reader holds the servo writers back), and
# niced on a loaded machine it would starve and hold the whole rig back with it.
NICE = {"console": 10, "foxglove": 10}
NICE_REAL_CLOCK = {**NICE, "recorder": 10}


def nice_of(name: str, clock: str) -> int:
    """The nice increment of the rig process ``name`` in ``clock`` (sim | real)."""
    return (NICE_REAL_CLOCK if clock == "real" else NICE).get(name, 0)


def child_setup(name: str, clock: str):
    """preexec_fn: SIGTERM the child when the launcher dies (Linux PR_SET_PDEATHSIG); priority."""
    nice = nice_of(name, clock)

    def setup():
        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)
        except OSError:
            pass
        if nice:
            os.nice(nice)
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
    refused: str | None = None  # a node refused its configure (or another transition of the bring-up): exit 2
    lifecycle: list = field(default_factory=list)  # the launcher's transitions: [node, transition, state after]
    driven: bool = False  # the launcher drives the nodes' lifecycle (launch/bringup.py): PDTM_LIFECYCLE=external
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
        if self.driven:  # each node waits, unconfigured, for the launcher's transitions
            self.env[LIFECYCLE_ENV] = "external"
        self.params_file().write_text(self.cfg.to_params_yaml())
        for name, nodes in self.processes():
            self._spawn(name, self.out / "logs" / f"{name}.log", nodes=nodes)
        for sock in (self.device_socket, self.site_socket):
            if sock is not None:
                sock.close()  # the device / the site_server holds it now

    def _spawn(self, name: str, log: Path, ros_args: tuple = (), nodes: tuple[str, ...] = (),
               env: dict | None = None) -> None:
        fh = open(log, "wb")
        nodes = nodes or (name,)
        module = [f"pdtm_ros.nodes.{name}"] if nodes == (name,) else \
            ["pdtm_ros.nodes.lab_container", "--nodes", ",".join(nodes)]
        cmd = [sys.executable, "-m", *module, "--ros-args", "--params-file", str(self.params_file()), *ros_args]
        for node in nodes:  # a container's log holds its nodes' lines: logs/<node>.log points at it
            if node != name:
                (log.parent / f"{node}.log").symlink_to(log.name)
        env, host = env or self.env, self.host_of(nodes[0])
        if host is not None:
            cmd, env = host.command(cmd), host.env(env)
        if SERVO_ENV in env:  # compiled only where a compiled loop runs this process's nodes (ros/compiled)
            env = {**env, SERVO_ENV: process_servo_path(nodes, env[SERVO_ENV])}
        fds = ()
        if name == "lab_device":  # not a ROS node: it serves the socket bound for it
            fds = (self.device_socket.fileno(),)
            cmd = [sys.executable, "-m", "pdtm_ros.hil.device", "--params-file", str(self.params_file()),
                   "--listen-fd", str(fds[0])]
        if name == "site_server":  # serves the socket pdtm site bound (nodes/site_server.py)
            fds = (self.site_socket.fileno(),)
            env = {**env, "PDTM_SITE_FD": str(fds[0])}
        popen = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                 env=env, preexec_fn=child_setup(name, self.clock), pass_fds=fds)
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
        # it brings itself up (configure, activate) while the lab holds, as every node did before managed nodes
        self._spawn("pdtc", self.out / "logs" / f"pdtc.restart-{self.pdtc_restarts}.log",
                    ("--params-file", str(resume)), env={**self.env, LIFECYCLE_ENV: "self"})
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
