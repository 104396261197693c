"""The actuator controller's side of the PsD step protocol, free of ROS: events in, actions out.

:class:`AcSequencer` decides, for the AC node (``nodes/actuator_controller.py``) and the single-process
reference (:func:`pdtm_ros.core.psd_test.run_realistic`), which command is active at a servo tick, the
verdict on the sample that ends each step (the one the PDTC waits for), trips and the reset.  The per-tick
law with its limits is the ``guard``'s (:class:`~pdtm_ros.core.interlocks.ServoGuard`).  Like the PDTC's
:class:`~pdtm_ros.core.step_protocol.PdtcStepper` it publishes nothing: each event returns the actions
below, in the order they are to be carried out, and the node only dispatches them (a reset request's
last is its :class:`~pdtm_ros.core.step_protocol.Answer`).

Rules (README "Safety"):

* a command is ignored while the AC is tripped and when it was sent before the last reset; one that came
  too late trips the AC (sim clock: it starts at a tick the AC has answered already; real clock: older on
  arrival than ``command_timeout`` s); one received again (a restarted PDTC's re-send, :meth:`resent`)
  is counted and dropped;
* sim clock: each DAQ sample is answered exactly once, in order; at a step boundary the sample that ends
  the step is verified, then waits for the next command (lockstep); once tripped the hold runs its ramp
  and ``settle_ticks`` more, then the lockstep waits for a reset;
* real clock (:meth:`tick`): each tick answers the newest sample; a late command holds the last target
  (counted); the ticks before the first command verify the first sample and send nothing;
* watchdogs (:meth:`watch`): several overdue at one check trip in the order their limits ran out, so the
  trip names the first cause; a reset (:meth:`reset`) clears a trip only once no cause remains.

Stamps are integers ordered in time (ns of the DAQ samples' stamps in the rig, servo ticks in the
reference: ``ticks`` None); ``when`` of a command is a servo tick (sim clock) or a time in s (real clock,
``h`` s per tick); ``now`` is a monotonic time in s.  Units: SI (m, N, A).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from pdtm_ros.core.step_protocol import Answer, Interlock

ACCEPTED_KEPT = 1024  # accepted commands remembered, to know a re-sent one (far more than a PDTC re-sends)


# -- the AC's actions -----------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)  # (one per servo tick)
class Current:
    """Send the valve currents ``u`` (A, one per floor) answering the DAQ sample stamped ``stamp``."""

    stamp: int
    u: list


@dataclass(frozen=True)
class InterlockChanged:
    """Publish the interlock state ``lock``: a new verdict on a step's end sample, or a command accepted
    (a restarted PDTC learns from it that its command arrived)."""

    lock: Interlock


@dataclass(frozen=True)
class Tripped:
    """The AC tripped (``trip``: a :class:`~pdtm_ros.core.interlocks.Trip`; the commands queued are void):
    publish ``lock``, report it (ERROR)."""

    trip: object
    lock: Interlock


@dataclass(frozen=True)
class ValvesClosing:
    """The DAQ went stale while the AC was tripped already (the first cause stays): the valve currents
    ramp to zero."""

    detail: str


@dataclass(frozen=True)
class Rearmed:
    """The trip ``was`` was cleared: publish ``lock``, report it."""

    was: str
    lock: Interlock


class _Identity:
    """Stamps that are servo ticks (the reference)."""

    @staticmethod
    def stamp_ns(k: int) -> int:
        return k

    @staticmethod
    def tick_of_ns(stamp: int) -> int:
        return stamp


class AcSequencer:
    """The AC's step protocol around its ``guard`` (module doc).  ``ticks``: servo tick <-> stamp
    (``stamp_ns(k)``, ``tick_of_ns(stamp)``; None: stamps are ticks).  ``settle_ticks``: after a trip the
    hold is held this long, then a lockstep waits for a reset.  ``command_timeout`` s, ``daq_periods``
    servo periods: the real clock's watchdogs on a late command and a stale DAQ."""

    def __init__(self, guard, schedule, sim_clock: bool = True, h: float = 1.0, settle_ticks: int | None = None,
                 ticks=None, command_timeout: float = float("inf"), daq_periods: float = float("inf")):
        self.guard, self.schedule = guard, schedule
        self.sim_clock, self.h = sim_clock, h
        self.settle_ticks = schedule.hold_ticks if settle_ticks is None else settle_ticks
        self.ticks = _Identity() if ticks is None else ticks
        self.command_timeout, self.daq_periods = command_timeout, daq_periods
        self.daq_timeout = daq_periods * h
        self.lock = Interlock()  # what the AC publishes
        self.commands: deque = deque()  # (start tick or time, d_prev, d_next)
        self.active = None  # the command followed now (start, d_prev, d_next)
        self.verified = False  # the sample that ends the active step (or starts the test) has been verified
        self.min_start = -1  # commands stamped earlier are from before the last reset (dropped)
        self._reported_trips = 0
        self._accepted: dict = {}  # stamp -> (d_prev, d_next) of the newest accepted commands
        self.samples: deque = deque()  # sim: DAQ samples (tick, stamp, x, f) waiting for their command
        self.next_tick = 0  # sim: the next DAQ tick to answer
        self.latest = None  # the newest DAQ sample (stamp, x, f) ...
        self.latest_t = None  # ... and its arrival, s
        self._last_answered = None  # real clock: the stamp of the sample the last tick answered
        self.ignored_commands = 0  # a step abandoned at a trip, or sent before the last reset
        self.duplicate_commands = 0
        self.waiting_ticks = 0  # real clock: ticks that held the last target, waiting for a command
        self.repeated_samples = 0  # real clock: ticks that found no new DAQ sample

    # -- events -----------------------------------------------------------------------------------
    def resent(self, stamp: int, d_first, d_last) -> bool:
        """A command with the stamp and the end positions (m) of one accepted before: counted, to be
        dropped (checked before the message gate, which would refuse its old stamp)."""
        seen = self._accepted.get(stamp)
        if seen is None or not (np.array_equal(d_first, seen[0]) and np.array_equal(d_last, seen[1])):
            return False
        self.duplicate_commands += 1
        return True

    def on_command(self, stamp: int, d_prev, d_next, tick: int | None = None) -> list:
        """A step's command (ramp from ``d_prev`` to ``d_next``, m) following the sample ``stamp`` (it starts
        at that sample's tick, sim, or time, real).  ``tick``: the one a trip takes effect at (None: the
        next the lockstep answers)."""
        if self.guard.trip is not None or stamp < self.min_start:
            self.ignored_commands += 1
            return []
        if self.sim_clock:
            start = self.ticks.tick_of_ns(stamp)
            if start < self.next_tick:
                return self.trip("watchdog", f"stale command: it starts at tick {start}, the AC is at tick "
                                             f"{self.next_tick}", tick)
        else:
            start = stamp * 1e-9
            age = (self.latest[0] - stamp) * 1e-9 if self.latest is not None else 0.0
            if age > self.command_timeout:
                return self.trip("watchdog", f"stale command: {age:.3f} s old on arrival (limit "
                                             f"watchdog.command_timeout = {self.command_timeout:g} s)", tick)
        self.commands.append((start, d_prev, d_next))
        self.lock = replace(self.lock, command_ns=stamp)
        self._accepted[stamp] = (d_prev, d_next)
        while len(self._accepted) > ACCEPTED_KEPT:
            self._accepted.pop(next(iter(self._accepted)))
        return self._drain() + [InterlockChanged(self.lock)]  # (sim: the lockstep's next current first)

    def on_sample(self, stamp: int, x, f, now: float) -> list:
        """A DAQ sample (x m, f N) arrived at ``now``; sim clock: answered in its turn."""
        self.latest, self.latest_t = (stamp, x, f), now
        if not self.sim_clock:
            return []
        self.samples.append((self.ticks.tick_of_ns(stamp), stamp, x, f))
        return self._drain()

    def tick(self, k: int, now: float) -> list:
        """Real clock: servo tick ``k`` on the newest sample."""
        if self.latest is None:
            return []
        stamp, x, f = self.latest
        g = self.guard
        out = []
        if g.trip is None:
            d = self.target(stamp * 1e-9)
            if d is None:
                out = self._verify(stamp, k, x, f) + self._reported()
                if self.active is None:  # before the first command: the first sample verified, no output yet
                    return out
                d = self.active[2]  # hold the last target until the next command arrives
                self.waiting_ticks += 1
        else:
            d = None
            if not g.feedback and now - self.latest_t <= self.daq_timeout:
                g.regain_feedback(x, f)
        u = g.current(x, f, d, k)
        out += self._reported()
        if stamp == self._last_answered:
            self.repeated_samples += 1  # no new DAQ sample since the last tick: the newest one again
        self._last_answered = stamp
        out.append(Current(stamp, u.tolist()))
        return out

    def trip(self, cause: str, detail: str, tick: int | None = None) -> list:
        """Trip from outside the servo law (e-stop, watchdog) at ``tick`` (None: the next the lockstep
        answers); the first cause is kept."""
        self.guard.trip_now(cause, detail, self.next_tick if tick is None else tick)
        return self._reported() + self._drain()

    def watch(self, now: float, silent: tuple[float, str] | None, pdtc_running: bool, tick: int | None = None) -> list:
        """The watchdogs: ``silent`` (s past the limit, what) of the peers whose heartbeats stopped, or None;
        real clock, a stale DAQ and (``pdtc_running``) a late command.  Several overdue trip in the order
        their limits ran out, so the trip names the first cause (a dead building: its DAQ before its
        heartbeat)."""
        overdue = []  # (s past its limit, what to do)
        if silent is not None:
            overdue.append((silent[0], lambda: self.trip("watchdog", silent[1], tick)))
        real = not self.sim_clock and self.latest_t is not None  # (real clock, with a DAQ sample heard)
        if real and self.guard.feedback:
            age = now - self.latest_t
            if age > self.daq_timeout:
                overdue.append((age - self.daq_timeout, lambda: self._lose_feedback(age, tick)))
        out = []
        for _past, act in sorted(overdue, key=lambda o: -o[0]):
            out += act()
        if real and self.guard.trip is None and self.active is not None and not self.commands and pdtc_running:
            late = self.latest[0] * 1e-9 - (self.active[0] + self.schedule.ticks * self.h)
            if late > self.command_timeout:
                out += self.trip("watchdog", f"command late: no command for the next step {late:.3f} s after the "
                                             f"last step ended (limit watchdog.command_timeout = "
                                             f"{self.command_timeout:g} s)", tick)
        return out

    def reset(self, blockers: list[str], now: float) -> list:
        """A reset request; ``blockers``: what stands in its way outside (silent peers).  Cleared once no
        cause remains: the next command ramps from the hold position and starts at (sim) / follows (real)
        the sample the AC resumes at; real clock, the hold position is held until then."""
        g = self.guard
        if g.trip is None:
            return [Answer(True, "the interlock is armed: nothing to reset")]
        blockers = list(blockers)
        if self.latest is None:
            blockers.append("no DAQ sample yet")
        else:
            if not self.sim_clock and now - self.latest_t > self.daq_timeout:
                blockers.append(f"DAQ stale: no sample for {now - self.latest_t:.3f} s")
            blockers += g.reset_blockers(self.latest[1], self.latest[2])
        if blockers:
            return [Answer(False, f"reset refused: {'; '.join(blockers)}")]
        was = g.trip.detail
        g.reset()
        self.commands.clear()
        hp = g.hold_position
        if self.sim_clock:
            resume, self.active = self.ticks.stamp_ns(self.next_tick), None
        else:
            resume = self.latest[0]
            self.active = (resume * 1e-9 - self.schedule.ticks * self.h, hp, hp)
        self.min_start = resume
        self.verified = False
        self.lock = replace(self.lock, armed=True, resume_ns=resume, detail=f"reset after: {was}")
        return [Rearmed(was, self.lock), *self._drain(),
                Answer(True, f"interlock reset (was: {was}); the PDTC resumes from its last completed step "
                                  "unless paused")]

    # -- a step boundary: the reference drives these directly ---------------------------------------
    def target(self, when) -> np.ndarray | None:
        """Command (m) at ``when``; None if the step's command is not there yet (a step boundary)."""
        while self.commands and self.commands[0][0] <= when:
            self.active = self.commands.popleft()
            self.verified = False
        if self.active is None:
            return None
        start, d_prev, d_next = self.active
        j = when - start if self.sim_clock else int(round((when - start) / self.h))
        if j >= self.schedule.ticks:
            return None
        return self.schedule.command(d_prev, d_next, j)

    def verify_step_end(self, stamp: int, tick: int, x, f) -> list:
        """At a step boundary, once: the verdict on the sample (x m, f N) that ends the active step (at the
        start: against the hold position), or the trip."""
        if self.guard.trip is not None:
            return self._reported()
        return self._verify(stamp, tick, x, f) + self._reported()

    def _reported(self) -> list:
        """The guard's trip not reported yet (the commands queued are void), as a :class:`Tripped`."""
        g = self.guard
        if g.trips == self._reported_trips:
            return []
        self._reported_trips = g.trips
        self.commands.clear()
        trip = g.trip
        self.lock = replace(self.lock, armed=False, trips=g.trips, resume_ns=-1, detail=trip.detail,
                            trip=trip.report())
        return [Tripped(trip, self.lock)]

    # -- sim clock: ticks answered outside (the AC's compiled loop, ros/compiled/ac_loop.py) ------------
    def block(self, k: int) -> tuple | None:
        """Sim: the servo ticks from tick ``k`` (the next to answer, no sample queued) that need nothing of
        the sequencer, each answered on its own sample by eq. (1) outside it: ``(ticks, j0, d_from, d_to,
        fractions, armed)``, ticks ``j0, j0 + 1, ...`` of a command from ``d_from`` to ``d_to`` (m) along
        ``fractions`` (:func:`~pdtm_ros.core.steps.step_command`), with the limits checked
        (:func:`~pdtm_ros.core.interlocks.checked_current`; ``armed``: the active step's ticks left) or not
        (tripped: the hold law's ramp and settle ticks left).  None: sample k is the sequencer's
        (:meth:`on_sample`: a step boundary, or the hold done).  Then :meth:`answered`."""
        g = self.guard
        if g.trip is None:
            if self.target(k) is None:
                return None
            start, d_prev, d_next = self.active
            ticks = self.schedule.ticks - (k - start)
            if self.commands:  # (a command queued for a tick inside this step takes over there)
                ticks = min(ticks, self.commands[0][0] - k)
            return ticks, k - start, d_prev, d_next, self.schedule.fractions, True
        left = g.hold_left(self.settle_ticks)
        if not g.feedback or left <= 0:
            return None
        hold_from, hold_to, fractions = g.hold_ramp()
        return left, 0, hold_from, hold_to, fractions, False

    def answered(self, ticks: int, d, sample, now: float, code: int = 0) -> list:
        """Sim: ``ticks`` samples from :attr:`next_tick` on were answered outside as :meth:`block` said, the
        last with command ``d`` (m); ``sample`` (stamp, x m, f N; None: none taken) is the newest sample
        taken, at ``now``.  ``code``: the limit ``checked_current`` reported on that sample, the one after
        them (not answered; ``d`` its command, the guard's output its current): the guard trips on it and
        the hold answers it, as in :meth:`on_sample`.  Returns the actions (the :class:`Tripped`)."""
        g = self.guard
        if sample is not None:
            self.latest, self.latest_t = sample, now
        if ticks:
            if g.trip is None:
                g.armed_ticks(ticks, d)
            else:
                g.held(ticks, d)
            self.next_tick += ticks
        if not code:
            return []
        g.tick = self.next_tick
        g.trip_on_limit(code, sample[1], sample[2], d)
        return self._reported()

    # -- inside -----------------------------------------------------------------------------------
    def _verify(self, stamp: int, tick: int, x, f) -> list:
        """Once per step boundary: a new verdict (or nothing: verified before, or it tripped)."""
        if self.verified:
            return []
        self.verified = True
        d = self.active[2] if self.active is not None else self.guard.hold_position
        if not self.guard.verify(x, f, d, tick):
            return []
        self.lock = replace(self.lock, checked_ns=stamp, checked_trips=self.guard.trips, checked_x=x, checked_f=f)
        return [InterlockChanged(self.lock)]

    def _drain(self) -> list:
        """Sim: answer the queued DAQ samples in order while their step's command is known (or the hold
        runs); at a step boundary the sample that ends the step is verified, then it waits for the command."""
        out: list = []
        g = self.guard
        while self.sim_clock and self.samples:
            k, stamp, x, f = self.samples[0]
            d = None
            if g.trip is None:
                d = self.target(k)
                if d is None:
                    out += self._verify(stamp, k, x, f)
                    if g.trip is None:
                        return out  # the lockstep waits for the next command
                    # tripped on this very sample: the hold answers it
            elif g.hold_done(self.settle_ticks):
                return out  # held: the lockstep waits for a reset
            u = g.current(x, f, d, k)
            out += self._reported()
            self.samples.popleft()
            out.append(Current(stamp, u.tolist()))
            self.next_tick = k + 1
        return out

    def _lose_feedback(self, age: float, tick: int | None) -> list:
        """The DAQ is stale (real clock): trip, and ramp the valve currents to zero."""
        detail = (f"DAQ stale: no sample for {age:.3f} s (limit watchdog.daq_periods = {self.daq_periods} servo "
                  f"periods, {self.daq_timeout:.3f} s)")
        first = self.guard.lose_feedback(detail, self.next_tick if tick is None else tick)
        return ([] if first else [ValvesClosing(detail)]) + self._reported()
