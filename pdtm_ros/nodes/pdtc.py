"""`pdtc` node: the PsD test controller computer.

Integrates eq. (2) step by step (explicit Newmark or alpha-OS) from the *measured* restoring force; it
never models F(x).  Per step it publishes the command (``/pdtc/command``: ramp + hold from d_n to d_{n+1},
stamped with the DAQ sample it follows) and, once the sample that ends the step is in, its PsD state
(``/pdtc/state``); the test status is latched on ``/pdtc/status`` (messages: :mod:`pdtm_ros.ros.codecs`).
The rules (a step complete, abandoned at a trip, held by a pause, a watchdog or an e-stop, taken up after
a crash) are :class:`~pdtm_ros.core.step_protocol.PdtcStepper`'s; this node carries out its actions.
Checkpoint and restart: :mod:`pdtm_ros.ros.pdtc_restart`.

The end-of-step sample: from the DAQ stream with the ideal AC; with the realistic AC, sim clock, from the
AC's verdict on ``/pdtm/interlock`` (bit for bit; the stream is not read), real clock, its copy of the
stream, taken in batches (:class:`~pdtm_ros.ros.publishing.PolledReader`: every DAQ_TAKE_PERIOD s and
before each event it acts on), or the verdict's if that came first.
"""
from __future__ import annotations

import time

from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from trajectory_msgs.msg import JointTrajectory

from pdtm_ros.core.step_protocol import (Abandoned, Done, Hold, Integrated, Issue, OperatorPause, PdtcStepper,
                                        Resumed)
from pdtm_ros.interfaces import (S_PAUSE, S_RESUME, STATUS_ABORTED, STATUS_DONE, STATUS_PAUSED, STATUS_RUNNING,
                                 T_COMMAND, T_DAQ, T_ESTOP, T_INTERLOCK, T_PARAMETERS, T_PSD_STATE, T_STATUS,
                                 pdtc_reads_daq)
from pdtm_ros.params import assembly
from pdtm_ros.ros.codecs import (JointStateWire, TestStatus, decode_interlock, encode_command, encode_psd_state,
                                 encode_test_status)
from pdtm_ros.ros.pdtc_restart import Restartable
from pdtm_ros.ros.lab_node import LabNode
from pdtm_ros.ros.message_checks import JointStateGate
from pdtm_ros.ros.publishing import PolledReader
from pdtm_ros.ros.qos import LATCHED_QOS, STEP_QOS
from pdtm_ros.ros.runner import run_node
from pdtm_ros.ros.safety import HeartbeatMonitor, SafetyReporting, WatchdogTimer

LIFECYCLE_HOLD = "lifecycle"  # the stepper's pause key of a deactivated PDTC
DAQ_TAKE_PERIOD = 0.02  # s: real clock with the AC, the PDTC takes the DAQ samples waiting this often at least


class PdtcNode(Restartable, SafetyReporting, LabNode):
    """Messages in and out of the ROS-free :class:`~pdtm_ros.core.step_protocol.PdtcStepper`."""

    section = "pdtc"
    aborted: str | None = None  # why the test ends unfinished, when a subclass knows better (the site's refusal)

    def __init__(self):
        super().__init__("pdtc")

    def configure(self) -> None:
        cfg = self.cfg
        self.schedule = assembly.make_schedule(cfg)
        self.motion = assembly.make_motion(cfg)
        self.interlocked = cfg.shared["ac_mode"] == "realistic"  # the AC verifies each step's end sample
        self.stepper = PdtcStepper(assembly.make_integrator_from(cfg), self.motion.accel, self.n,
                                   self._end_of_step_ns, self.interlocked, self.sim)
        self.steps = self.stepper.steps
        self.gate = JointStateGate(T_DAQ, self.names, self.init_rejects())
        self.pub_cmd = self.create_publisher(JointTrajectory, T_COMMAND, LATCHED_QOS)
        self.pub_state = self.create_publisher(Float64MultiArray, T_PSD_STATE, STEP_QOS)
        self.pub_status = self.create_publisher(DiagnosticArray, T_STATUS, LATCHED_QOS)
        self.pub_params = self.create_publisher(String, T_PARAMETERS, LATCHED_QOS)
        # the DAQ at the servo rate, as CDR bytes; one sample per step is used (see the module doc)
        self.reads_daq = pdtc_reads_daq(cfg)
        self.polled_daq = self.reads_daq and self.interlocked and not self.sim
        self.sub = None
        if self.polled_daq:
            self.sub = PolledReader(self, JointState, T_DAQ, self.servo_qos)
            self.create_timer(DAQ_TAKE_PERIOD, self.take_daq)
        elif self.reads_daq:
            self.sub = self.create_subscription(JointState, T_DAQ, self.on_daq, self.servo_qos, raw=True)
        self.daq_wire = JointStateWire(self.names, ("position", "effort"))
        self.inject_faults_on(T_COMMAND)
        self.operator_services({S_PAUSE: self.on_pause, S_RESUME: self.on_resume})
        self.heartbeats = self.watchdog = None
        if self.interlocked:
            self.create_subscription(DiagnosticArray, T_INTERLOCK, self.on_interlock, LATCHED_QOS)
            self.heartbeats = HeartbeatMonitor(self, ["actuator_controller"], cfg.shared["heartbeat_timeout"])
            self.watchdog = WatchdogTimer(self, 0.1, self.watch)
        else:  # no AC, no interlock: an e-stop pauses the PDTC itself
            self.create_subscription(String, T_ESTOP, self.on_estop, STEP_QOS)
        self.t_wall0 = self.t_wall_end = self._status_sent = None
        self.up = False  # start() is done: every peer matched
        self.init_restart(self.params(), {T_PSD_STATE: (self.pub_state, Float64MultiArray),
                              T_COMMAND: (self.pub_cmd, JointTrajectory)})

    @property
    def step(self) -> int:
        return self.stepper.step

    def start(self):
        self.pub_params.publish(String(data=self.cfg.to_params_yaml()))
        yield from self.wait_for_peers([(self.pub_cmd, 1 + self.recorder_reads(T_COMMAND)),
                             (self.pub_state, self.recorder_reads(T_PSD_STATE))],
                            [(self.sub, 1)] if self.sub is not None else [], self.peer_timeout)
        self.publish_status(STATUS_RUNNING, "waiting for the first DAQ sample" if self.stepper.resumed is None else
                            f"restarted at step {self.step}/{self.steps}: waiting for the AC's interlock state")
        self.up = True

    # -- inputs -----------------------------------------------------------------------------------
    def take_daq(self) -> None:
        """Real clock with the AC: hand the stepper the DAQ samples waiting in the reader, oldest first."""
        if self.polled_daq:
            for data, _info in self.sub.take_all():
                self.on_daq(data)

    def on_daq(self, data: bytes) -> None:
        if self.stop_reason is not None:
            return
        got = self.gate.accept(self.daq_wire.decode(data))
        if got is None:
            return
        if not self.stepper.recent and self.heartbeats is not None:
            self.heartbeats.arm()
        self.act(self.stepper.on_sample(*got))

    def on_interlock(self, msg: DiagnosticArray) -> None:
        self.take_daq()  # (the samples before the verdict first, as they came)
        lock = decode_interlock(msg)
        if lock is not None:
            if self.stepper.lock is None and not self.reads_daq and self.stepper.resumed is None:
                self.heartbeats.arm()  # (armed at the first DAQ sample when the PDTC reads the DAQ)
            self._lock_heard = time.monotonic()
            self.act(self.stepper.on_verdict(lock))

    def on_estop(self, msg: String) -> None:
        why = f"e-stop: {msg.data or 'no reason given'}"
        self.get_logger().error(f"{why}: holding after step {self.step}")
        self.act(self.stepper.pause("estop", why))

    def watch(self) -> None:
        self.take_daq()
        silent = self.heartbeats.overdue()
        if silent and "watchdog" not in self.stepper.paused:
            why = silent[1]
            actions = self.stepper.pause("watchdog", why)
            self.get_logger().error(f"{why}: the PDTC holds (pdtm resume once it is back)")
            self.diagnostics(2, f"paused: {why}", self.figures())
            self.act(actions)

    # -- the stepper's actions ----------------------------------------------------------------------
    def act(self, actions) -> None:
        """Carry out what the stepper decided: publish, checkpoint, log."""
        if self.stop_reason is not None:
            return
        for a in actions:
            if isinstance(a, Integrated):
                self.restart.drop_acknowledged()  # (what went out a step ago is normally acknowledged by now)
                if a.first:
                    self.t_wall0 = time.monotonic()
                self.publish_state(a)
                if a.checkpoint is not None:
                    self.restart.write(a.checkpoint, self.published)
            elif isinstance(a, Done):
                self.t_wall_end = time.monotonic()  # (the test's wall time ends here, not after the shut-down)
                self.publish_status(STATUS_DONE, f"{a.steps} steps completed" + (f"; {a.why}" if a.why else ""))
                self.stop("test done")
                return
            elif isinstance(a, Issue):
                self.send_kept(self.pub_cmd, self.command_msg(a), T_COMMAND)
                self.publish_status(STATUS_RUNNING, f"step {a.step}/{self.steps}")
            elif isinstance(a, Abandoned):
                self.get_logger().warning(f"interlock tripped during {a.what}: abandoned; it runs again from step "
                                          f"{a.step} once the interlock is reset")
            elif isinstance(a, OperatorPause):
                self.get_logger().info(f"operator pause at step {self.step}/{self.steps}")
            elif isinstance(a, Resumed):
                self._status_sent = None
                self.get_logger().info(f"resumed after step {self.step}/{self.steps} (was: {a.was})")
            elif isinstance(a, Hold):
                detail = f"holding after step {a.step}/{self.steps}" + \
                    (f", step {a.step + 1} in progress" if a.in_progress else "") + f": {a.why}"
                if detail != self._status_sent:
                    self._status_sent = detail
                    self.publish_status(STATUS_PAUSED, detail)

    def _end_of_step_ns(self, follows_ns: int) -> int:
        """Stamp (ns) from which a DAQ sample ends the step whose command follows the sample follows_ns."""
        if self.sim:
            return self.ticks.stamp_ns(self.ticks.tick_of_ns(follows_ns) + self.schedule.ticks)
        return follows_ns + int((self.schedule.ticks - 0.5) * self.ticks.h * 1e9)

    # -- operator ---------------------------------------------------------------------------------
    def on_pause(self, key: str = "operator") -> tuple[bool, str]:
        """/pdtm/pause (``key`` "lifecycle": deactivate, the same hold after the step in progress)."""
        if self.stepper.done or self.stop_reason is not None:
            return False, "pause refused: the test is over"
        self.take_daq()
        return self.answer(self.stepper.operator_pause(key))

    def on_resume(self) -> tuple[bool, str]:
        if self.stop_reason is not None:
            return False, "resume refused: the test is over"
        if LIFECYCLE_HOLD in self.stepper.paused:
            return False, "resume refused: the PDTC is inactive (deactivated); activate it (pdtm lifecycle RUN pdtc " \
                          "activate)"
        return self._resume()

    def _resume(self) -> tuple[bool, str]:
        silent = self.heartbeats.overdue() if self.heartbeats is not None else None
        self.take_daq()  # real clock: the next command follows the newest sample
        return self.answer(self.stepper.operator_resume(silent and silent[1]))

    # -- the lifecycle's hold: the operator's pause and resume, from deactivate and activate -------------------
    def hold(self) -> str | None:
        """Deactivate: hold after the step in progress (the operator's pause); why not, if refused."""
        ok, message = self.on_pause(LIFECYCLE_HOLD)
        return None if ok else message

    def go_on(self) -> str | None:
        """Activate after a hold: resume (refused while the interlock is tripped or a peer is silent)."""
        ok, message = self._resume()  # (refused: every hold stays, the lifecycle's too: inactive)
        return None if ok else message

    def answer(self, actions) -> tuple[bool, str]:
        self.act(actions)
        return actions[-1].ok, actions[-1].message  # (the Answer)

    # -- outputs ----------------------------------------------------------------------------------
    def command_msg(self, issue: Issue) -> JointTrajectory:
        h = self.ticks.h
        return encode_command(issue, self.names, self.schedule.ramp_ticks * h, self.schedule.ticks * h)

    def publish_state(self, a: Integrated) -> None:
        msg = encode_psd_state(a, self.n, self.stepper.integrator.dt, self.stepper.ag[a.step])
        self.send_kept(self.pub_state, msg, T_PSD_STATE)

    def publish_status(self, status: str, message: str) -> None:
        self.pub_status.publish(encode_test_status(TestStatus(status, self.step, self.steps, message),
                                                   self.get_clock().now().to_msg()))
        if status != STATUS_PAUSED:
            self._status_sent = None

    def shutdown(self) -> None:
        if not self.stepper.done:
            self.failed = True  # exit non-zero: the test did not finish
            self.publish_status(STATUS_ABORTED, self.aborted or
                                f"stopped at step {self.step}/{self.steps}: {self.stop_reason}")
        if self.polled_daq:
            self.polled_daq = False
            self.sub.destroy()
        super().shutdown()  # lets the readers (the niced recorder) take the last state and status first

    def trouble(self) -> tuple[int, str] | None:
        why = self.stepper.held()
        if why is None:
            return None
        return (1 if set(self.stepper.paused) <= {"operator", LIFECYCLE_HOLD} and self.stepper.paused else 2), \
            f"paused: {why}"

    def figures(self) -> dict:
        rep = super().figures()
        rep.update({"steps completed": self.step, "steps": self.steps, "paused": self.stepper.held() or "",
                    "end samples from the AC's verdict": self.stepper.samples_from_ac})
        if self.heartbeats is not None:
            rep.update({"longest heartbeat gap s": self.heartbeats.longest, **self.watchdog.figures()})
        rep.update(self.rejects.figures())
        if self.t_wall0 is not None:
            rep["wall time s"] = (self.t_wall_end or time.monotonic()) - self.t_wall0
        return rep


def main(args=None) -> int:
    return run_node(PdtcNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
