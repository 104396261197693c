"""A node's logger without rclpy's per-call source lookup.

rclpy's ``RcutilsLogger.log`` finds its caller with ``inspect.getframeinfo`` three times a call, each reading
source lines and walking ``sys.modules`` (``inspect.getmodule``): in a node process with numpy, numba and
rclpy loaded that costs servo periods in a real-clock node for each log line (a late tick's warning, a trip's
message), and CPU at start-up.  :class:`NodeLogger` takes the caller's function, file and line straight
from its frame (``f_code``, ``f_lineno``) and hands them to rcutils as rclpy does, so what reaches the log
(format, severity, the node's logger name, the console output format's ``{file_name}`` and
``{line_number}``) is the same.  A call with one of rclpy's filters (``once``, ``throttle_duration_sec``,
``skip_first``) goes the rclpy way: those need its per-caller context.
"""
from __future__ import annotations

import os
import sys

import rclpy.impl.rcutils_logger as _rcutils_logger
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.impl.logging_severity import LoggingSeverity
from rclpy.impl.rcutils_logger import RcutilsLogger

# the files a log call passes through on its way here (rclpy's logger and this module)
_INTERNAL = {os.path.realpath(_rcutils_logger.__file__), os.path.realpath(__file__)}
_rcutils_logger._internal_callers.append(os.path.realpath(__file__))  # (a filtered call: rclpy skips this file too)
_internal: dict[str, bool] = {}  # a code object's file name -> whether it is one of _INTERNAL


def _is_internal(filename: str) -> bool:
    if filename not in _internal:
        _internal[filename] = os.path.realpath(filename) in _INTERNAL
    return _internal[filename]


class NodeLogger(RcutilsLogger):
    """``node.get_logger()`` of the lab's nodes: rclpy's logger, its caller found from the frame alone."""

    def log(self, message, severity, **kwargs):
        if kwargs:
            return super().log(message, severity, **kwargs)
        if not self.is_enabled_for(severity):
            return False
        frame = sys._getframe(1)
        while frame.f_back is not None and _is_internal(frame.f_code.co_filename):
            frame = frame.f_back
        _rclpy.rclpy_logging_rcutils_log(LoggingSeverity(severity), self.name, message, frame.f_code.co_name,
                                         os.path.abspath(frame.f_code.co_filename), frame.f_lineno)
        return True
