"""The PsD step protocol, free of ROS: what the PDTC and the AC decide at each step, as objects that take
samples, verdicts and operator events and return actions instead of publishing.

:class:`PdtcStepper` is the PsD test controller's side: it integrates eq. (2) from the end-of-step sample
(:class:`~pdtm_ros.core.integrators.PsDIntegrator`), issues the command of the next step, abandons a step
the interlock tripped during, holds between steps (operator pause, watchdog, e-stop, a tripped interlock)
and takes up a checkpoint after a crash.  :class:`AcSequencer` is the actuator controller's side: which
command is active at a servo tick, the verification of the sample that ends a step (the verdict the PDTC
waits for), trips and the reset.  The AC's per-tick law with its limits is
:class:`~pdtm_ros.core.interlocks.ServoGuard`; the sequencer only decides what it is asked to do.

The rig nodes (``nodes/pdtc.py``, ``nodes/actuator_controller.py``) move messages in and out of these
objects; the single-process reference (:func:`pdtm_ros.core.psd_test.run_ideal`, ``run_realistic``)
drives the very same objects, with the servo ticks of a step as one block between an :class:`Issue` and
the verdict.  Stamps are integers ordered in time: ns of the DAQ samples' stamps in the rig, servo tick
indices in the reference.  Units: SI (m, N, A).

Rules (README "Safety"):

* a step is complete only when the AC verified its end sample in the same trip epoch as its command
  (``checked_trips == cmd_trips``, ``checked_ns >=`` the step's end stamp); a step in progress at a
  trip is abandoned, never integrated from a measurement taken after the trip, and issued again from
  the last completed step once the interlock is reset;
* the PDTC holds only between steps: a pause lets the step in progress finish;
* after a crash the PDTC takes up its checkpoint and learns from the AC's present verdict whether its
  predecessor's last command reached the AC (``command_ns``): then the step is in progress (and its end
  sample, if verified, is the AC's ``checked_x``/``checked_f``), else the command is issued.

With a client in the integrator's place (``PdtcStepper(..., client=True)``: OpenSees's ``genericClient``
driving the lab as an experimental site, ``nodes/site_server.py``) the rules are the same; the client
integrates the equation of motion itself, so after each completed step the stepper waits for the client's
next displacement (:meth:`PdtcStepper.command`) instead of predicting it, and the test ends when the client
ends it (:meth:`PdtcStepper.end`), after the step in progress, not with the record.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

RECENT = 1024  # DAQ samples the PDTC keeps (the start after a trip before the first step may need a past one)


@dataclass
class Interlock:
    """The AC's interlock state as /pdtm/interlock carries it (stamps: ns of the DAQ samples, or ticks)."""

    armed: bool = True
    trips: int = 0  # trips since the AC started
    checked_ns: int = -1  # the last DAQ sample verified at a step end
    checked_trips: int = 0  # trips counted when it was verified
    resume_ns: int = -1  # after a reset: sim, the sample the next command starts at; real, the newest sample
    command_ns: int = -1  # the stamp the newest command the AC accepted follows
    checked_x: list = field(default_factory=list)  # the verified sample checked_ns: displacements, m
    checked_f: list = field(default_factory=list)  # ... and forces, N
    detail: str = ""  # one line: the trip, or what the interlock is doing
    trip: dict = field(default_factory=dict)  # core Trip.report() of the latest trip


# -- the PDTC's actions ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Issue:
    """Send the command of step ``step``: a ramp from ``d_prev`` to ``d_next`` (m), then hold, following
    the sample stamped ``follows``."""

    step: int
    d_prev: np.ndarray
    d_next: np.ndarray
    follows: int


@dataclass(frozen=True)
class Integrated:
    """The end sample of step ``step`` (0: the first sample, the start) was integrated: ``state`` (d m, v m/s,
    a m/s^2) from the measured force ``f`` (N) of the sample (``stamp``, ``x`` m) that ended the step to
    command ``d_cmd`` (m).  ``checkpoint``: what a restarted PDTC needs (None once the test is done, and from a
    stepper that keeps no checkpoints)."""

    step: int
    first: bool
    state: object
    d_cmd: np.ndarray
    stamp: int
    x: np.ndarray
    f: np.ndarray
    checkpoint: dict | None


@dataclass(frozen=True)
class Hold:
    """The PDTC holds after step ``step`` (``in_progress``: the next one is still running) because ``why``."""

    step: int
    in_progress: bool
    why: str


@dataclass(frozen=True)
class Abandoned:
    """The interlock tripped during ``what`` (step n or "the start"): void; runs again from step ``step``."""

    what: str
    step: int


@dataclass(frozen=True)
class Done:
    """The test is over after ``steps`` completed steps (``why``: who ended it, if not the record's end)."""

    steps: int
    why: str = ""


class PdtcStepper:
    """The PDTC's step loop: eq. (2) integrated step by step from the measured end-of-step force.

    ``end_of_step(follows)``: the stamp from which a sample ends the step whose command follows the sample
    ``follows``.  ``interlocked``: an AC verifies each step's end sample (realistic AC).  ``sim_clock``: no
    lab time passes while the PDTC holds (else the next command follows the newest sample).

    ``client``: a client integrates the equation of motion (OpenSees's genericClient; the module doc): the
    ``integrator`` only starts and corrects (``start(f, ag0)``, ``correct(f)``: the PsD state of a step
    from the client's displacement and the measured force; it never predicts and keeps no checkpoint),
    each next command is the client's (:meth:`command`, once :meth:`awaits_command`), and the client ends
    the test (:meth:`end`); ``ag`` is then the configured record (its steps: the nominal length).

    ``checkpoints``: each :class:`Integrated` carries the checkpoint of its step (what the PDTC node writes);
    False: none (a run in one process, which is never restarted)."""

    def __init__(self, integrator, ag, n: int, end_of_step: Callable[[int], int], interlocked: bool,
                 sim_clock: bool = True, client: bool = False, checkpoints: bool = True):
        self.integrator, self.ag = integrator, ag
        self.checkpoints = checkpoints
        self.steps = len(ag) - 1
        self.end_of_step = end_of_step
        self.interlocked, self.sim_clock = interlocked, sim_clock
        self.step = 0  # steps completed
        self.d_prev = np.zeros(n)
        self.d_cmd = np.zeros(n)
        self.started = False
        self.done = False
        self.recent: deque = deque(maxlen=RECENT)  # accepted DAQ samples (stamp, x, f)
        self.read_ns: int | None = 0  # the step's end sample is the first with a stamp >= this (None: not known)
        self.pending = None  # that sample, once in
        self.issued = False  # the command of step self.step + 1 is out: the step is in progress
        self.next_follows: int | None = None  # the stamp the next command follows (the sample just integrated)
        self.lock: Interlock | None = None  # the AC's interlock as last heard
        self.cmd_trips = 0  # the AC's trip count when the step in progress was commanded
        self.paused: dict[str, str] = {}  # why the PDTC holds: operator, watchdog, estop (ideal AC)
        self.resumed: dict | None = None  # a checkpoint taken up, until the AC's interlock told how to go on
        self.samples_from_ac = 0  # step end samples taken from the AC's verdict, not from the DAQ
        self.client = client  # the next command is the client's (and the client ends the test)
        self.awaiting: str | None = None  # client: why the next command is not known yet
        self.ending: str | None = None  # client: why the test ends after the step in progress

    # -- events -----------------------------------------------------------------------------------
    def on_sample(self, stamp: int, x, f) -> list:
        """A DAQ sample (x m, f N) was accepted."""
        sample = (stamp, x, f)
        self.recent.append(sample)
        if self.pending is None and self.read_ns is not None and stamp >= self.read_ns:
            self.pending = sample
            return self.advance()
        return []

    def on_verdict(self, lock: Interlock) -> list:
        """The AC's interlock state (a verdict on a step's end sample, a trip, a reset, an accepted command)."""
        self.lock = lock
        return self.advance()

    def pause(self, key: str, why: str) -> list:
        """Hold after the step in progress (``key``: operator, watchdog, estop)."""
        self.paused[key] = why
        return self.advance()

    def resume(self) -> tuple[str, list]:
        """Go on (the caller checked the interlock is armed and the peers are alive): (what it was, actions)."""
        was = "; ".join(self.paused.values())
        self.paused.clear()
        if not self.sim_clock and not self.issued:
            self.next_follows = None  # time went on: the next command follows the newest sample
        return was, self.advance()

    def held(self) -> str | None:
        """Why the PDTC holds between steps (None: it goes on)."""
        why = list(self.paused.values())
        if self.interlocked and self.lock is not None and not self.lock.armed:
            why.append(f"interlock tripped: {self.lock.detail}")
        return "; ".join(why) if why else None

    # -- a client in the integrator's place (``client=True``) ---------------------------------------
    def awaits_command(self) -> bool:
        """The last step (or the start) is complete and the client's next displacement is not in yet: the
        step the client asked for is over (its measured force is the integrator's), :meth:`command` may come."""
        return self.awaiting is not None and not self.done

    def command(self, d) -> list:
        """The client's next displacement (m): the command of step self.step + 1, issued unless the PDTC
        holds (then once it goes on).  A hold for the client is a hold between steps like any other: with
        the real clock lab time went on meanwhile, so the command follows the newest sample."""
        if not self.awaits_command():
            raise RuntimeError(f"command: step {self.step + 1} is in progress or the test is over; a client's next "
                               "displacement waits until awaits_command()")
        self.awaiting = None
        self.d_cmd = np.array(d, dtype=float)
        if not self.sim_clock:
            self.next_follows = None
        return self.advance()

    def end(self, why: str) -> list:
        """The client ended the test (``why``: how): Done once the step in progress is complete (a step
        abandoned at a trip is not run again); nothing more is issued."""
        if self.ending is None:
            self.ending = why
        return self.advance()

    # -- the step loop ----------------------------------------------------------------------------
    def advance(self) -> list:
        """Complete the step in progress if its end sample is in (and verified), then issue the next
        command unless the PDTC holds."""
        if self.done or self.resumed is not None:
            return []
        out: list = []
        lock = self.lock
        if self.interlocked:
            if lock is None:
                return out
            if lock.trips != self.cmd_trips and not self.end_verified(lock):
                out += self._abandon(lock)
            if lock.armed and self.read_ns is None and not self.started:
                self.read_ns = lock.resume_ns  # start from the sample the AC resumes at
                self._find_pending()
        in_step = self.issued or not self.started
        if self.interlocked and self.pending is None and in_step and self.end_verified(lock) \
                and len(lock.checked_x):
            self._take_verified(lock)
        s = self.pending
        if s is not None and in_step:
            if not self.interlocked or (lock.checked_ns >= s[0] and lock.checked_trips == self.cmd_trips):
                self.pending = None
                out += self._complete(s)
                if self.done:
                    return out
        if self.ending is not None and self.started and not self.issued:
            self.done = True  # the client ended the test: after the step in progress, if any
            return out + [Done(self.step, f"{self.ending} after step {self.step}")]
        if self.started and not self.issued and self.held() is None and self.awaiting is None:
            out.append(self._issue())
        why = self.held()
        if why is not None:
            out.append(Hold(self.step, self.issued, why))
        return out

    def end_verified(self, lock: Interlock) -> bool:
        """The AC verified the end of the step in progress (or the start) before any trip since its
        command: that step is complete, even if the AC tripped afterwards (its hold goes to this step's
        command), and is integrated once its DAQ sample is in."""
        return self.read_ns is not None and lock.checked_trips == self.cmd_trips and lock.checked_ns >= self.read_ns

    def _take_verified(self, lock: Interlock) -> None:
        """The step's end sample (or the first) as the AC verified it: always in a sim-clock rig (the PDTC
        does not read the DAQ there), else when the DAQ's own copy is not here.  The same sample, bit for bit."""
        self.pending = (lock.checked_ns, np.asarray(lock.checked_x), np.asarray(lock.checked_f))
        self.samples_from_ac += 1

    def _abandon(self, lock: Interlock) -> list:
        """The AC tripped since the step in progress was commanded: that step is void."""
        out = []
        if self.issued or not self.started:
            out.append(Abandoned(f"step {self.step + 1}" if self.started else "the start", self.step))
        self.cmd_trips = lock.trips
        self.issued = False
        self.pending = None
        self.read_ns = None
        self.next_follows = None
        return out

    def _find_pending(self) -> None:
        if self.recent and self.recent[-1][0] >= self.read_ns:
            self.pending = next(s for s in self.recent if s[0] >= self.read_ns)

    def _complete(self, sample) -> list:
        """Integrate the step's end sample (the first sample at the start): eq. (2)'s correction with the
        measured force; then predict the next command."""
        stamp, x_m, f_m = sample
        first = not self.started
        if first:
            self.started = True
            state = self.integrator.start(f_m, self.ag[0])
        else:
            state = self.integrator.correct(f_m)
            self.step += 1
        self.issued = False
        self.read_ns = None  # nothing to read until the next command is out
        d_done = self.d_cmd
        if self.step >= self.steps and not self.client:
            self.done = True
            return [Integrated(self.step, first, state, d_done, stamp, x_m, f_m, None), Done(self.steps)]
        self.d_prev = self.d_cmd
        self.next_follows = stamp
        if self.client:  # the client predicts: wait for its next displacement (no checkpoint: it holds the state)
            self.awaiting = "waiting for the client's next displacement"
            return [Integrated(self.step, first, state, d_done, stamp, x_m, f_m, None)]
        self.d_cmd = self.integrator.predict(self.ag[self.step + 1])
        return [Integrated(self.step, first, state, d_done, stamp, x_m, f_m,
                           self.checkpoint() if self.checkpoints else None)]

    def _issue(self) -> Issue:
        """The command of step self.step + 1, following the sample just integrated or, after a trip or
        (real clock) a pause, the sample the AC resumes at (sim) / the newest sample (real)."""
        follows = self.next_follows
        if follows is None or self.interlocked and self.lock.trips != self.cmd_trips:  # after a hold
            follows = self.lock.resume_ns if self.sim_clock else self.recent[-1][0]
        self.next_follows = None
        self.issued = True
        if self.interlocked:
            self.cmd_trips = self.lock.trips
        self.read_ns = self.end_of_step(follows)
        self.pending = None
        self._find_pending()
        return Issue(self.step + 1, self.d_prev, self.d_cmd, follows)

    # -- checkpoint and restart -------------------------------------------------------------------
    def checkpoint(self) -> dict:
        """After a completed step: the PDTC's part of what a restarted PDTC needs."""
        return dict(step=self.step, steps=self.steps, integrator=self.integrator.checkpoint(),
                    d_prev=self.d_prev.tolist(), d_cmd=self.d_cmd.tolist(), follows_ns=self.next_follows,
                    cmd_trips=self.cmd_trips)

    def restore(self, ck: dict) -> None:
        """Take up a checkpoint (validated by the caller); the PDTC waits for the AC's present verdict
        (:meth:`take_up`) before it goes on."""
        self.integrator.restore(ck["integrator"])
        self.step, self.cmd_trips = int(ck["step"]), int(ck["cmd_trips"])
        self.d_prev, self.d_cmd = np.asarray(ck["d_prev"], float), np.asarray(ck["d_cmd"], float)
        self.started, self.read_ns = True, None
        self.resumed = ck

    def take_up(self, lock: Interlock) -> tuple[bool, Issue | None]:
        """Resumed, with the AC's present interlock state: (the step was in progress, the command to send
        again as it was — the recorder may not have had it — or None); then :meth:`advance`."""
        self.lock = lock
        follows = int(self.resumed["follows_ns"])
        again = None
        in_progress = lock.command_ns >= follows  # the predecessor's command reached the AC
        if in_progress:
            if lock.command_ns == follows:
                again = Issue(self.step + 1, self.d_prev, self.d_cmd, follows)
            self.issued = True
            self.read_ns = self.end_of_step(lock.command_ns)
            if self.end_verified(lock) and len(lock.checked_x):
                self._take_verified(lock)  # (real clock: the DAQ's samples now are later ones)
            else:
                self._find_pending()
        else:  # real clock: time went on, the command follows the newest sample
            self.next_follows = follows if self.sim_clock else None
        self.resumed = None
        return in_progress, again


# -- the AC's side ----------------------------------------------------------------------------------
class AcSequencer:
    """Which command the AC follows at each servo tick, the verdict on each step's end sample, trips and
    the reset; the per-tick law is the ``guard``'s (:class:`~pdtm_ros.core.interlocks.ServoGuard`).

    ``when`` is a servo tick (sim clock, and the reference) or a time in s (real clock, ``h`` s per tick).
    ``settle_ticks``: after a trip the hold is held this long, then a lockstep waits for a reset."""

    def __init__(self, guard, schedule, sim_clock: bool = True, h: float = 1.0, settle_ticks: int | None = None,
                 lock: Interlock | None = None):
        self.guard, self.schedule = guard, schedule
        self.sim_clock, self.h = sim_clock, h
        self.settle_ticks = schedule.hold_ticks if settle_ticks is None else settle_ticks
        self.lock = Interlock() if lock is None else lock  # what the AC publishes
        self.commands: deque = deque()  # (start tick or time, d_prev, d_next)
        self.active = None
        self.verified = False  # the sample that ends the active step (or starts the test) has been verified
        self.min_start = -1  # commands stamped earlier are from before the last reset (dropped)
        self._reported_trips = 0

    def accept(self, stamp: int, start, d_prev, d_next, stale: bool = False) -> str:
        """A command following the sample ``stamp``, starting at ``start``: 'ignored' (a step abandoned at a
        trip, or sent before the last reset), 'stale' (it came too late: the caller trips the AC) or
        'accepted'."""
        if self.guard.trip is not None or stamp < self.min_start:
            return "ignored"
        if stale:
            return "stale"
        self.commands.append((start, d_prev, d_next))
        self.lock.command_ns = stamp
        return "accepted"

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

    def verify_boundary(self, stamp: int, tick: int, x, f) -> bool | None:
        """Once per step boundary: the sample (x m, f N) that ends the active step, against the step's command
        (at the start: the hold position).  True: a new verdict (``lock.checked_*``: publish it); None:
        verified before; False: it tripped (:meth:`new_trip`)."""
        if self.verified:
            return None
        self.verified = True
        d = self.active[2] if self.active is not None else self.guard.hold_position
        if self.guard.verify(x, f, d, tick):
            self.lock.checked_ns, self.lock.checked_trips = stamp, self.guard.trips
            self.lock.checked_x, self.lock.checked_f = [float(v) for v in x], [float(v) for v in f]
            return True
        return False

    def answer(self, stamp: int, tick: int, x, f) -> tuple[np.ndarray | None, bool]:
        """Sim clock: (the current (A) for the sample at ``tick`` in its turn, or None: the lockstep waits for
        the next command, or for a reset once the hold is held; a new verdict on a step's end: publish it)."""
        g = self.guard
        while True:
            if g.trip is None:
                d = self.target(tick)
                if d is None:
                    ok = self.verify_boundary(stamp, tick, x, f)
                    if ok is not False:
                        return None, ok is True
                    continue  # it tripped on this sample: the hold answers it
            elif g.hold_done(self.settle_ticks):
                return None, False  # held: the lockstep waits for a reset
            else:
                d = None
            return g.current(x, f, d, tick), False

    def trip(self, cause: str, detail: str, tick: int) -> None:
        """Trip from outside the servo law (e-stop, watchdog); the first cause is kept."""
        self.guard.trip_now(cause, detail, tick)

    def new_trip(self):
        """The guard's trip not reported yet (its Trip; the commands queued are void), or None."""
        g = self.guard
        if g.trips == self._reported_trips:
            return None
        self._reported_trips = g.trips
        self.commands.clear()
        trip = g.trip
        self.lock.armed, self.lock.trips, self.lock.resume_ns = False, g.trips, -1
        self.lock.detail, self.lock.trip = trip.detail, trip.report()
        return trip

    def reset(self, resume: int, active_from=None) -> str:
        """Clear the trip (the caller checked nothing stands in the way): the next command ramps from the
        hold position and starts at (sim) / follows (real) the sample ``resume``; ``active_from`` (real
        clock): hold the hold position from then until a command.  Returns what the trip was."""
        g = self.guard
        was = g.trip.detail
        g.reset()
        self.commands.clear()
        hp = g.hold_position
        self.active = None if active_from is None else (active_from, hp, hp)
        self.min_start = resume
        self.verified = False
        self.lock.armed, self.lock.resume_ns, self.lock.detail = True, resume, f"reset after: {was}"
        return was
