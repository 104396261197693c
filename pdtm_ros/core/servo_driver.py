"""The servo loop's driver: who calls a servo role's ``tick(k)``, and when.

ROS-free.  As ros2_control's controller manager calls read/update/write of each controller, a driver owns
the servo loop and calls the tick of the servo role it drives (the AC, the specimen, the lab device); the
role only says what a tick does.  There are two drivers, one per clock mode, chosen once when a role
starts (:func:`driver_for`); the role's code then calls the same methods in both:

* :class:`Lockstep` (sim clock): no deadlines.  Tick k runs as soon as the messages it needs are in
  (:meth:`Lockstep.inputs_in`, from the callback that brought them); lab time is the ticks'.
* :class:`DeadlineLoop` (real clock): tick k is due at an absolute deadline ``t0 + k h`` on the monotonic
  clock; the spin loop sleeps until :meth:`DeadlineLoop.time_to_next` and calls :meth:`DeadlineLoop.poll`,
  which runs every tick due and counts the late ones.  This is the one deadline loop of the project and
  its one late-tick count: the nodes' (through :mod:`pdtm_ros.ros.runner`) and the lab device's
  (:mod:`pdtm_ros.hil.device`, its own loop on a socket).

A driver is also the seam a compiled servo tick plugs into: it calls ``tick(k)`` whatever runs it.
"""
from __future__ import annotations

import math
import time
from typing import Callable

CATCH_UP_PERIODS = 4  # a plant this many servo periods behind its deadline re-bases its grid instead of catching up
# (the burst of ticks a catch-up runs is an open loop on one held current: a window of 20 periods at 2048 Hz
# tripped the force limit in short rigs, 4 periods did not)
BUDGET_WINDOW_S = 0.010  # s: the window over which a real-clock loop's CPU budget is counted
BUDGET_SHARE = 0.6  # of each window, the CPU time (the loop thread's) its ticks may take; then it sleeps


def tick_ns(k: int, rate_hz: float) -> int:
    """Time (ns) of servo tick k on a grid that starts at 0: ``k / rate``.  (Plain Python that numba also
    compiles, to the same integers: the compiled servo path's stamps, pdtm_ros/ros/compiled.)"""
    return int(round(k * 1e9 / rate_hz))


def tick_of_ns(stamp_ns: int, rate_hz: float) -> int:
    """The servo tick of a stamp (ns) on that grid (the nearest)."""
    return int(round(stamp_ns * rate_hz / 1e9))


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


class OutOfStep(RuntimeError):
    """Lockstep: the inputs of tick ``k`` came while tick ``due`` was the next one."""

    def __init__(self, k: int, due: int):
        super().__init__(f"the inputs of tick {k} came while tick {due} was due")
        self.k, self.due = k, due


class Lockstep:
    """Sim clock: no deadlines; tick k runs when its inputs are in (:meth:`inputs_in`).

    ``in_order``: the ticks run one after the other from 0 (inputs for another tick: :class:`OutOfStep`);
    without it (a role whose ticks jump, e.g. an ideal AC's step ends) any tick runs.  The methods of
    :class:`DeadlineLoop` that have no meaning without deadlines do nothing here, so that a role calls
    the same ones in both clock modes."""

    deadlines = False  # (the spin loop has no deadline to wait for; PDTM_RT does not apply)
    running = False

    def __init__(self, rate_hz: float, tick: Callable[[int], object] | None = None, in_order: bool = True):
        self.rate, self.tick, self.in_order = rate_hz, tick, in_order
        self.k = -1  # the last tick run

    def start(self, stamp0_ns: int | None = None) -> None:
        """Nothing to start: tick 0 runs when its inputs are in."""

    def stamp_ns(self, k: int) -> int:
        """Time (ns) of tick k: ``k / rate`` (the sim clock's /clock time)."""
        return tick_ns(k, self.rate)

    def follow(self, stamp_ns: int, arrival: float) -> None:
        """Nothing to follow: each sample is answered in its turn."""

    def inputs_in(self, k: int):
        """The inputs of tick ``k`` are in: run it now (what the tick returns)."""
        if self.in_order and k != self.k + 1:
            raise OutOfStep(k, self.k + 1)
        self.k = k
        return self.tick(k)

    def time_to_next(self) -> float:
        return math.inf

    def poll(self) -> None:
        """Nothing is ever due: the ticks run from :meth:`inputs_in`."""

    def report(self) -> dict:
        return {}


class DeadlineLoop:
    """Real clock: the servo-rate schedule on absolute wall-clock deadlines.

    Tick k is due at ``t0 + k h`` (monotonic s); a tick run more than one period after its deadline is
    counted late (``late``, the one late-tick count).  ``stopped()`` true ends a :meth:`poll` between two
    ticks.  What happens when the loop falls behind is the driver's options:

    * a free-running loop (the plant's, :meth:`start`; ``catch_up=True``) catches up the ticks it is
      behind, back to back, so that its lab time stays on the wall clock; but a stall longer than
      ``rebase_after`` periods (``CATCH_UP_PERIODS``: the VM descheduled it, no emulated physics ran) is
      not replayed at once — a burst of ticks on one held valve current would be an open loop of that much
      lab time, which no lab has: the grid moves on by the whole periods lost (``stalls`` counted, the lab
      time lost reported, the stamps stay on the grid).  ``rebase_after=None``: never re-based, every tick
      caught up (the lab device: its plant waits for a fresh current before it runs open-loop, see
      :class:`pdtm_ros.core.plant.ValveHold`);
    * a loop that follows a sampled stream (the AC's, :meth:`follow`) runs tick j as soon as sample j is
      in, as an AC's loop runs on its transducers' sampling, and at the latest ``offset`` s after the
      samples' grid point (on the newest sample then); with ``catch_up=False`` it does not replay the ticks
      a stall made it miss (each would answer the same sample): they are counted late and skipped.

    ``tick(k)`` may return False when its inputs are not in yet: the tick then waits (``waiting``, counted
    once in ``waited``, its lateness counts) and is tried again at the next :meth:`poll`; meanwhile
    :meth:`time_to_next` is inf, so that the spin loop sleeps until an event brings them.  ``now`` is the
    monotonic time at which :meth:`poll` found the tick it runs due.

    A loop that falls behind yields: a CPU budget.  Its ticks may take ``budget`` (:data:`BUDGET_SHARE`) of
    each ``window`` s (:data:`BUDGET_WINDOW_S`) of the loop thread's CPU time; a poll that spends it returns
    and the loop sleeps to the window's end (:meth:`time_to_next`), however many ticks are due, so that the
    executor, the DDS threads, the watchdogs' publishers and the other processes still run (a loop under
    SCHED_FIFO would otherwise hold its core for as long as it is behind).  The ticks it could not run are
    late, and the behind-schedule rules above apply to them.  ``throttled`` counts the windows cut short.
    """

    deadlines = True

    def __init__(self, period: float, tick: Callable[[int], object], offset: float = 0.0, catch_up: bool = True,
                 rebase_after: int | None = CATCH_UP_PERIODS, stopped: Callable[[], bool] | None = None,
                 budget: float = BUDGET_SHARE, window: float = BUDGET_WINDOW_S):
        self.h, self.fn = period, tick
        self.offset, self.catch_up, self.rebase_after = offset, catch_up, rebase_after
        self.stopped = stopped or (lambda: False)
        self.budget, self.window = budget, window
        self.window_start = -math.inf  # monotonic s at which the budget's window began
        self.window_cpu = 0.0  # the loop thread's CPU s in its ticks since then
        self.resume_at = None  # monotonic s: the budget of the window is spent, the loop sleeps until then
        self.throttled = 0  # windows whose budget the ticks spent
        self.sampled = -1  # a following loop: the index of the newest sample in
        self.skipped = 0  # catch_up=False: ticks not run after a stall
        self.shift = 0  # free-running loop: grid periods given up to stalls (tick k is due at t0 + (k + shift) h)
        self.stalls = 0
        self.t0 = None
        self.stamp0_ns = None  # ROS time (ns) of tick 0 (start) / of the first sample followed
        self.k = 0
        self.late = 0
        self.lateness = Durations()
        self.now = None  # monotonic s at which the tick being run was found due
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

    def inputs_in(self, k: int) -> None:
        """Nothing to do at once: the tick runs at its deadline (the event that brought its inputs woke the
        spin loop, whose next :meth:`poll` runs it)."""

    def deadline(self, k: int) -> float:
        return self.t0 + (k + self.shift) * self.h

    def time_to_next(self) -> float:
        """s until this loop has work: its next deadline; none (inf) while its tick waits for inputs that
        only an event can bring (the spin loop then sleeps until one comes instead of polling)."""
        if self.waiting:
            return math.inf
        if self.resume_at is not None:
            return self.resume_at - time.monotonic()
        return self.deadline(self.k) - time.monotonic()

    def poll(self) -> None:
        """Run every tick that is due, within the CPU budget (see the class doc for a tick that waits, a
        stall and the budget)."""
        now = time.monotonic()
        if self.resume_at is not None:
            if now < self.resume_at:
                return
            self.resume_at = None
        while not self.stopped() and (now >= self.deadline(self.k) or self.k <= self.sampled):
            if now - self.window_start >= self.window:  # the budget's window is over: a new one from now
                self.window_start, self.window_cpu = now, 0.0
            lag = now - self.deadline(self.k)
            if not self.catch_up and lag > self.h:
                behind = int(lag / self.h)
                self.late += behind
                self.skipped += behind
                self.k += behind
                lag -= behind * self.h
            elif self.catch_up and self.rebase_after is not None and lag > self.rebase_after * self.h:
                behind = int(lag / self.h)
                self.shift += behind
                self.stalls += 1
                lag -= behind * self.h
            self.now = now
            cpu = time.thread_time()
            ran = self.fn(self.k)
            self.window_cpu += time.thread_time() - cpu
            if ran is False:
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
            if self.window_cpu > self.budget * self.window:  # the window's budget is spent: sleep to its end
                self.throttled += 1
                self.resume_at = self.window_start + self.window
                return

    def report(self) -> dict:
        """Ticks run, late ticks, tick lateness, windows over the CPU budget, stalls, and lab time against the
        wall clock over the ticks run: ``lab time lag s`` (wall time since tick 0 minus lab time at the last
        tick: its lateness and the lab time lost to stalls) and ``lab/wall ratio`` (lab time of the ticks run
        over the wall time they took)."""
        lag = self.lateness
        report = {"servo ticks": self.k, "late ticks": self.late, "late fraction": self.late / max(self.k, 1),
                  "tick lateness p50 s": lag.percentile(50), "tick lateness p99 s": lag.percentile(99),
                  "tick lateness max s": lag.max,
                  "windows over the CPU budget": self.throttled}  # (interfaces.OVER_BUDGET)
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


def driver_for(clock_mode: str, rate_hz: float, tick: Callable[[int], object] | None = None,
               stopped: Callable[[], bool] | None = None, in_order: bool = True, **deadline_options):
    """The driver of a servo role in ``clock_mode``: :class:`Lockstep` (``sim``) or :class:`DeadlineLoop`
    (``real``, with ``deadline_options``: ``offset``, ``catch_up``, ``rebase_after``)."""
    if clock_mode == "sim":
        return Lockstep(rate_hz, tick, in_order)
    return DeadlineLoop(1.0 / rate_hz, tick, stopped=stopped, **deadline_options)
