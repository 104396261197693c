"""`pdtc` node: the PsD test controller computer.

Integrates eq. (2) step by step with the core integrator (explicit Newmark or
alpha-OS) from the *measured* restoring force; it never models F(x).  Per
step it publishes the command (``/pdtc/command``: a ramp + hold trajectory
from d_n to d_{n+1}, stamped with the DAQ sample it follows) and, once the
DAQ sample at the end of the hold is in, its PsD state (``/pdtc/state``).
The test status (running / done / aborted) is latched on ``/pdtc/status``
and the test parameters on ``/pdtm/test_parameters``.

/pdtc/state layout (std_msgs/Float64MultiArray, n floors):
``[step, t (s), ag (m/s^2), t_daq (stamp of the DAQ sample read, s), d (n, m),
v (n, m/s), a (n, m/s^2), f_meas (n, N), d_cmd (n, m), x_meas (n, m)]``.
"""
from __future__ import annotations

import time

import numpy as np
from builtin_interfaces.msg import Duration
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from .. import assembly
from ..history import STATE_FIELDS, state_layout, state_size
from .common import (LATCHED_QOS, STATUS_ABORTED, STATUS_DONE, STATUS_RUNNING, STEP_QOS, T_COMMAND,
                     T_DAQ, T_PARAMETERS, T_PSD_STATE, T_STATUS, LabNode, run_node)
from .wire import JointStateWire, Sample

def _duration(seconds: float) -> Duration:
    ns = int(round(seconds * 1e9))
    return Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


class PdtcNode(LabNode):
    section = "pdtc"

    def __init__(self):
        super().__init__("pdtc")
        cfg = self.cfg
        self.integrator = assembly.make_integrator_from(cfg)
        self.motion = assembly.make_motion(cfg)
        self.ag = self.motion.accel
        self.steps = self.motion.npts - 1
        self.schedule = assembly.make_schedule(cfg)
        self.pub_cmd = self.create_publisher(JointTrajectory, T_COMMAND, LATCHED_QOS)
        self.pub_state = self.create_publisher(Float64MultiArray, T_PSD_STATE, STEP_QOS)
        self.pub_status = self.create_publisher(DiagnosticArray, T_STATUS, LATCHED_QOS)
        self.pub_params = self.create_publisher(String, T_PARAMETERS, LATCHED_QOS)
        # the DAQ at the servo rate, as CDR bytes (nodes/wire.py); one sample per step is used
        self.sub = self.create_subscription(JointState, T_DAQ, self.on_daq, self.servo_qos, raw=True)
        self.daq_wire = JointStateWire(self.names, ("position", "effort"))
        self.inject_faults_on(T_COMMAND)
        self.layout = state_layout(self.n)
        self.step = 0  # steps completed
        self.read_at = 0  # sim: DAQ tick to read next; real: earliest DAQ time (s)
        self.d_prev = np.zeros(self.n)
        self.d_cmd = np.zeros(self.n)
        self.started = False
        self.t_wall0 = None

    def start(self) -> None:
        rec = int(self.recording)
        self.pub_params.publish(String(data=self.cfg.to_params_yaml()))
        self.wait_for_peers([(self.pub_cmd, 1 + rec), (self.pub_state, rec)], [(self.sub, 1)], self.peer_timeout)
        self.publish_status(STATUS_RUNNING, "waiting for the first DAQ sample")

    # -- the PsD step loop -------------------------------------------------------------------------
    def on_daq(self, data: bytes) -> None:
        if self.stop_reason is not None or self.step > self.steps:
            return
        msg: Sample = self.daq_wire.decode(data)
        t_daq = msg.stamp_ns * 1e-9
        if self.sim:
            if self.ticks.tick_of_ns(msg.stamp_ns) != self.read_at:
                return
        elif self.started and t_daq < self.read_at:
            return
        x_m, f_m = msg.position, msg.effort
        if not np.all(np.isfinite(f_m)):
            self.abort(f"non-finite measured force {f_m.tolist()} at step {self.step}: test aborted")
            self.publish_status(STATUS_ABORTED, self.stop_reason)
            return
        if not self.started:
            self.started = True
            self.t_wall0 = time.monotonic()
            state = self.integrator.start(f_m, self.ag[0])
        else:
            state = self.integrator.correct(f_m)
            self.step += 1
        self.publish_state(state, x_m, f_m, t_daq)
        if self.step >= self.steps:
            self.publish_status(STATUS_DONE, f"{self.steps} steps completed")
            self.stop("test done")
            return
        self.d_prev = self.d_cmd
        self.d_cmd = self.integrator.predict(self.ag[self.step + 1])
        self.publish_command(msg.stamp_ns)
        if self.sim:
            self.read_at = self.ticks.tick_of_ns(msg.stamp_ns) + self.schedule.ticks
        else:
            self.read_at = t_daq + (self.schedule.ticks - 0.5) * self.ticks.h
        self.publish_status(STATUS_RUNNING, f"step {self.step + 1}/{self.steps}")

    def publish_command(self, stamp_ns: int) -> None:
        """The step's ramp + hold trajectory (m), stamped with the DAQ sample it follows."""
        traj = JointTrajectory()
        traj.header.stamp.sec, traj.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        traj.header.frame_id = f"psd_step {self.step}"
        traj.joint_names = self.names
        h = self.ticks.h
        for t, d in ((0.0, self.d_prev), (self.schedule.ramp_ticks * h, self.d_cmd),
                     (self.schedule.ticks * h, self.d_cmd)):
            traj.points.append(JointTrajectoryPoint(positions=[float(v) for v in d], time_from_start=_duration(t)))
        self.send(self.pub_cmd, traj, T_COMMAND)

    def publish_state(self, state, x_m, f_m, t_daq: float) -> None:
        n = self.step
        data = np.empty(state_size(self.n))
        L = self.layout
        data[L["step"]], data[L["t"]], data[L["ag"]] = n, n * self.integrator.dt, self.ag[n]
        data[L["t_daq"]] = t_daq
        data[L["d"]], data[L["v"]], data[L["a"]] = state.d, state.v, state.a
        data[L["f_meas"]], data[L["d_cmd"]], data[L["x_meas"]] = f_m, self.d_cmd, x_m
        msg = Float64MultiArray(data=data.tolist())
        msg.layout.dim = [MultiArrayDimension(label=",".join(STATE_FIELDS), size=len(data), stride=len(data))]
        self.pub_state.publish(msg)
        self.count(T_PSD_STATE)

    def publish_status(self, status: str, message: str) -> None:
        level = {STATUS_RUNNING: 0, STATUS_DONE: 0, STATUS_ABORTED: 2}.get(status, 1)
        st = DiagnosticStatus(level=bytes([level]), name="pdtc/test", message=status, hardware_id="pdtm_ros")
        st.values = [KeyValue(key="step", value=str(self.step)), KeyValue(key="steps", value=str(self.steps)),
                     KeyValue(key="detail", value=message)]
        arr = DiagnosticArray(status=[st])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.pub_status.publish(arr)

    def shutdown(self) -> None:
        if self.step < self.steps:
            self.failed = True  # exit non-zero: the test did not finish
            self.publish_status(STATUS_ABORTED, f"stopped at step {self.step}/{self.steps}: {self.stop_reason}")
        super().shutdown()

    def figures(self) -> dict:
        rep = super().figures()
        rep.update({"steps completed": self.step, "steps": self.steps})
        if self.t_wall0 is not None:
            rep["wall time s"] = time.monotonic() - self.t_wall0
        return rep


def main(args=None) -> int:
    return run_node(PdtcNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
