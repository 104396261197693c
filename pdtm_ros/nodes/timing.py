"""Servo time: tick <-> ROS time stamp, and the real-clock schedule on absolute deadlines."""
from __future__ import annotations

import time
from typing import Callable

import numpy as np
from builtin_interfaces.msg import Time


class TickClock:
    """Servo tick ↔ ROS time stamp (tick k is ``k / rate`` s)."""

    def __init__(self, rate_hz: float):
        self.rate = rate_hz
        self.h = 1.0 / rate_hz

    def stamp_ns(self, k: int) -> int:
        return int(round(k * 1e9 / self.rate))

    def stamp(self, k: int) -> Time:
        return self.time_of_ns(self.stamp_ns(k))

    def tick_of_ns(self, stamp_ns: int) -> int:
        return int(round(stamp_ns * self.rate / 1e9))

    @staticmethod
    def time_of_ns(stamp_ns: int) -> Time:
        return Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)

    def tick_of(self, stamp: Time) -> int:
        return self.tick_of_ns(stamp.sec * 1_000_000_000 + stamp.nanosec)


def stamp_seconds(stamp: Time) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


class RealTimeLoop:
    """Servo-rate schedule on absolute wall-clock deadlines (real clock mode).

    Tick k is due at ``t0 + k h``; a tick run more than one period after its
    deadline is counted late (never skipped: the plant's lab time stays
    aligned with the wall clock after a stall, by catching up).
    """

    def __init__(self, node, period: float, fn: Callable[[int], None]):
        self.node, self.h, self.fn = node, period, fn
        self.t0 = None
        self.k = 0
        self.late = 0
        self.lateness: list[float] = []

    @property
    def running(self) -> bool:
        return self.t0 is not None

    def start(self) -> None:
        self.t0 = time.monotonic()

    def time_to_next(self) -> float:
        return self.t0 + self.k * self.h - time.monotonic()

    def poll(self) -> None:
        """Run every tick that is due; ``fn(k)`` may return False when its inputs are not in yet,
        and the tick is tried again on the next event (its lateness counts)."""
        now = time.monotonic()
        while self.node.stop_reason is None and now >= self.t0 + self.k * self.h:
            lag = now - (self.t0 + self.k * self.h)
            if self.fn(self.k) is False:
                return
            self.lateness.append(lag)
            if lag > self.h:
                self.late += 1
            self.k += 1
            now = time.monotonic()

    def report(self) -> dict:
        """Ticks run, late ticks, tick lateness, and how far lab time (k h) is behind the wall clock now:
        ``lab time lag s`` (wall s since t0 minus lab s; one period when on time) and ``lab/wall ratio``."""
        lag = np.asarray(self.lateness) if self.lateness else np.zeros(1)
        wall = time.monotonic() - self.t0 if self.t0 is not None else 0.0
        return {"servo ticks": self.k, "late ticks": self.late,
                "late fraction": self.late / max(self.k, 1),
                "tick lateness p50 s": float(np.percentile(lag, 50)),
                "tick lateness p99 s": float(np.percentile(lag, 99)),
                "lab time lag s": wall - self.k * self.h,
                "lab/wall ratio": self.k * self.h / wall if wall > 0 else 0.0}

