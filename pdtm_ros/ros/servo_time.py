"""Servo time: tick <-> ROS time stamp, and the real-clock schedule on absolute deadlines."""
from __future__ import annotations

import math
import time
from typing import Callable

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


CATCH_UP_PERIODS = 4  # a plant this many servo periods behind its deadline re-bases its grid instead of catching up
# (the burst of ticks a catch-up runs is an open loop on one held current: a window of 20 periods at 2048 Hz
# tripped the force limit in short rigs, 4 periods did not)


class Durations:
    """A fixed-size record of durations (s), for figures over a whole test: counts in log-spaced bins
    1 % wide from 1 µs to 100 s (below 1 µs counts as 0), plus the exact count, sum and maximum.  Its
    percentiles are within one bin (1 %) of the exact ones; its memory does not grow with the ticks."""

    LO, HI, PER_DECADE = 1e-6, 100.0, 230  # 10**(1/230) = 1.0101

    def __init__(self):
        self.bins = math.ceil(math.log10(self.HI / self.LO) * self.PER_DECADE)
        self.counts = [0] * (self.bins + 2)  # [0]: below LO; [bins + 1]: above HI
        self.n, self.total, self.max = 0, 0.0, 0.0

    def add(self, x: float) -> None:
        self.n += 1
        self.total += x
        if x > self.max:
            self.max = x
        i = 0 if x < self.LO else min(int(math.log10(x / self.LO) * self.PER_DECADE) + 1, self.bins + 1)
        self.counts[i] += 1

    def percentile(self, q: float) -> float:
        """The q-th percentile (0-100): the geometric middle of its bin (0 below 1 µs, at most the max)."""
        if self.n == 0:
            return 0.0
        rank, seen = q / 100.0 * (self.n - 1), 0
        for i, c in enumerate(self.counts):
            seen += c
            if seen > rank:
                break
        if i == 0:
            return 0.0
        return min(self.LO * 10 ** ((i - 0.5) / self.PER_DECADE), self.max)

    def mean(self) -> float:
        return self.total / self.n if self.n else 0.0


class RealTimeLoop:
    """Servo-rate schedule on absolute wall-clock deadlines (real clock mode).

    Tick k is due at ``t0 + k h`` (monotonic s); a tick run more than one period after its deadline is
    counted late.  A free-running loop (the plant's, :meth:`start`) catches up the ticks it is behind, back
    to back, so that its lab time stays on the wall clock; but a stall longer than ``CATCH_UP_PERIODS``
    (the VM descheduled it: no emulated physics ran) is not replayed at once — a burst of ticks on one held
    valve current would be an open loop of that much lab time, which no lab has: the grid moves on by the
    whole periods lost (``stall`` counted, the lab time lost reported, the DAQ's stamps stay on the grid).
    A loop that follows a sampled stream (the AC's, :meth:`follow`) runs tick j as soon as sample j is in,
    as an AC's loop runs on its transducers' sampling, and at the latest ``offset`` s after the samples'
    grid point (on the newest sample then); with ``catch_up=False`` it does not replay the ticks a stall
    made it miss (each would answer the same sample): they are counted late and skipped.
    """

    def __init__(self, node, period: float, fn: Callable[[int], None], offset: float = 0.0, catch_up: bool = True):
        self.node, self.h, self.fn = node, period, fn
        self.offset, self.catch_up = offset, catch_up
        self.sampled = -1  # a following loop: the index of the newest sample in
        self.skipped = 0  # catch_up=False: ticks not run after a stall
        self.shift = 0  # free-running loop: grid periods given up to stalls (tick k is due at t0 + (k + shift) h)
        self.stalls = 0
        self.t0 = None
        self.stamp0_ns = None  # ROS time (ns) of tick 0 (start) / of the first sample followed
        self.k = 0
        self.late = 0
        self.lateness = Durations()
        self.t_last = None  # monotonic s of the last tick run
        self.waiting = False  # the tick due returned False: it waits for inputs an event will bring
        self.waited = 0  # ticks that had to wait for their inputs

    @property
    def running(self) -> bool:
        return self.t0 is not None

    def start(self, stamp0_ns: int | None = None) -> None:
        """Start the grid now; ``stamp0_ns`` is tick 0's ROS time (the stamps of :meth:`stamp_ns`)."""
        self.t0 = time.monotonic()
        self.stamp0_ns = stamp0_ns

    def stamp_ns(self, k: int) -> int:
        """ROS time (ns) of tick k on the grid: a sampling clock's stamp of sample k."""
        return self.stamp0_ns + int(round((k + self.shift) * self.h * 1e9))

    def follow(self, stamp_ns: int, arrival: float) -> None:
        """Phase-lock to a stream sampled every ``h`` s: a sample stamped ``stamp_ns`` (ns, on the stream's
        grid) arrived at ``arrival`` (monotonic s).  The grid's tick 0 is placed at the earliest
        ``arrival - j h`` seen (j the sample's index since the first one; the least transport delay), and
        this loop's tick j is due ``offset`` s after it.  Samples off the grid by more than h/4 (a
        free-running source that was late) do not move the phase."""
        if self.stamp0_ns is None:
            self.stamp0_ns, self.k = stamp_ns, 0
        rel = (stamp_ns - self.stamp0_ns) * 1e-9
        j = round(rel / self.h)
        self.sampled = max(self.sampled, j)
        if abs(rel - j * self.h) > 0.25 * self.h:
            return
        t0 = arrival - j * self.h + self.offset
        if self.t0 is None or t0 < self.t0:
            self.t0 = t0

    def deadline(self, k: int) -> float:
        return self.t0 + (k + self.shift) * self.h

    def time_to_next(self) -> float:
        """s until this loop has work: its next deadline; none (inf) while its tick waits for inputs that
        only an event can bring (the spin loop then sleeps until one comes instead of polling)."""
        if self.waiting:
            return math.inf
        return self.deadline(self.k) - time.monotonic()

    def poll(self) -> None:
        """Run every tick that is due; ``fn(k)`` may return False when its inputs are not in yet:
        the tick then ``waiting`` (counted once in ``waited``) is tried again after the next event
        (its lateness counts)."""
        now = time.monotonic()
        while self.node.stop_reason is None and (now >= self.deadline(self.k) or self.k <= self.sampled):
            lag = now - self.deadline(self.k)
            if not self.catch_up and lag > self.h:
                behind = int(lag / self.h)
                self.late += behind
                self.skipped += behind
                self.k += behind
                lag -= behind * self.h
            elif self.catch_up and lag > CATCH_UP_PERIODS * self.h:
                behind = int(lag / self.h)
                self.shift += behind
                self.stalls += 1
                lag -= behind * self.h
            if self.fn(self.k) is False:
                if not self.waiting:
                    self.waiting, self.waited = True, self.waited + 1
                return
            self.waiting = False
            lag = max(lag, 0.0)  # (a tick its sample started before the deadline is on time)
            self.lateness.add(lag)
            if lag > self.h:
                self.late += 1
            self.k += 1
            self.t_last = now
            now = time.monotonic()

    def report(self) -> dict:
        """Ticks run, late ticks, tick lateness, stalls, and lab time against the wall clock over the ticks
        run: ``lab time lag s`` (wall time since tick 0 minus lab time at the last tick: its lateness and
        the lab time lost to stalls) and ``lab/wall ratio`` (lab time of the ticks run over the wall time
        they took)."""
        lag = self.lateness
        report = {"servo ticks": self.k, "late ticks": self.late, "late fraction": self.late / max(self.k, 1),
                  "tick lateness p50 s": lag.percentile(50), "tick lateness p99 s": lag.percentile(99),
                  "tick lateness max s": lag.max}
        if self.catch_up:
            report.update({"stalls past the catch-up window": self.stalls,
                           "lab time lost to stalls s": self.shift * self.h})
        else:
            report["ticks skipped after a stall"] = self.skipped
        if self.t_last is not None and self.k > 1:
            wall = self.t_last - self.t0
            report.update({"lab time lag s": wall - (self.k - 1) * self.h,
                           "lab/wall ratio": (self.k - 1) * self.h / wall if wall > 0 else 0.0})
        return report
