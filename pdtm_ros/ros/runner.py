"""Running lab nodes: one node in its own process (:func:`run_node`), as ``ros2 run pdtm_ros <node>`` does.

A node process keeps DDS on this machine unless the user configured it (:func:`pdtm_ros.platform.dds.keep_dds_local`,
called here before ``rclpy.init``, not as a side effect of an import).
"""
from __future__ import annotations

import os
import signal
import sys
import threading
import time
import traceback
from typing import Callable

import rclpy
from rclpy.experimental import EventsExecutor

from pdtm_ros.platform.dds import keep_dds_local
from pdtm_ros.ros.intra_process import LocalDelivery, handoff_wanted, use_container_profile
from pdtm_ros.ros.lab_node import LabNode, Stopped, lifecycle_drive
from pdtm_ros.ros.publishing import PeerError
from pdtm_ros.platform.scheduling import RT_ENV, apply_realtime, process_threads, realtime_options
from pdtm_ros.params.config import ConfigError


SHUTDOWN_LIMIT_S = 20.0  # s a node process may take to end once its nodes stopped, before it exits anyway


def run_node(factory: Callable[[], LabNode], args=None) -> int:
    """Create the node, spin it with an EventsExecutor until it stops; exit code 0 on a clean stop.

    SIGINT/SIGTERM stop the node after the current callback.  Bad parameters (a refused configure)
    exit with code 2, missing peers with 3, an error inside a callback with 1
    (the reason on the log and on /diagnostics).
    """
    return run_nodes([factory], args)


def run_nodes(factories: list[Callable[[], LabNode]], args=None) -> int:
    """:func:`run_node` for several nodes in this one process, on one executor (``lab_container``): each keeps
    its name, parameters, topics and QoS; they are started in the order given (the clock master last: it
    starts tick 0 once the others have announced themselves ready) and spun together.  A node that stops
    by itself (done, or failed) stops its siblings, as a crash of the process would; the exit code is 1
    if any node failed.  The nodes are managed nodes (ros/lab_node.py): made = configured, then each is
    activated here and its activation driven to its end, outside every callback; with PDTM_LIFECYCLE=external
    each node waits for its transitions by its lifecycle services (the launcher's drive, launch/bringup.py),
    the spin loop advances its activation, and a container links its nodes' hand-off and builds its compiled
    loop when the last of them is configured."""
    keep_dds_local()
    try:
        handoff = len(factories) > 1 and handoff_wanted()
    except ValueError as exc:
        print(f"lab_container: error: {exc}", file=sys.stderr)
        return 2
    profile = None
    if handoff:  # the container's nodes hand each other their messages (ros/intra_process.py), DDS the others
        profile = use_container_profile(os.environ, os.getpid())
    rclpy.init(args=args if args is not None else sys.argv, signal_handler_options=rclpy.SignalHandlerOptions.NO)
    nodes: list[LabNode] = []
    signals: list[str] = []

    def on_signal(signum, _frame):
        signals.append(signal.Signals(signum).name)
        for node in nodes:
            node.stop(f"signal {signals[-1]}")

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    code = 0
    factory = factories[0]
    assembled: list = []  # the compiled servo loop (or None), once the process's nodes are assembled (until released)
    try:
        external = lifecycle_drive() == "external"
        executor = EventsExecutor()
        if handoff:
            executor = LocalDelivery(executor)

        def assemble() -> None:
            """Once every node of the process is configured (their endpoints exist): the container's direct
            hand-off linked and its compiled servo loop built; a ConfigError refuses the last configure.  What
            a container built is each node's ``assembled`` (its cleanup is refused then: it does not undo them);
            a lone node's compiled loop (the AC's) stands on that node's endpoints alone: its cleanup releases
            it (:func:`release`) and its next configure builds it anew."""
            if assembled or len(nodes) < len(factories) or not all(node.configured for node in nodes):
                return
            assembled.append(_compiled_loop(nodes, handoff))
            if handoff:
                executor.link(nodes)
            if len(nodes) == 1:
                return  # (released by the node's cleanup)
            built = ["the direct hand-off between its nodes"] if handoff else []
            if assembled[0] is not None:
                built.append(f"the {assembled[0].name}")  # (the compiled plant loop)
            for node in nodes:
                node.assembled = " and ".join(built) or None

        def release() -> None:
            """A lone node's cleanup (it was never activated: its compiled loop never started): the loop closed
            before the node's endpoints are destroyed."""
            if assembled and assembled[0] is not None:
                assembled[0].close()
            assembled.clear()

        for factory in factories:
            nodes.append(factory())
            nodes[-1].when_configured = assemble  # (external: its configure, by ~/change_state, assembles)
            if len(factories) == 1:
                nodes[-1].when_released = release
            if profile is not None:  # read once, when the first node made the process's DDS participant:
                profile.unlink(missing_ok=True)  # gone now, so that a killed container leaves no file behind
            if signals:
                raise Stopped(f"signal {signals[0]}")
        if not external:
            assemble()  # (self-driven: each node configured itself when it was made)
        for node in nodes:
            executor.add_node(node)
            node.executor_ = executor
        for node in nodes if not external else ():  # the bring-up on the nodes' own account, in order
            node.bring_up_step("activate")
            while (step := node.advance_activation()) is not None:  # (outside every callback)
                node.spin_for(step)
        _realtime(nodes)
        _spin(nodes, executor)
        code = 1 if any(node.failed for node in nodes) else 0
    except Stopped as exc:
        for node in nodes:
            node.get_logger().info(f"stopped before the test started: {exc}")
    except ConfigError as exc:
        print(f"{getattr(factory, '__name__', 'node')}: error: {exc}", file=sys.stderr)
        code = 2
    except PeerError as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = 3
    finally:
        _exit_if_not_ended(code if sys.exc_info()[0] is None else 1, [node.get_name() for node in nodes])
        if assembled and assembled[0] is not None:
            assembled[0].close()
        for node in nodes:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
        if profile is not None:
            profile.unlink(missing_ok=True)
    return code


def _exit_if_not_ended(code: int, names: list[str]) -> None:
    """Once the process's nodes have stopped: if the process has not ended SHUTDOWN_LIMIT_S s later (its nodes'
    destruction, rclpy's shutdown or the interpreter's exit stuck: a DDS participant's teardown, a thread that
    never returns), say so on stderr (the process's log) and exit now with ``code``.  A node process must
    never outlive its rig: a launcher killed outright leaves its nodes to their SIGTERM (PR_SET_PDEATHSIG),
    and a process stuck after it would hold its DDS resources and its host's namespace.  The bag and every
    result are written before the nodes stop, so nothing is lost by this exit."""
    def exit_now() -> None:
        print(f"{', '.join(names) or 'node process'}: still not ended {SHUTDOWN_LIMIT_S:g} s after its nodes "
              f"stopped (its ROS shutdown is stuck); exiting now with code {code}", file=sys.stderr, flush=True)
        os._exit(code)

    timer = threading.Timer(SHUTDOWN_LIMIT_S, exit_now)
    timer.daemon = True  # (it runs on while the interpreter's exit waits for other threads)
    timer.start()


def _compiled_loop(nodes: list[LabNode], handoff: bool):
    """The compiled servo loop of this process's nodes if ``PDTM_SERVO=compiled`` asks for one (None: the Python
    path, so for nodes that tick at no servo rate); ConfigError if servo nodes are here but no compiled loop
    runs them together, or their config or this rclpy cannot run it (ros/compiled)."""
    from pdtm_ros.interfaces import SERVO_ENV
    from pdtm_ros.ros.compiled import loop_of, no_loop, servo_path, unsupported

    try:
        if servo_path() != "compiled":
            return None
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    from pdtm_ros.ros.rcl_direct import RclMismatch

    names = [node.get_name() for node in nodes]
    loop = loop_of(names)
    why = no_loop(names)
    if loop in (None, "recorder") and why is None:
        return None  # (nodes that tick at no servo rate: their Python path; the recorder makes its compiled take)
    why = why or unsupported(nodes[0].cfg.shared, [names])
    if why is None and loop == "plant" and not handoff:
        why = "the composed plant's compiled loop needs the container's direct hand-off (PDTM_CONTAINER_DELIVERY=handoff)"
    if why:
        raise ConfigError(f"{SERVO_ENV}=compiled: {why}")
    by_name = {node.get_name(): node for node in nodes}
    try:
        if loop == "plant":
            from pdtm_ros.ros.compiled.plant_loop import CompiledPlant

            return CompiledPlant(by_name["building"], by_name["hydraulic_actuators"])
        from pdtm_ros.ros.compiled.ac_loop import CompiledAc

        return CompiledAc(by_name["actuator_controller"])
    except RclMismatch as exc:
        raise ConfigError(f"{SERVO_ENV}=compiled: {exc}") from None


def _realtime(nodes: list[LabNode]) -> None:
    """Opt-in (``PDTM_RT``, see :func:`pdtm_ros.platform.scheduling.realtime_options`): SCHED_FIFO, mlockall, CPU
    affinity for the loop thread of a process whose nodes run a real-clock servo loop (the AC, the plant: this
    thread, which polls the deadline loop), or for every thread of it (``all``: the DDS threads that wake the
    loop too; those DDS makes later inherit them); never the recorder's."""
    spec = os.environ.get(RT_ENV, "")
    if not spec or not any(node.loop is not None and node.loop.deadlines for node in nodes):
        return
    log = nodes[0].get_logger()
    try:
        opts = realtime_options(spec)
        done = apply_realtime(opts, log.warning, process_threads() if opts.get("all") else None)
    except ValueError as exc:
        log.warning(str(exc))
        return
    if done:
        log.info(f"{RT_ENV}: {', '.join(done)}")


def _spin(nodes: list[LabNode], executor) -> None:
    """Spin until every node has stopped: diagnostics every second, delayed (fault-injected) messages, the
    real-clock loops at their deadlines; each node that stops gives its final report (shutdown)."""
    live = list(nodes)
    next_report = time.monotonic() + 1.0
    while True:
        stopped = [node for node in live if node.stop_reason is not None]
        for node in stopped:
            configured = node.configured
            if node.failed:
                node.error_processing()  # ErrorProcessing -> unconfigured, the reason on /diagnostics
            node.shutdown() if configured else LabNode.shutdown(node)  # (a node never configured: the base's)
            node.get_logger().info(f"stopped: {node.stop_reason}")
            executor.remove_node(node)
            live.remove(node)
        for node in stopped:
            for sibling in live:  # a container stops with any of its nodes, as a crash would take them all
                sibling.stop(f"{node.get_name()}, in the same process, stopped: {node.stop_reason}")
        if not live:
            return
        if time.monotonic() >= next_report:
            for node in live:
                node.diagnostics(0, "running" if node.activated else node.state_label(), node.report_figures())
            next_report += 1.0
        try:
            steps = [step for node in live if (step := node.advance_activation()) is not None]  # driven from outside
            wait = min([node.attend() for node in live if node.configured] + steps + [0.05])
            loops = [node.loop for node in live if node.loop is not None and node.loop.running]
            if loops:
                executor.spin_once(timeout_sec=min(max(min(lp.time_to_next() for lp in loops), 0.0), wait, 0.05))
                for lp in loops:
                    lp.poll()
            else:
                executor.spin_once(timeout_sec=min(max(wait, 0.0), 0.05))
        except Exception as exc:  # an error in a callback ends the node (its whole process), loudly, with a reason
            live[0].get_logger().error("".join(traceback.format_exception(exc)))
            for node in live:
                node.abort(f"{type(exc).__name__}: {exc}")
