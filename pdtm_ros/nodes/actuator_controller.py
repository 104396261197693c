"""`actuator_controller` node: the AC electronics box, eq. (1) at the servo rate, with its interlocks.

Inputs: the PDTC's step command (``/pdtc/command``, a ramp + hold trajectory) and the DAQ
(``/daq/measurement``).  Output: servo-valve currents (``/ac/valve_current``, JointState effort in A,
stamped with the DAQ sample they answer) and the interlock state (``/pdtm/interlock``, latched).  It
checks condition (5) ``Kh Gf > Gd > 0`` when it is configured and refuses (stays unconfigured) if it fails.

The step protocol (which command is active, the verdict on each step's end sample, trips, watchdogs,
the reset) is :class:`~pdtm_ros.core.ac_sequencer.AcSequencer`'s, read there; the per-tick law with its
limits is :class:`~pdtm_ros.core.interlocks.ServoGuard`'s.  This node moves messages in and out of them
and carries out the actions they return.  The clock mode is a strategy chosen once (:class:`_Lockstep`,
:class:`_Deadlines`) around the servo driver (:mod:`pdtm_ros.core.servo_driver`).  Sim clock: each DAQ
sample is answered in its turn (lockstep).  Real clock: a loop on absolute deadlines at the servo rate,
phase-locked to the DAQ's sampling grid: tick k runs when sample k arrives, at the latest half a period
after it is due (its transport budget; then on the newest sample), and skips the ticks a stall made it
miss (counted late); it measures its loop period and the closure latency (DAQ sample time → current
out).  Watchdogs: heartbeats of the peers (both
clocks); real clock only, a stale DAQ and a late command.  ``/pdtm/reset`` (with the operator token,
:mod:`pdtm_ros.ros.safety`) clears a trip once no cause remains.  Malformed messages are refused at the
boundary (:mod:`pdtm_ros.ros.message_checks`).  With ``--servo compiled`` (sim clock, the node alone in its
process) the compiled AC loop (:mod:`pdtm_ros.ros.compiled.ac_loop`) answers the DAQ samples the sequencer
hands out and gives this node the others (:meth:`ActuatorControllerNode.on_sample`); the events that touch
the sequencer run on its thread (:meth:`ActuatorControllerNode.protocol`).
"""
from __future__ import annotations

import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory

from pdtm_ros.core.ac_sequencer import AcSequencer, Current, InterlockChanged, Rearmed, Tripped, ValvesClosing
from pdtm_ros.core.controller import condition5_violation
from pdtm_ros.core.servo_driver import Durations
from pdtm_ros.core.warm_up import warm_up
from pdtm_ros.interfaces import (S_RESET, STATUS_ABORTED, STATUS_DONE, STATUS_RUNNING, T_COMMAND, T_CURRENT, T_DAQ,
                                 T_ESTOP, T_INTERLOCK, T_STATUS)
from pdtm_ros.params import assembly
from pdtm_ros.params.config import ConfigError
from pdtm_ros.ros.codecs import JointStateWire, command_ends, decode_test_status, encode_interlock
from pdtm_ros.ros.lab_node import LabNode
from pdtm_ros.ros.message_checks import JointStateGate, TrajectoryGate
from pdtm_ros.ros.qos import LATCHED_QOS, STEP_QOS
from pdtm_ros.ros.runner import run_node
from pdtm_ros.ros.safety import HeartbeatMonitor, SafetyReporting, WatchdogTimer

WATCH_PERIOD = 0.05  # s between watchdog checks


class _Lockstep:
    """Sim clock: the sequencer answers each DAQ sample in its turn; no deadlines, no loop figures."""

    def __init__(self, node: "ActuatorControllerNode"):
        self.seq, self.loop = node.seq, node.servo_driver()

    def tick_now(self) -> int:
        return self.seq.next_tick  # (the next sample the AC answers)

    def closed(self, stamp: int) -> None:
        pass

    def figures(self) -> dict:
        return {}


class _Deadlines:
    """Real clock: ticks on the DAQ's sampling grid, on each sample's arrival, at the latest half a period
    after it is due (its transport budget), from the first sample on (DeadlineLoop.follow); the loop period
    and the closure latency measured."""

    def __init__(self, node: "ActuatorControllerNode"):
        self.node, self.seq = node, node.seq
        self.loop = node.servo_driver(node.real_tick, offset=0.5 * node.ticks.h, catch_up=False)
        self.latency, self.periods, self._last_out = Durations(), Durations(), None

    def tick_now(self) -> int:
        return self.loop.k

    def closed(self, stamp: int) -> None:
        """A current went out for the sample ``stamp``: the closure latency and the loop period."""
        now = time.monotonic()
        self.latency.add((self.node.now_ns() - stamp) * 1e-9)
        if self._last_out is not None:
            self.periods.add(now - self._last_out)
        self._last_out = now

    def figures(self) -> dict:
        return {**self.loop.report(), "closure latency p50 s": self.latency.percentile(50),
                "closure latency p99 s": self.latency.percentile(99), "loop period mean s": self.periods.mean(),
                "loop period p50 s": self.periods.percentile(50), "loop period p99 s": self.periods.percentile(99),
                "ticks waiting for a command": self.seq.waiting_ticks,
                "ticks without a new DAQ sample": self.seq.repeated_samples}


class ActuatorControllerNode(SafetyReporting, LabNode):
    section = "actuator_controller"

    def __init__(self):
        super().__init__("actuator_controller")

    def configure(self) -> None:
        """Condition (5) first (a refusal: the AC stays unconfigured), then the controller, its guard and
        sequencer, the endpoints and the watchdogs."""
        p = self.params()
        wrong = condition5_violation(*(np.asarray(p[k], dtype=float) for k in ("kh", "gd", "gf")))
        if wrong:
            raise ConfigError(f"actuator_controller.gd/gf: {wrong}; the AC refuses to start")
        self.controller = assembly.make_controller(self.cfg)
        self.guard = assembly.make_guard(self.cfg, self.controller)
        warm_up(self.n, self.ticks.h, self.guard)  # load the compiled kernels now
        self.schedule = assembly.make_schedule(self.cfg)
        # the step protocol (core); sim: the hold is held for the step's hold ticks, then the lockstep waits
        self.seq = AcSequencer(self.guard, self.schedule, self.sim, self.ticks.h, ticks=self.ticks,
                               command_timeout=p["watchdog.command_timeout"], daq_periods=p["watchdog.daq_periods"])
        rejects = self.init_rejects()
        self.daq_gate = JointStateGate(T_DAQ, self.names, rejects)
        self.cmd_gate = TrajectoryGate(T_COMMAND, self.names, rejects)
        self.pub = self.create_publisher(JointState, T_CURRENT, self.servo_qos)
        self.pub_interlock = self.create_publisher(DiagnosticArray, T_INTERLOCK, LATCHED_QOS)
        # servo messages as CDR bytes (ros/servo_cdr.py)
        self.sub_daq = self.servo_subscription(JointState, T_DAQ, self.on_daq)  # (or the compiled AC loop's)
        self.daq_wire = JointStateWire(self.names, ("position", "effort"))
        self.current_wire = JointStateWire(self.names, ("effort",))
        self.inject_faults_on(T_CURRENT)
        self.sub_cmd = self.create_subscription(JointTrajectory, T_COMMAND, self.on_command, STEP_QOS)
        self.create_subscription(String, T_ESTOP, self.on_estop, STEP_QOS)
        self.create_subscription(DiagnosticArray, T_STATUS, self.on_pdtc_status, LATCHED_QOS)
        # sim clock: a silent PDTC only stalls the lockstep at the next step boundary, where no lab time
        # passes; the AC waits there (no trip, no hold ticks) for it or a restarted one (pdtm rig --resume)
        self.heartbeats = HeartbeatMonitor(self, p["watchdog.peers"], self.cfg.shared["heartbeat_timeout"],
                                           unwatched=("pdtc",) if self.sim else (),
                                           graph=((T_DAQ, T_COMMAND), (T_CURRENT,)))
        self.operator_services({S_RESET: self.on_reset})
        self.watchdog = WatchdogTimer(self, WATCH_PERIOD, self.watch)
        self.daq_gap = 0.0  # the longest time without a DAQ sample so far, s
        self.pdtc_status = ""
        self.mode = (_Lockstep if self.sim else _Deadlines)(self)
        self.loop = self.mode.loop
        self.held: list | None = None  # deactivated: the PDTC's commands that came meanwhile, taken at activate

    def start(self):
        yield from self.wait_for_peers([(self.pub, 1 + self.recorder_reads(T_CURRENT))], [(self.sub_daq, 1), (self.sub_cmd, 1)],
                            self.peer_timeout)
        self.publish_interlock(self.seq.lock)
        if self.compiled is not None:
            self.compiled.start()  # the compiled AC loop answers the DAQ samples from now on

    # -- the lifecycle's hold ----------------------------------------------------------------------
    def hold(self) -> str | None:
        """Deactivate: the servo loop stays closed on the last target (the step in progress runs to its end
        and holds there, as after any step) and no new command is taken until activate."""
        self.held = []
        self.get_logger().info("deactivated: holding the last target, the servo loop closed; commands wait "
                               "for activate")
        return None

    def go_on(self) -> str | None:
        """Activate after a hold: the commands that came meanwhile, in their order, as if they came now."""
        waiting, self.held = self.held or [], None
        for msg in waiting:
            self.on_command(msg)
        return None

    # -- inputs -----------------------------------------------------------------------------------
    def protocol(self, fn, wait: bool = False, interrupt: bool = True):
        """Run ``fn()``, an event that touches the sequencer or the guard: here, or on the compiled AC loop's
        thread, between two of its ticks (:meth:`CompiledAc.call`; ``wait``: for its result, ``interrupt``:
        at once)."""
        if self.compiled is None:
            return fn()
        return self.compiled.call(fn, wait, interrupt)

    def on_command(self, msg: JointTrajectory) -> None:
        if self.held is not None:
            self.held.append(msg)  # (inactive: taken at activate)
            return
        self.protocol(lambda: self.command(msg), interrupt=False)

    def command(self, msg: JointTrajectory) -> None:
        ends = command_ends(msg, self.names)
        if ends is not None and self.seq.resent(*ends):
            return  # the same command again (a restarted PDTC's re-send): already taken
        got = self.cmd_gate.accept(msg)
        if got is not None:
            self.act(self.seq.on_command(*got, tick=self.tick_now()))

    def on_daq(self, data: bytes) -> None:
        got = self.daq_gate.accept(self.daq_wire.decode(data))
        if got is not None:
            self.on_sample(*got)

    def on_sample(self, stamp: int, x, f) -> None:
        """A DAQ sample (stamp ns, x m, f N) accepted; the compiled AC loop hands over those the sequencer sees."""
        if self.seq.latest is None:
            self.heartbeats.arm()  # the test is under way
        now = time.monotonic()
        if self.seq.latest_t is not None and now - self.seq.latest_t > self.daq_gap:
            self.daq_gap = now - self.seq.latest_t
        self.loop.follow(stamp, now)
        self.act(self.seq.on_sample(stamp, x, f, now))

    def on_estop(self, msg: String) -> None:
        detail = f"e-stop: {msg.data or 'no reason given'}"
        self.protocol(lambda: self.act(self.seq.trip("estop", detail, self.tick_now())))

    def on_pdtc_status(self, msg: DiagnosticArray) -> None:
        self.pdtc_status = decode_test_status(msg).status
        if self.pdtc_status in (STATUS_DONE, STATUS_ABORTED):
            self.heartbeats.forget("pdtc")  # the PDTC leaves when its test is over

    def real_tick(self, k: int) -> None:
        self.act(self.seq.tick(k, time.monotonic()))

    def watch(self) -> None:
        """Watchdogs, every WATCH_PERIOD s (the sequencer's rules; a silent peer's at once)."""
        now, silent = time.monotonic(), self.heartbeats.overdue()
        running = self.pdtc_status == STATUS_RUNNING and self.held is None  # (inactive: no command is late)
        self.protocol(lambda: self.act(self.seq.watch(now, silent, running, self.tick_now())),
                      interrupt=silent is not None)

    def on_reset(self) -> tuple[bool, str]:
        """/pdtm/reset: clear the trip if no cause remains; the next command ramps from the hold position."""
        silent = self.heartbeats.silent()
        blockers = [self.heartbeats.describe(silent)] if silent else []

        def reset() -> tuple[bool, str]:
            actions = self.seq.reset(blockers, time.monotonic())
            self.act(actions)
            return actions[-1].ok, actions[-1].message  # (the Answer)

        return self.protocol(reset, wait=True)

    def tick_now(self) -> int:
        """The servo tick a trip from outside takes effect at (the next sample the AC answers)."""
        return self.mode.tick_now()

    # -- the sequencer's actions --------------------------------------------------------------------
    def act(self, actions) -> None:
        """Carry out what the sequencer decided: currents out, the interlock state, reports."""
        for a in actions:
            if isinstance(a, Current):
                self.send(self.pub, self.current_wire.encode(a.stamp, effort=a.u), T_CURRENT)
                self.mode.closed(a.stamp)
            elif isinstance(a, InterlockChanged):
                self.publish_interlock(a.lock)
            elif isinstance(a, Tripped):
                self.publish_interlock(a.lock)
                self.get_logger().error(f"INTERLOCK TRIPPED: {a.trip.detail}; holding (pdtm reset clears it once "
                                        "the cause is gone)")
                self.diagnostics(2, f"TRIPPED: {a.trip.detail}", {**a.trip.report(), **self.figures()})
            elif isinstance(a, Rearmed):
                self.publish_interlock(a.lock)
                self.get_logger().info(f"interlock reset (was: {a.was})")
                self.diagnostics(0, f"interlock reset (was: {a.was})", self.figures())
            elif isinstance(a, ValvesClosing):
                self.get_logger().error(f"{a.detail} while tripped: the valve currents ramp to zero")

    def publish_interlock(self, lock) -> None:
        self.send(self.pub_interlock, encode_interlock(lock, self.now_stamp()), T_INTERLOCK)

    # -- reports ----------------------------------------------------------------------------------
    def trouble(self) -> tuple[int, str] | None:
        return (2, f"tripped: {self.guard.trip.detail}") if self.guard.trip is not None else None

    def figures(self) -> dict:
        rep = super().figures()
        g, seq = self.guard, self.seq
        rep.update({"interlock": "tripped" if g.trip is not None else "armed", "trips": g.trips,
                    "commands ignored": seq.ignored_commands, "duplicate commands": seq.duplicate_commands,
                    "longest DAQ gap s": self.daq_gap,
                    "longest heartbeat gap s": self.heartbeats.longest, **self.watchdog.figures()})
        if g.trip is not None:
            rep.update({"trip cause": g.trip.cause, "trip tick": g.trip.tick, "trip detail": g.trip.detail})
        rep.update(self.rejects.figures())
        rep.update(self.mode.figures())
        return rep


def main(args=None) -> int:
    return run_node(ActuatorControllerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
