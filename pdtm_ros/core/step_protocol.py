"""The PsD step protocol, free of ROS: what the PDTC and the AC decide at each step, as objects that take
samples, verdicts and operator events and return actions instead of publishing.

:class:`PdtcStepper` is the PsD test controller's side: it integrates eq. (2) from the end-of-step sample
(:class:`~pdtm_ros.core.integrators.PsDIntegrator`), issues the command of the next step, abandons a step
the interlock tripped during, holds between steps (operator pause, watchdog, e-stop, a tripped interlock)
and takes up a checkpoint after a crash.  The actuator controller's side (which command is active at a
servo tick, the verdict on the sample that ends a step, trips and the reset) is
:class:`~pdtm_ros.core.ac_sequencer.AcSequencer`; :class:`Interlock` is what the AC tells the PDTC.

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
from typing import Callable, NamedTuple

import numpy as np

PAUSE_REASONS = {"operator": "operator pause", "lifecycle": "deactivated (lifecycle)"}  # the holds' reasons
RECENT = 1024  # DAQ samples the PDTC keeps (the start after a trip before the first step may need a past one)


@dataclass(frozen=True)
class Interlock:
    """The AC's interlock state, what /pdtm/interlock carries (stamps: ns of the DAQ samples, or ticks).

    The one type of it: the AC's :class:`~pdtm_ros.core.ac_sequencer.AcSequencer` makes a new one at each
    change (:func:`dataclasses.replace`), the PDTC's stepper reads it, and its message form (a
    DiagnosticArray) is the codec's (:mod:`pdtm_ros.ros.codecs`).  The verified sample is kept as tuples of
    floats (lists given are taken as such)."""

    armed: bool = True
    trips: int = 0  # trips since the AC started
    checked_ns: int = -1  # the last DAQ sample verified at a step end
    checked_trips: int = 0  # trips counted when it was verified
    resume_ns: int = -1  # after a reset: sim, the sample the next command starts at; real, the newest sample
    command_ns: int = -1  # the stamp the newest command the AC accepted follows
    checked_x: tuple = ()  # the verified sample checked_ns: displacements, m
    checked_f: tuple = ()  # ... and forces, N
    detail: str = ""  # one line: the trip, or what the interlock is doing
    trip: dict = field(default_factory=dict)  # core Trip.report() of the latest trip (read only)

    def __post_init__(self):
        for name in ("checked_x", "checked_f"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))


# -- the PDTC's actions ------------------------------------------------------------------------------
# (the two of every step, Issue and Integrated, are named tuples: as immutable as a frozen dataclass and made
# in a fraction of its time, which the ideal AC's reference run pays at each of its thousands of steps)
class Issue(NamedTuple):
    """Send the command of step ``step``: a ramp from ``d_prev`` to ``d_next`` (m), then hold, following
    the sample stamped ``follows``."""

    step: int
    d_prev: np.ndarray
    d_next: np.ndarray
    follows: int


class Integrated(NamedTuple):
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


@dataclass(frozen=True)
class Answer:
    """The answer to an operator request (the PDTC's pause and resume, the AC's reset): granted or not,
    and what to tell the operator.  Always the last action of the request."""

    ok: bool
    message: str


@dataclass(frozen=True)
class OperatorPause:
    """The operator asked for a pause (the first time since the last resume); the hold itself is a :class:`Hold`."""


@dataclass(frozen=True)
class Resumed:
    """The PDTC goes on after a hold for ``was`` (what the hold was)."""

    was: str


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

    def operator_pause(self, key: str = "operator") -> list:
        """/pdtm/pause (the caller checked the test is not over): hold after the step in progress.  ``key``
        "lifecycle": the same hold for a deactivate (the PDTC node's), named so in the hold's reason."""
        first = key not in self.paused
        out = self.pause(key, PAUSE_REASONS[key]) + ([OperatorPause()] if first else [])
        if self.issued:
            return out + [Answer(True, f"pausing: step {self.step + 1}/{self.steps} is in progress, the PDTC holds "
                                       "after it")]
        return out + [Answer(True, f"paused after step {self.step}/{self.steps}")]

    def operator_resume(self, silent: str | None = None) -> list:
        """/pdtm/resume: go on, unless the interlock is tripped or (``silent``: which) a peer is silent."""
        lock = self.lock
        if self.interlocked and lock is not None and not lock.armed:
            return [Answer(False, f"resume refused: the interlock is tripped ({lock.detail}); pdtm reset first")]
        if silent:
            return [Answer(False, f"resume refused: {silent}")]
        if not self.paused:
            return [Answer(True, f"not paused (step {self.step}/{self.steps})")]
        was, out = self.resume()
        return [Resumed(was), *out, Answer(True, f"resumed after step {self.step}/{self.steps} (was: {was})")]

    def held(self) -> str | None:
        """Why the PDTC holds between steps (None: it goes on)."""
        if not self.paused and not self.interlocked:
            return None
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
