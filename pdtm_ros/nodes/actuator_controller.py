"""`actuator_controller` node: the AC electronics box, eq. (1) at the servo rate, with its interlocks.

Inputs: the PDTC's step command (``/pdtc/command``, a ramp + hold trajectory)
and the DAQ (``/daq/measurement``).  Output: servo-valve currents
(``/ac/valve_current``, JointState effort in A, stamped with the DAQ sample
they answer).  It checks condition (5) ``Kh Gf > Gd > 0`` at start and refuses
to run if it fails.

Sim clock: each DAQ sample is answered exactly once, in order; at a step
boundary the sample waits until the next command is there (lockstep).  Real
clock: a loop on absolute deadlines at the servo rate, phase-locked to the
DAQ's sampling grid: tick k runs when sample k arrives, at the latest half a
period after it is due (its transport budget; then on the newest sample), holds
the last target when a command is late (counted), skips the ticks a stall made
it miss (counted late), and measures its loop period and the closure latency
(DAQ sample time → current out).

Interlocks (:mod:`pdtm_ros.core.interlocks`, README "Safety"): every sample answered is checked
against the per-actuator limits, the sample ending each step is verified before the PDTC may
integrate it (``/pdtm/interlock`` says so), and a limit, an e-stop (``/pdtm/estop``) or a watchdog
trips the AC into its safe hold and pauses the PDTC.  Watchdogs: heartbeats of the peers (both
clocks); real clock only, a stale DAQ and a late command.  Sim clock: the hold runs for its ramp and
the step's hold ticks, then the lockstep waits.  ``/pdtm/reset`` (with the operator token, ros/safety.py) clears a trip
once no cause remains.  Malformed messages are refused at the boundary (:mod:`.boundary`).
"""
from __future__ import annotations

import time
from collections import deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory

from pdtm_ros.params import assembly
from pdtm_ros.params.config import ConfigError
from pdtm_ros.core.controller import condition5_violation
from pdtm_ros.core.step_protocol import AcSequencer
from pdtm_ros.core.warm_up import warm_up
from pdtm_ros.ros.message_checks import JointStateGate, TrajectoryGate, stamp_ns
from pdtm_ros.interfaces import (STATUS_ABORTED, STATUS_DONE, STATUS_RUNNING, T_COMMAND, T_CURRENT, T_DAQ, T_ESTOP,
                                 T_INTERLOCK, T_STATUS)
from pdtm_ros.ros.lab_node import LabNode
from pdtm_ros.ros.qos import LATCHED_QOS, STEP_QOS
from pdtm_ros.ros.runner import run_node
from pdtm_ros.ros.servo_time import Durations, RealTimeLoop
from pdtm_ros.ros.servo_cdr import JointStateWire
from pdtm_ros.interfaces import S_RESET
from pdtm_ros.ros.safety import HeartbeatMonitor, InterlockState, SafetyReporting, WatchdogTimer

WATCH_PERIOD = 0.05  # s between watchdog checks
ACCEPTED_KEPT = 1024  # accepted commands remembered, to know a re-sent one (pdtc.KEPT of them are re-sent at most)


class ActuatorControllerNode(SafetyReporting, LabNode):
    section = "actuator_controller"

    def __init__(self):
        super().__init__("actuator_controller")
        p = self.params()
        wrong = condition5_violation(*(np.asarray(p[k], dtype=float) for k in ("kh", "gd", "gf")))
        if wrong:
            raise ConfigError(f"actuator_controller.gd/gf: {wrong}; the AC refuses to start")
        self.controller = assembly.make_controller(self.cfg)
        self.guard = assembly.make_guard(self.cfg, self.controller)
        warm_up(self.n, self.ticks.h, self.guard)  # load the compiled kernels now
        self.schedule = assembly.make_schedule(self.cfg)
        # the step protocol (core): the active command, the verdicts, trips and the reset; sim: the hold is
        # held for the step's hold ticks, then the lockstep waits
        self.seq = AcSequencer(self.guard, self.schedule, self.sim, self.ticks.h, lock=InterlockState())
        self.lock = self.seq.lock
        self.daq_periods = p["watchdog.daq_periods"]
        self.daq_timeout = self.daq_periods * self.ticks.h
        self.command_timeout = p["watchdog.command_timeout"]
        rejects = self.init_rejects()
        self.daq_gate = JointStateGate(T_DAQ, self.names, rejects)
        self.cmd_gate = TrajectoryGate(T_COMMAND, self.names, rejects)
        self.pub = self.create_publisher(JointState, T_CURRENT, self.servo_qos)
        self.pub_interlock = self.create_publisher(DiagnosticArray, T_INTERLOCK, LATCHED_QOS)
        # servo messages as CDR bytes (ros/servo_cdr.py)
        self.sub_daq = self.create_subscription(JointState, T_DAQ, self.on_daq, self.servo_qos, raw=True)
        self.daq_wire = JointStateWire(self.names, ("position", "effort"))
        self.current_wire = JointStateWire(self.names, ("effort",))
        self.inject_faults_on(T_CURRENT)
        self.sub_cmd = self.create_subscription(JointTrajectory, T_COMMAND, self.on_command, STEP_QOS)
        self.create_subscription(String, T_ESTOP, self.on_estop, STEP_QOS)
        self.create_subscription(DiagnosticArray, T_STATUS, self.on_pdtc_status, LATCHED_QOS)
        # sim clock: a silent PDTC only stalls the lockstep at the next step boundary, where no lab time
        # passes; the AC waits there (no trip, no hold ticks) for it or a restarted one (pdtm rig --resume)
        self.heartbeats = HeartbeatMonitor(self, p["watchdog.peers"], self.cfg.shared["heartbeat_timeout"],
                                           unwatched=("pdtc",) if self.sim else ())
        self.operator_services({S_RESET: self.on_reset})
        self.watchdog = WatchdogTimer(self, WATCH_PERIOD, self.watch)
        self.samples: deque = deque()  # sim: DAQ samples waiting for their command
        self.next_tick = 0  # sim: the next DAQ tick to answer
        self.latest = None  # newest DAQ sample (stamp ns, x, f)
        self.latest_stamp = None  # its stamp, ns
        self.latest_t = None  # its arrival, monotonic s
        self.daq_gap = 0.0  # the longest time without a DAQ sample so far, s
        self.pdtc_status = ""
        self.ignored_commands = 0
        self.duplicate_commands = 0
        self._accepted: dict = {}  # stamp ns -> (d_prev, d_next) of the newest accepted commands
        self.waiting_ticks = 0
        self.latency = Durations()
        self.periods = Durations()
        self._last_out = None
        self._last_answered = None  # real clock: the stamp of the DAQ sample the last tick answered
        self.repeated_samples = 0  # real clock: ticks that found no new DAQ sample
        if not self.sim:
            # ticks on the DAQ's sampling grid: on each sample's arrival, at the latest half a period after
            # it is due (its transport budget); from the first sample on (RealTimeLoop.follow)
            self.loop = RealTimeLoop(self, self.ticks.h, self.real_tick, offset=0.5 * self.ticks.h, catch_up=False)

    def start(self) -> None:
        self.wait_for_peers([(self.pub, 1 + self.recorder_reads(T_CURRENT))], [(self.sub_daq, 1), (self.sub_cmd, 1)],
                            self.peer_timeout)
        self.publish_interlock()

    # -- inputs -----------------------------------------------------------------------------------
    def on_command(self, msg: JointTrajectory) -> None:
        if self.is_resent(msg):
            self.duplicate_commands += 1  # the same command again (a restarted PDTC's re-send): already taken
            return
        got = self.cmd_gate.accept(msg)
        if got is None:
            return
        ns, d_prev, d_next = got
        if self.sim:
            start = self.ticks.tick_of(msg.header.stamp)
            stale = start < self.next_tick and f"stale command: it starts at tick {start}, the AC is at tick " \
                                               f"{self.next_tick}"
        else:
            start = ns * 1e-9
            age = (self.latest[0] - ns) * 1e-9 if self.latest is not None else 0.0
            stale = age > self.command_timeout and f"stale command: {age:.3f} s old on arrival (limit " \
                                                   f"watchdog.command_timeout = {self.command_timeout:g} s)"
        verdict = self.seq.accept(ns, start, d_prev, d_next, bool(stale))
        if verdict == "ignored":
            self.ignored_commands += 1  # a step abandoned at a trip, or sent before the last reset
            return
        if verdict == "stale":
            self.trip("watchdog", stale)
            return
        self._accepted[ns] = (d_prev, d_next)
        while len(self._accepted) > ACCEPTED_KEPT:
            self._accepted.pop(next(iter(self._accepted)))
        if self.sim:
            self.drain()  # first the lockstep's next current, then the news (a DiagnosticArray is slow to build)
        self.publish_interlock()  # a restarted PDTC learns from it that this command arrived

    def is_resent(self, msg: JointTrajectory) -> bool:
        """A command with the stamp and the positions of one accepted before (checked before the gate,
        which would refuse its old stamp)."""
        seen = self._accepted.get(stamp_ns(msg.header.stamp))
        return seen is not None and len(msg.points) >= 2 and list(msg.joint_names) == self.names and \
            np.array_equal(msg.points[0].positions, seen[0]) and np.array_equal(msg.points[-1].positions, seen[1])

    def on_daq(self, data: bytes) -> None:
        got = self.daq_gate.accept(self.daq_wire.decode(data))
        if got is None:
            return
        if self.latest is None:
            self.heartbeats.arm()  # the test is under way
        stamp, now = got[0], time.monotonic()
        if self.latest_t is not None and now - self.latest_t > self.daq_gap:
            self.daq_gap = now - self.latest_t
        self.latest, self.latest_stamp, self.latest_t = got, stamp, now
        if self.loop is not None:
            self.loop.follow(stamp, now)
        if self.sim:
            self.samples.append((self.ticks.tick_of_ns(stamp), got, stamp))
            self.drain()

    def on_estop(self, msg: String) -> None:
        self.trip("estop", f"e-stop: {msg.data or 'no reason given'}")

    def on_pdtc_status(self, msg: DiagnosticArray) -> None:
        self.pdtc_status = msg.status[0].message
        if self.pdtc_status in (STATUS_DONE, STATUS_ABORTED):
            self.heartbeats.forget("pdtc")  # the PDTC leaves when its test is over

    # -- the servo law ----------------------------------------------------------------------------
    def drain(self) -> None:
        """Sim: answer queued DAQ samples in order while their step's command is known (or the hold
        runs); at a step boundary the sample that ends the step is verified, then the AC waits for the command."""
        while self.samples:
            k, (ns, x, f), stamp = self.samples[0]
            u, verdict = self.seq.answer(ns, k, x, f)
            self.check_trip()
            if u is None:
                if verdict:
                    self.publish_interlock()
                return
            self.samples.popleft()
            self.send(self.pub, self.current_wire.encode(stamp, effort=u), T_CURRENT)
            self.next_tick = k + 1

    def verify_boundary(self, ns: int, k: int, x, f) -> None:
        """Real clock, once per step boundary: the verdict on the sample that ends the active step."""
        if self.seq.verify_boundary(ns, k, x, f):
            self.publish_interlock()
        self.check_trip()

    def real_tick(self, k: int) -> None:
        latest = self.latest
        if latest is None:
            return
        ns, x, f = latest
        g = self.guard
        if g.trip is None:
            d = self.seq.target(ns * 1e-9)
            if d is None:
                if self.seq.active is None:  # before the first command: verify the first sample, no output yet
                    self.verify_boundary(ns, k, x, f)
                    return
                d = self.seq.active[2]  # hold the last target until the next command arrives
                self.waiting_ticks += 1
                self.verify_boundary(ns, k, x, f)
        else:
            d = None
            if not g.feedback and time.monotonic() - self.latest_t <= self.daq_timeout:
                g.regain_feedback(x, f)
        u = g.current(x, f, d, k)
        self.check_trip()
        stamp = self.latest_stamp
        if stamp == self._last_answered:
            self.repeated_samples += 1  # no new DAQ sample since the last tick: the newest one again
        self._last_answered = stamp
        self.send(self.pub, self.current_wire.encode(stamp, effort=u), T_CURRENT)
        now = time.monotonic()
        self.latency.add((self.now_ns() - stamp) * 1e-9)
        if self._last_out is not None:
            self.periods.add(now - self._last_out)
        self._last_out = now

    # -- trips, watchdogs, reset ------------------------------------------------------------------
    def trip(self, cause: str, detail: str) -> None:
        """Trip from outside the servo law (e-stop, watchdog); the first cause is kept."""
        self.seq.trip(cause, detail, self.tick_now())
        self.check_trip()
        if self.sim:
            self.drain()

    def tick_now(self) -> int:
        """The servo tick a trip from outside takes effect at (the next sample the AC answers)."""
        if self.sim:
            return self.next_tick
        return self.loop.k if self.loop is not None else 0

    def check_trip(self) -> None:
        """Report a new trip: /pdtm/interlock (latched), /diagnostics (ERROR), the log."""
        trip = self.seq.new_trip()
        if trip is None:
            return
        self.publish_interlock()
        self.get_logger().error(f"INTERLOCK TRIPPED: {trip.detail}; holding (pdtm reset clears it once the cause "
                                "is gone)")
        self.diagnostics(2, f"TRIPPED: {trip.detail}", {**trip.report(), **self.figures()})

    def publish_interlock(self) -> None:
        self.send(self.pub_interlock, self.lock.to_msg(self.now_stamp()), T_INTERLOCK)

    def watch(self) -> None:
        """Watchdogs (every WATCH_PERIOD s): silent peers; real clock, a stale DAQ and a late command.
        Several overdue at one check (the AC itself was held up meanwhile): they trip in the order their
        limits ran out, so the trip names the first cause (a dead building: its DAQ, 1 s, before its
        heartbeat, 2 s)."""
        overdue = []  # (s past its limit, what to do)
        silent = self.heartbeats.silent()
        if silent:
            past = max(age for _p, age in silent) - self.heartbeats.timeout
            overdue.append((past, lambda: self.trip("watchdog", self.heartbeats.describe(silent))))
        real = not self.sim and self.latest_t is not None  # (real clock, with a DAQ sample heard)
        if real and self.guard.feedback:
            age = time.monotonic() - self.latest_t
            if age > self.daq_timeout:
                overdue.append((age - self.daq_timeout, lambda: self.lose_feedback(age)))
        for _past, act in sorted(overdue, key=lambda o: -o[0]):
            act()
        if not real:
            return
        seq = self.seq
        if self.guard.trip is None and seq.active is not None and not seq.commands \
                and self.pdtc_status == STATUS_RUNNING:
            late = self.latest[0] * 1e-9 - (seq.active[0] + self.schedule.ticks * self.ticks.h)
            if late > self.command_timeout:
                self.trip("watchdog", f"command late: no command for the next step {late:.3f} s after the last "
                                      f"step ended (limit watchdog.command_timeout = {self.command_timeout:g} s)")

    def lose_feedback(self, age: float) -> None:
        """The DAQ is stale (real clock): trip, and ramp the valve currents to zero (core ServoGuard)."""
        detail = (f"DAQ stale: no sample for {age:.3f} s (limit watchdog.daq_periods = {self.daq_periods} servo "
                  f"periods, {self.daq_timeout:.3f} s)")
        if not self.guard.lose_feedback(detail, self.tick_now()):  # tripped already: the first cause stays
            self.get_logger().error(f"{detail} while tripped: the valve currents ramp to zero")
        self.check_trip()

    def reset_blockers(self) -> list[str]:
        out = []
        silent = self.heartbeats.silent()
        if silent:
            out.append(self.heartbeats.describe(silent))
        if self.latest is None:
            return out + ["no DAQ sample yet"]
        if not self.sim and time.monotonic() - self.latest_t > self.daq_timeout:
            out.append(f"DAQ stale: no sample for {time.monotonic() - self.latest_t:.3f} s")
        _ns, x, f = self.latest
        return out + self.guard.reset_blockers(x, f)

    def on_reset(self) -> tuple[bool, str]:
        """/pdtm/reset: clear the trip if no cause remains; the next command ramps from the hold position."""
        g = self.guard
        if g.trip is None:
            return True, "the interlock is armed: nothing to reset"
        blockers = self.reset_blockers()
        if blockers:
            return False, f"reset refused: {'; '.join(blockers)}"
        if self.sim:
            was = self.seq.reset(stamp_ns(self.ticks.stamp(self.next_tick)))
        else:  # hold the hold position until a command
            resume_ns = self.latest[0]
            was = self.seq.reset(resume_ns, resume_ns * 1e-9 - self.schedule.ticks * self.ticks.h)
        self.publish_interlock()
        self.get_logger().info(f"interlock reset (was: {was})")
        self.diagnostics(0, f"interlock reset (was: {was})", self.figures())
        if self.sim:
            self.drain()
        return True, f"interlock reset (was: {was}); the PDTC resumes from its last completed step unless paused"

    # -- reports ----------------------------------------------------------------------------------
    def trouble(self) -> tuple[int, str] | None:
        return (2, f"tripped: {self.guard.trip.detail}") if self.guard.trip is not None else None

    def figures(self) -> dict:
        rep = super().figures()
        g = self.guard
        rep.update({"interlock": "tripped" if g.trip is not None else "armed", "trips": g.trips,
                    "commands ignored": self.ignored_commands, "duplicate commands": self.duplicate_commands,
                    "longest DAQ gap s": self.daq_gap,
                    "longest heartbeat gap s": self.heartbeats.longest, **self.watchdog.figures()})
        if g.trip is not None:
            rep.update({"trip cause": g.trip.cause, "trip tick": g.trip.tick, "trip detail": g.trip.detail})
        rep.update(self.rejects.figures())
        if self.loop is not None:
            rep.update(self.loop.report())
            rep.update({"closure latency p50 s": self.latency.percentile(50),
                        "closure latency p99 s": self.latency.percentile(99),
                        "loop period mean s": self.periods.mean(),
                        "loop period p50 s": self.periods.percentile(50),
                        "loop period p99 s": self.periods.percentile(99),
                        "ticks waiting for a command": self.waiting_ticks,
                        "ticks without a new DAQ sample": self.repeated_samples})
        return rep


def main(args=None) -> int:
    return run_node(ActuatorControllerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
