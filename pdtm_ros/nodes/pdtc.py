"""`pdtc` node: the PsD test controller computer.

Integrates eq. (2) step by step with the core integrator (explicit Newmark or
alpha-OS) from the *measured* restoring force; it never models F(x).  Per
step it publishes the command (``/pdtc/command``: a ramp + hold trajectory
from d_n to d_{n+1}, stamped with the DAQ sample it follows) and, once the
DAQ sample at the end of the hold is in, its PsD state (``/pdtc/state``).
The test status (running / paused / done / aborted) is latched on ``/pdtc/status``
and the test parameters on ``/pdtm/test_parameters``.

/pdtc/state layout (std_msgs/Float64MultiArray, n floors):
``[step, t (s), ag (m/s^2), t_daq (stamp of the DAQ sample read, s), d (n, m),
v (n, m/s), a (n, m/s^2), f_meas (n, N), d_cmd (n, m), x_meas (n, m)]``.

Safety (README "Safety"): with the realistic AC, a step is complete only when the AC's interlock
(``/pdtm/interlock``) has verified the DAQ sample that ends it, in the same trip epoch as the step's
command: a step in progress at a trip is abandoned, never integrated from a measurement taken after
the trip, and issued again from the last completed step once the interlock is reset.  The PDTC holds
only *between* steps: an operator pause (``/pdtm/pause``, with the operator token) lets the step in progress
finish and withholds the next command until ``/pdtm/resume``; a silent AC (heartbeat) pauses it too.
In sim clock mode no lab time passes while it holds, so a paused test ends exactly as an uninterrupted
one.  Malformed DAQ samples are refused at the boundary (:mod:`.boundary`).

Checkpoint and restart (``pdtc.checkpoint``, ``pdtc.resume``; :mod:`pdtm_ros.io.checkpoint`): after each
completed step (its state published, the next command predicted) the PDTC rewrites its checkpoint.  A
PDTC started with ``resume`` takes it up, waits until it holds the AC's present interlock message (the
latched backlog delivered: 0.5 s without a new one) and learns from it whether its predecessor's last
command reached the AC (``command_ns``): if so the step is in progress and its end sample is the one
the AC verified (``checked_x``/``checked_f``: the DAQ is not latched, that sample went by while no PDTC
listened) or, not yet verified, the DAQ's; if not, it issues that command.  So no step is lost or done
twice, and in sim clock the test ends exactly as an uninterrupted one (the AC does not trip on a silent
PDTC there: the lockstep waits at the step boundary with no lab time passing).  Real clock: the AC's
command watchdog has tripped it into its hold by then; the PDTC holds until ``pdtm reset``.  Needs the
realistic AC (the ideal-AC rig has no AC to keep the missed sample).

Where the end-of-step sample comes from: the DAQ stream (``/daq/measurement``, one sample per servo
tick, of which the PDTC uses one per step) with the ideal AC and with the real clock.  In a sim-clock
rig with the realistic AC the PDTC does not read that stream: the AC verifies the very sample that
ends the step before the PDTC may integrate it, and its verdict on ``/pdtm/interlock`` carries that
sample bit for bit (``checked_x``/``checked_f``: floats as shortest round-trip text), so the PDTC takes
it from there, as a PsD computer takes its feedback from the controller in OpenFresco-style labs.
That spares the rig one delivery and one callback per servo tick (159 of 160 were thrown away).
In a real-clock rig with the realistic AC the PDTC reads the stream, for the newest sample a command
after a hold follows, but takes it in batches (:class:`~pdtm_ros.ros.publishing.PolledReader`: every
DAQ_TAKE_PERIOD s and before each event it acts on); the end-of-step sample is its own copy or, if the
verdict came first, the AC's, the same sample: far less CPU than a callback per sample (bench/bench_rig.py
measures both).
"""
from __future__ import annotations

import time

import numpy as np
import rclpy.duration
from builtin_interfaces.msg import Duration
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from pdtm_ros.params import assembly

from pdtm_ros.io import checkpoint
from pdtm_ros.params.config import ConfigError
from pdtm_ros.core.step_protocol import Abandoned, Done, Hold, Integrated, Issue, PdtcStepper
from pdtm_ros.ros.message_checks import JointStateGate, stamp_ns
from pdtm_ros.interfaces import (STATE_FIELDS, STATUS_ABORTED, STATUS_DONE, STATUS_PAUSED, STATUS_RUNNING, T_COMMAND,
                                 T_DAQ, T_ESTOP, T_INTERLOCK, T_PARAMETERS, T_PSD_STATE, T_STATUS, pdtc_reads_daq,
                                 state_layout, state_size)
from pdtm_ros.ros.lab_node import LabNode
from pdtm_ros.ros.publishing import PolledReader
from pdtm_ros.ros.qos import LATCHED_QOS, STEP_QOS
from pdtm_ros.ros.runner import run_node
from pdtm_ros.ros.servo_time import stamp_seconds
from pdtm_ros.ros.servo_cdr import JointStateWire
from pdtm_ros.interfaces import S_PAUSE, S_RESUME
from pdtm_ros.ros.safety import HeartbeatMonitor, InterlockState, SafetyReporting, WatchdogTimer

DAQ_TAKE_PERIOD = 0.02  # s: real clock with the AC, the PDTC takes the DAQ samples waiting this often at least
BACKLOG_QUIET = 0.5  # s without an interlock message: a resumed PDTC holds the AC's present one
KEPT = 128  # unacknowledged step messages kept for a restart at most (64 steps, ~6 s of a recorder's lag)
NO_WAIT = rclpy.duration.Duration(seconds=0)


def _duration(seconds: float) -> Duration:
    ns = int(round(seconds * 1e9))
    return Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


class PdtcNode(SafetyReporting, LabNode):
    """Messages in and out of the ROS-free :class:`~pdtm_ros.core.step_protocol.PdtcStepper`."""

    section = "pdtc"
    aborted: str | None = None  # why the test ends unfinished, when a subclass knows better (the site's refusal)

    def __init__(self):
        super().__init__("pdtc")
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
        # the DAQ at the servo rate, as CDR bytes (ros/servo_cdr.py); one sample per step is used. Sim clock with
        # the AC: not read; real clock with the AC: taken in batches (take_daq); see the module doc
        self.reads_daq = pdtc_reads_daq(cfg)
        self.polled_daq = self.reads_daq and self.interlocked and not self.sim
        if self.polled_daq:
            self.sub = PolledReader(self, JointState, T_DAQ, self.servo_qos)
            self.create_timer(DAQ_TAKE_PERIOD, self.take_daq)
        elif self.reads_daq:
            self.sub = self.create_subscription(JointState, T_DAQ, self.on_daq, self.servo_qos, raw=True)
        else:
            self.sub = None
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
        self.layout = state_layout(self.n)
        self.t_wall0 = None
        self.t_wall_end = None
        self._status_sent = None
        p = self.params()
        self.fingerprint = checkpoint.fingerprint_of(cfg.shared, p)
        self.checkpoint_path = p["checkpoint"] or None
        self.unacked: list[tuple[str, bytes]] = []  # step messages some reader has not acknowledged yet
        self._lock_heard = 0.0  # monotonic s of the last interlock message
        self.up = False  # start() is done: every peer matched
        if p["resume"]:
            self._take_up_checkpoint()

    @property
    def step(self) -> int:
        return self.stepper.step

    # -- checkpoint and restart -------------------------------------------------------------------
    def write_checkpoint(self, ck: dict) -> None:
        """After a completed step: what a restarted PDTC needs (see the module doc)."""
        if self.checkpoint_path is None:
            return
        checkpoint.write(self.checkpoint_path, self.fingerprint, **ck, published=self.published,
                         unacked=[(t, d.hex()) for t, d in self.unacked])

    def _take_up_checkpoint(self) -> None:
        if self.checkpoint_path is None:
            raise ConfigError("pdtc.resume: needs pdtc.checkpoint, the file to resume from")
        if not self.interlocked:
            raise ConfigError("pdtc.resume: needs the realistic AC (ac_mode realistic): without an AC nothing "
                              "keeps the end-of-step DAQ sample the restarted PDTC missed; rerun the ideal-AC test")
        try:
            ck = checkpoint.read(self.checkpoint_path, self.fingerprint)
        except checkpoint.CheckpointError as exc:
            raise ConfigError(f"pdtc.resume: {exc}") from None
        if ck["steps"] != self.steps or not 0 <= ck["step"] < self.steps:
            raise ConfigError(f"pdtc.resume: {self.checkpoint_path} is at step {ck['step']}/{ck['steps']}, this "
                              f"test has {self.steps} steps: nothing to resume")
        self.stepper.restore(ck)
        self.published = {k: int(v) for k, v in ck["published"].items()}
        self.create_timer(0.1, self._resume_when_known)

    def _resume_when_known(self) -> None:
        """Resumed: once the AC's present interlock message is in, go on from the checkpoint."""
        st = self.stepper
        ck, lock = st.resumed, st.lock
        if ck is None or not self.up or lock is None or time.monotonic() - self._lock_heard < BACKLOG_QUIET:
            return  # (not before start(): a re-sent message must find every reader matched)
        self.take_daq()
        if not self.sim and not st.recent:
            return  # real clock: the next command follows the newest DAQ sample
        self.resend_unacknowledged((t, bytes.fromhex(d)) for t, d in ck["unacked"])
        in_progress, again = st.take_up(lock)
        if in_progress:  # the predecessor's command reached the AC: the step is in progress
            self.published[T_COMMAND] = self.published.get(T_COMMAND, 0) + 1
            if again is not None:  # as it was sent (the recorder may not have had it)
                self.pub_cmd.publish(self.command_msg(again))
            how = f"step {self.step + 1} was in progress"
        else:
            how = f"step {self.step + 1} was not commanded yet"
        self.t_wall0 = time.monotonic()
        self.heartbeats.arm()
        self.get_logger().info(f"resumed from {self.checkpoint_path} after step {self.step}/{self.steps} ({how})")
        self.publish_status(STATUS_RUNNING, f"resumed after step {self.step}/{self.steps}: {how}")
        self.act(st.advance())

    def start(self) -> None:
        self.pub_params.publish(String(data=self.cfg.to_params_yaml()))
        self.wait_for_peers([(self.pub_cmd, 1 + self.recorder_reads(T_COMMAND)),
                             (self.pub_state, self.recorder_reads(T_PSD_STATE))],
                            [(self.sub, 1)] if self.sub is not None else [], self.peer_timeout)
        if self.stepper.resumed is not None:
            self.publish_status(STATUS_RUNNING, f"restarted at step {self.step}/{self.steps}: waiting for the AC's "
                                                "interlock state")
        else:
            self.publish_status(STATUS_RUNNING, "waiting for the first DAQ sample")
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
        lock = InterlockState.from_msg(msg)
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
        silent = self.heartbeats.silent()
        if silent and "watchdog" not in self.stepper.paused:
            why = self.heartbeats.describe(silent)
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
                self.drop_acknowledged()  # (what went out a step ago is normally acknowledged by now)
                if a.first:
                    self.t_wall0 = time.monotonic()
                self.publish_state(a)
                if a.checkpoint is not None:
                    self.write_checkpoint(a.checkpoint)
            elif isinstance(a, Done):
                self.t_wall_end = time.monotonic()  # (the test's wall time ends here, not after the shut-down)
                self.publish_status(STATUS_DONE, f"{a.steps} steps completed" + (f"; {a.why}" if a.why else ""))
                self.stop("test done")
                return
            elif isinstance(a, Issue):
                follows = self.ticks.time_of_ns(a.follows)
                self.send_kept(self.pub_cmd, self.command_msg(a, follows), T_COMMAND)
                self.publish_status(STATUS_RUNNING, f"step {a.step}/{self.steps}")
            elif isinstance(a, Abandoned):
                self.get_logger().warning(f"interlock tripped during {a.what}: abandoned; it runs again from step "
                                          f"{a.step} once the interlock is reset")
            elif isinstance(a, Hold):
                detail = f"holding after step {a.step}/{self.steps}" + \
                    (f", step {a.step + 1} in progress" if a.in_progress else "") + f": {a.why}"
                if detail != self._status_sent:
                    self._status_sent = detail
                    self.publish_status(STATUS_PAUSED, detail)

    def _end_of_step_ns(self, follows_ns: int) -> int:
        """Stamp (ns) from which a DAQ sample ends the step whose command follows the sample follows_ns."""
        if self.sim:
            return stamp_ns(self.ticks.stamp(self.ticks.tick_of_ns(follows_ns) + self.schedule.ticks))
        return follows_ns + int((self.schedule.ticks - 0.5) * self.ticks.h * 1e9)

    # -- operator ---------------------------------------------------------------------------------
    def on_pause(self) -> tuple[bool, str]:
        if self.stepper.done or self.stop_reason is not None:
            return False, "pause refused: the test is over"
        self.take_daq()
        first = "operator" not in self.stepper.paused
        self.act(self.stepper.pause("operator", "operator pause"))
        if first:
            self.get_logger().info(f"operator pause at step {self.step}/{self.steps}")
        if self.stepper.issued:
            return True, f"pausing: step {self.step + 1}/{self.steps} is in progress, the PDTC holds after it"
        return True, f"paused after step {self.step}/{self.steps}"

    def on_resume(self) -> tuple[bool, str]:
        if self.stop_reason is not None:
            return False, "resume refused: the test is over"
        lock = self.stepper.lock
        if self.interlocked:
            if lock is not None and not lock.armed:
                return False, f"resume refused: the interlock is tripped ({lock.detail}); pdtm reset first"
            silent = self.heartbeats.silent()
            if silent:
                return False, f"resume refused: {self.heartbeats.describe(silent)}"
        if not self.stepper.paused:
            return True, f"not paused (step {self.step}/{self.steps})"
        self.take_daq()  # real clock: the next command follows the newest sample
        self._status_sent = None
        was, actions = self.stepper.resume()
        self.get_logger().info(f"resumed after step {self.step}/{self.steps} (was: {was})")
        self.act(actions)
        return True, f"resumed after step {self.step}/{self.steps} (was: {was})"

    # -- outputs ----------------------------------------------------------------------------------
    def send_kept(self, pub, msg, topic: str) -> None:
        """Publish a step message and keep its bytes until every reader has acknowledged it: a PDTC
        restarted after a crash sends again what the readers (the recorder) may not have had."""
        self.send(pub, msg, topic)  # (as a message: rclpy's serialize_message pads a JointTrajectory differently)
        if self.checkpoint_path is not None:  # (no checkpoint, no restart: nothing to keep)
            self.unacked.append((topic, serialize_message(msg)))

    def drop_acknowledged(self) -> None:
        if self.unacked and all(pub.wait_for_all_acked(timeout=NO_WAIT) for pub in (self.pub_state, self.pub_cmd)):
            self.unacked.clear()
        del self.unacked[:-KEPT]

    def resend_unacknowledged(self, messages) -> None:
        """Restarted: what the predecessor had not seen acknowledged (identical bytes: the AC ignores a
        command it has, the recorder a message it holds); not counted again."""
        pubs = {T_PSD_STATE: (self.pub_state, Float64MultiArray), T_COMMAND: (self.pub_cmd, JointTrajectory)}
        for topic, data in messages:
            pub, cls = pubs[topic]
            pub.publish(deserialize_message(bytes(data), cls))

    def command_msg(self, issue: Issue, stamp=None) -> JointTrajectory:
        """The command ``issue`` (ramp d_prev -> d_next, then hold), following the DAQ sample ``stamp``."""
        traj = JointTrajectory()
        traj.header.stamp = self.ticks.time_of_ns(issue.follows) if stamp is None else stamp
        traj.header.frame_id = f"psd_step {issue.step - 1}"
        traj.joint_names = self.names
        h = self.ticks.h
        for t, d in ((0.0, issue.d_prev), (self.schedule.ramp_ticks * h, issue.d_next),
                     (self.schedule.ticks * h, issue.d_next)):
            traj.points.append(JointTrajectoryPoint(positions=[float(v) for v in d], time_from_start=_duration(t)))
        return traj

    def publish_state(self, a: Integrated) -> None:
        n = a.step
        data = np.empty(state_size(self.n))
        L = self.layout
        data[L["step"]], data[L["t"]], data[L["ag"]] = n, n * self.stepper.integrator.dt, self.stepper.ag[n]
        data[L["t_daq"]] = stamp_seconds(self.ticks.time_of_ns(a.stamp))
        data[L["d"]], data[L["v"]], data[L["a"]] = a.state.d, a.state.v, a.state.a
        data[L["f_meas"]], data[L["d_cmd"]], data[L["x_meas"]] = a.f, a.d_cmd, a.x
        msg = Float64MultiArray(data=data.tolist())
        msg.layout.dim = [MultiArrayDimension(label=",".join(STATE_FIELDS), size=len(data), stride=len(data))]
        self.send_kept(self.pub_state, msg, T_PSD_STATE)

    def publish_status(self, status: str, message: str) -> None:
        level = {STATUS_RUNNING: 0, STATUS_DONE: 0, STATUS_ABORTED: 2}.get(status, 1)
        st = DiagnosticStatus(level=bytes([level]), name="pdtc/test", message=status, hardware_id="pdtm_ros")
        st.values = [KeyValue(key="step", value=str(self.step)), KeyValue(key="steps", value=str(self.steps)),
                     KeyValue(key="detail", value=message)]
        arr = DiagnosticArray(status=[st])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.pub_status.publish(arr)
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
        return (1 if set(self.stepper.paused) == {"operator"} else 2), f"paused: {why}"

    def figures(self) -> dict:
        rep = super().figures()
        rep.update({"steps completed": self.step, "steps": self.steps, "paused": self.stepper.held() or "",
                    "end samples from the AC's verdict": self.stepper.samples_from_ac})
        if self.heartbeats is not None:
            rep["longest heartbeat gap s"] = self.heartbeats.longest
            rep.update(self.watchdog.figures())
        rep.update(self.rejects.figures())
        if self.t_wall0 is not None:
            rep["wall time s"] = (self.t_wall_end or time.monotonic()) - self.t_wall0
        return rep


def main(args=None) -> int:
    return run_node(PdtcNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
