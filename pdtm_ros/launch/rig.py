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
(:func:`~.resume.request_resume`, a SIGUSR1 to the launcher), which starts the PDTC again from its checkpoint
into the same bag (see nodes/pdtc.py).  Any other node dying still stops the rig.

The parts: :mod:`.spec` (the validated :class:`RigSpec` and the nodes' config), :mod:`.topology` (nodes and
processes), :mod:`.domain` (the DDS domain and environment), :mod:`.processes` (spawning, stopping),
:mod:`.profiling` (threads in the test phase), :mod:`.supervisor` (the watcher and the supervisor),
:mod:`.sidecars` (console, Foxglove), :mod:`.resume` (the SIGUSR1 protocol), :mod:`.result` (result.json),
:mod:`.bringup` (the nodes' lifecycle in the lab's order: configure, activate, and the shutdown at the end).
"""
from __future__ import annotations

import os
import sys
import time

from pdtm_ros.interfaces import SERVO_ENV
from pdtm_ros.io.files import write_text_atomic
from pdtm_ros.launch.bringup import BringUpError, LabDrive, Refused
from pdtm_ros.launch.domain import free_domain, release_domain, ros_environment, write_domain
from pdtm_ros.launch.processes import NodeProcess, RigRun
from pdtm_ros.launch.result import rig_result, run_result
from pdtm_ros.launch.resume import CHECKPOINT_FILE, LAUNCHER_FILE, LOST_FILE, LauncherSignals, request_resume
from pdtm_ros.launch.sidecars import sidecar_news, start_sidecars, stop_sidecars
from pdtm_ros.launch.spec import RigSpec, rig_config
from pdtm_ros.launch.supervisor import Outcome, RigSupervisor, make_watcher
from pdtm_ros.launch.topology import COMPOSE_MODES, rig_nodes, rig_processes

__all__ = ["CHECKPOINT_FILE", "COMPOSE_MODES", "LOST_FILE", "NodeProcess", "RigRun", "RigSpec", "free_domain",
           "release_domain", "request_resume", "rig_nodes", "rig_processes", "rig_result", "ros_environment",
           "run_rig"]


def bring_up(drive: LabDrive, run: RigRun) -> Outcome | None:
    """The launcher's drive of the bring-up (:mod:`.bringup`): None once every node is active, else how the
    run ends (a node's refusal: the rig does not start)."""
    try:
        drive.bring_up()
    except Refused as exc:
        return Outcome("refused", f"the rig did not start: {exc}")
    except BringUpError as exc:
        return Outcome("interrupted" if drive.interrupted() else "failed", f"the rig did not start: {exc}")
    return None


def run_rig(spec: RigSpec) -> tuple[int, dict]:
    """Run the rig of ``spec`` to the end; returns (exit code, result dict). result.json is written in
    ``spec.out``; ``spec.cfg`` is left as it was."""
    out = spec.out
    env = {**ros_environment(), SERVO_ENV: spec.servo}
    cfg, device_socket = rig_config(spec)
    run = RigRun(cfg, out, spec.ac, spec.clock, env, plant=spec.plant, compose=spec.compose,
                 device_socket=device_socket, controller=spec.controller, site_socket=spec.site)
    if spec.hosts:
        from pdtm_ros.launch.multihost import plan_hosts

        run.hosts = plan_hosts(list(spec.hosts), rig_nodes(spec.ac, spec.plant), out / "dds", shm=spec.host_shm)
    run.processes()  # refuses a container split across hosts before anything starts
    write_domain(out, env["ROS_DOMAIN_ID"])  # only once the rig is sure to start: a refused rig writes nothing
    if not spec.quiet:
        print(f"pdtm rig: ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}; operator commands: pdtm pause|resume|estop|reset|status "
              f"{out}", file=sys.stderr)
    write_text_atomic(out / LAUNCHER_FILE, f"{os.getpid()}\n")
    signals = LauncherSignals()
    watcher, sidecars, phase, reports = None, {}, None, {}
    t0 = time.monotonic()
    drive, outcome = None, None
    run.driven = not spec.hosts  # (a multi-host rig's nodes bring themselves up: its watcher is in a namespace)
    try:
        watcher = make_watcher(run)  # first, so that it has discovered the nodes before a short test ends
        run.start()
        sidecars = start_sidecars(run, spec.console, spec.foxglove)
        sup = RigSupervisor(run, watcher, signals.stop, signals.resume, quiet=spec.quiet, timeout=spec.timeout,
                            pdtc_wait=spec.pdtc_wait, hold_timeout=spec.hold_timeout, t0=t0,
                            news=lambda: sidecar_news(run, sidecars), on_ready=spec.on_ready)
        if run.driven:
            drive = LabDrive(run, float(cfg.shared["peer_timeout"]), lambda: bool(signals.stop), sup.sample)
            outcome = bring_up(drive, run)
        while outcome is None:
            outcome = sup.poll()
        sup.close()
        if outcome.kind == "interrupted":
            run.interrupted = outcome.reason
        elif outcome.kind == "failed":
            run.failure = outcome.reason
        elif outcome.kind == "refused":
            run.refused = outcome.reason
    finally:
        test_wall = time.monotonic() - t0
        run.cpu = {n: c for n, p in run.procs.items() if (c := p.cpu_seconds()) is not None}
        if drive is not None:
            if outcome is not None and outcome.kind == "done":
                drive.tear_down()  # the lifecycle's shutdown, in the reverse order; the signals take what is left
            drive.close()
        run.stop_all()
        stop_sidecars(sidecars)
        (out / LOST_FILE).unlink(missing_ok=True)
        if watcher is not None:
            watcher.spin(0.3)
            reports = dict(watcher.reports)
            if watcher.first_step is not None and watcher.done_at is not None:
                phase = (watcher.done_at - watcher.first_step[0], watcher.first_step[1])
            watcher.close()
        signals.restore()
    return run_result(run, spec, time.monotonic() - t0, test_wall, reports, phase)
