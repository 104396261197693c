"""Validation of incoming messages at a controller node's boundary (the AC and the PDTC).

A message that is malformed — a NaN or inf value, an array of the wrong length, a joint name that is
unknown or missing, a time stamp not after the previous one on its topic — is refused here: it never
reaches a valve current or the integrator.  Refusals are counted per topic and reason (the node reports
the counts on /diagnostics, level WARN, and logs the first of each kind).  A refused sample is simply
missing: the watchdogs, not this module, decide whether missing data is a fault.

The accepted path costs a few µs per message (``bench/bench_safety.py``): names compared as one list,
lengths, a finiteness test of the sums, the stamp; the arrays come out as float64 numpy views.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from pdtm_ros.ros.servo_cdr import Sample

REASONS = ("nan_inf", "length", "unknown_joint", "missing_joint", "duplicate_joint", "stamp_backwards")


class Rejects:
    """Counts of refused messages, ``counts["<topic> <reason>"]``; ``on_first(topic, reason, detail)``
    is called the first time a topic/reason pair occurs (a log line and a WARN diagnostic)."""

    def __init__(self, on_first: Callable[[str, str, str], None] | None = None):
        self.counts: dict[str, int] = {}
        self.on_first = on_first

    def add(self, topic: str, reason: str, detail: str) -> None:
        key = f"{topic} {reason}"
        n = self.counts.get(key, 0)
        self.counts[key] = n + 1
        if n == 0 and self.on_first is not None:
            self.on_first(topic, reason, detail)

    def figures(self) -> dict[str, int]:
        return {f"rejected {k}": v for k, v in sorted(self.counts.items())}

    @property
    def total(self) -> int:
        return sum(self.counts.values())


def stamp_ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


class _Gate:
    """What the gates share: the expected joint names, the last accepted stamp, the reject counts."""

    def __init__(self, topic: str, names: list[str], rejects: Rejects):
        self.topic = topic
        self.names = list(names)
        self.n = len(self.names)
        self.rejects = rejects
        self.last_ns = -1

    def _reject(self, reason: str, detail: str) -> None:
        self.rejects.add(self.topic, reason, detail)

    def _order(self, names) -> np.ndarray | None:
        """Index array that puts a message's joints into the expected order; None (refused) if a name
        is unknown, missing or repeated."""
        names = list(names)
        unknown = [x for x in names if x not in self.names]
        if unknown:
            self._reject("unknown_joint", f"unknown joint names {unknown} (expected {self.names})")
            return None
        if len(set(names)) != len(names):
            self._reject("duplicate_joint", f"repeated joint names in {names}")
            return None
        missing = [x for x in self.names if x not in names]
        if missing:
            self._reject("missing_joint", f"joint names {missing} missing (got {names})")
            return None
        return np.array([names.index(x) for x in self.names])

    def _stamp_ok(self, stamp) -> int | None:
        return self._stamp_ns_ok(stamp_ns(stamp))

    def _stamp_ns_ok(self, ns: int) -> int | None:
        if ns <= self.last_ns:
            self._reject("stamp_backwards", f"stamp {ns} ns not after the previous {self.last_ns} ns")
            return None
        self.last_ns = ns
        return ns


class JointStateGate(_Gate):
    """sensor_msgs/JointState with one joint per floor and two float arrays (default position, effort),
    as decoded from its CDR bytes by :mod:`.wire` (a :class:`~.wire.Sample`)."""

    def __init__(self, topic: str, names: list[str], rejects: Rejects, fields=("position", "effort")):
        super().__init__(topic, names, rejects)
        self.fields = fields

    def accept(self, msg: Sample):
        """``(stamp_ns, a, b)`` (the two fields as float arrays, in floor order) or None if refused."""
        order = None
        if msg.names != self.names:
            order = self._order(msg.names)
            if order is None:
                return None
        a, b = getattr(msg, self.fields[0]), getattr(msg, self.fields[1])
        if len(a) != self.n or len(b) != self.n:
            self._reject("length", f"{self.fields[0]} has {len(a)} and {self.fields[1]} {len(b)} values, "
                                   f"expected {self.n}")
            return None
        if not math.isfinite(a.sum() + b.sum()):
            self._reject("nan_inf", f"non-finite values: {self.fields[0]} {list(a)}, {self.fields[1]} {list(b)}")
            return None
        ns = self._stamp_ns_ok(msg.stamp_ns)
        if ns is None:
            return None
        if order is not None:
            a, b = a[order], b[order]
        return ns, a, b


class TrajectoryGate(_Gate):
    """trajectory_msgs/JointTrajectory of a PsD step: at least two points, n positions each."""

    def accept(self, msg):
        """``(stamp_ns, d_first, d_last)`` (m, floor order) or None if refused."""
        order = None
        if list(msg.joint_names) != self.names:
            order = self._order(msg.joint_names)
            if order is None:
                return None
        pts = msg.points
        lengths = [len(p.positions) for p in pts]
        if len(pts) < 2 or any(k != self.n for k in lengths):
            self._reject("length", f"{len(pts)} points with {lengths} positions, expected >= 2 points of {self.n}")
            return None
        if not math.isfinite(sum(sum(p.positions) for p in pts)):
            self._reject("nan_inf", f"non-finite positions {[list(p.positions) for p in pts]}")
            return None
        ns = self._stamp_ok(msg.header.stamp)
        if ns is None:
            return None
        first, last = np.array(pts[0].positions, dtype=float), np.array(pts[-1].positions, dtype=float)
        if order is not None:
            first, last = first[order], last[order]
        return ns, first, last
