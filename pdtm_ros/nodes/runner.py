"""Running lab nodes: one node in its own process (:func:`run_node`), as ``ros2 run pdtm_ros <node>`` does.

A node process keeps DDS on this machine unless the user configured it (:func:`pdtm_ros.nodes.dds.keep_dds_local`,
called here before ``rclpy.init``, not as a side effect of an import).
"""
from __future__ import annotations

import gc
import signal
import sys
import time
import traceback
from typing import Callable

import rclpy
from rclpy.experimental import EventsExecutor

from pdtm_ros.nodes.dds import keep_dds_local
from pdtm_ros.nodes.lab_node import LabNode, Stopped
from pdtm_ros.nodes.publishing import PeerError
from pdtm_ros.params.config import ConfigError


def run_node(factory: Callable[[], LabNode], args=None) -> int:
    """Create the node, spin it with an EventsExecutor until it stops; exit code 0 on a clean stop.

    SIGINT/SIGTERM stop the node after the current callback.  Bad parameters
    exit with code 2, missing peers with 3, an error inside a callback with 1
    (the reason on the log and on /diagnostics).
    """
    keep_dds_local()
    rclpy.init(args=args if args is not None else sys.argv, signal_handler_options=rclpy.SignalHandlerOptions.NO)
    node: LabNode | None = None
    signals: list[str] = []

    def on_signal(signum, _frame):
        signals.append(signal.Signals(signum).name)
        if node is not None:
            node.stop(f"signal {signals[-1]}")

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    code = 0
    try:
        node = factory()
        if signals:
            raise Stopped(f"signal {signals[0]}")
        executor = EventsExecutor()
        executor.add_node(node)
        node.executor_ = executor
        node.start()
        node.t_start = time.monotonic()
        gc.freeze()  # what start-up built (rclpy, numba, the models) is never scanned again by the collector
        node.announce_ready()
        next_report = time.monotonic() + 1.0
        while node.stop_reason is None:
            loop = node.loop
            if time.monotonic() >= next_report:
                node.diagnostics(0, "running", node.figures())
                next_report += 1.0
            try:
                wait = node.release_delayed() if node._delayed else 0.05
                if loop is not None and loop.running:
                    executor.spin_once(timeout_sec=min(max(loop.time_to_next(), 0.0), wait, 0.05))
                    loop.poll()
                else:
                    executor.spin_once(timeout_sec=min(max(wait, 0.0), 0.05))
            except Exception as exc:  # an error in a callback ends the node, loudly and with a reason
                node.get_logger().error("".join(traceback.format_exception(exc)))
                node.abort(f"{type(exc).__name__}: {exc}")
        node.shutdown()
        node.get_logger().info(f"stopped: {node.stop_reason}")
        code = 1 if node.failed else 0
    except Stopped as exc:
        if node is not None:
            node.get_logger().info(f"stopped before the test started: {exc}")
    except ConfigError as exc:
        print(f"{getattr(factory, '__name__', 'node')}: error: {exc}", file=sys.stderr)
        code = 2
    except PeerError as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = 3
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code
