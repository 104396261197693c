"""Servo time: tick <-> ROS time stamp.  The servo loop's schedule (lockstep or absolute deadlines) is the
driver's, :mod:`pdtm_ros.core.servo_driver`."""
from __future__ import annotations

from builtin_interfaces.msg import Time

from pdtm_ros.core.servo_driver import tick_ns, tick_of_ns


class TickClock:
    """Servo tick ↔ ROS time stamp (tick k is ``k / rate`` s)."""

    def __init__(self, rate_hz: float):
        self.rate = rate_hz
        self.h = 1.0 / rate_hz

    def stamp_ns(self, k: int) -> int:
        return tick_ns(k, self.rate)

    def stamp(self, k: int) -> Time:
        return self.time_of_ns(self.stamp_ns(k))

    def tick_of_ns(self, stamp_ns: int) -> int:
        return tick_of_ns(stamp_ns, self.rate)

    @staticmethod
    def time_of_ns(stamp_ns: int) -> Time:
        return Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)

    def tick_of(self, stamp: Time) -> int:
        return self.tick_of_ns(stamp.sec * 1_000_000_000 + stamp.nanosec)


def stamp_seconds(stamp: Time) -> float:
    return stamp.sec + stamp.nanosec * 1e-9
