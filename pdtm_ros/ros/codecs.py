"""Every rig message's encode/decode, between the core's values and the ROS messages the contract names
(``docs/hardware.md``).

* ``/pdtm/interlock`` (DiagnosticArray): the AC's :class:`~pdtm_ros.core.step_protocol.Interlock`
  (:func:`encode_interlock`, :func:`decode_interlock`);
* ``/pdtc/command`` (JointTrajectory): a PsD step's command, the PDTC's
  :class:`~pdtm_ros.core.step_protocol.Issue` (:func:`encode_command`; the AC's re-send check reads its
  ends, :func:`command_ends`; the gate of :mod:`.message_checks` validates it);
* ``/pdtc/state`` (Float64MultiArray): a completed step, the PDTC's
  :class:`~pdtm_ros.core.step_protocol.Integrated` (:func:`encode_psd_state`; layout
  :func:`pdtm_ros.interfaces.state_layout`);
* ``/pdtc/status`` (DiagnosticArray): the test status (:func:`encode_test_status`,
  :func:`decode_test_status`);
* the servo messages (JointState at the servo rate, ``/clock``): CDR bytes of a fixed layout,
  :class:`JointStateWire` and :class:`ClockWire` of :mod:`.servo_cdr` (the fast path, written at fixed
  offsets), used from here.

The interlock message also tells the PDTC which steps are complete: ``checked_ns`` is the stamp of the
last DAQ sample the AC verified at the end of a step (within every limit), ``checked_x``/``checked_f``
that sample's displacements (m) and forces (N) as shortest round-trip text (bit for bit), ``checked_trips``
the AC's trip count at that moment, ``command_ns`` the stamp the AC's newest accepted command follows.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from builtin_interfaces.msg import Duration
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from pdtm_ros.core.step_protocol import Integrated, Interlock, Issue
from pdtm_ros.interfaces import STATE_FIELDS, STATUS_ABORTED, STATUS_DONE, STATUS_RUNNING, state_layout, state_size
from pdtm_ros.ros.message_checks import stamp_ns
from pdtm_ros.ros.servo_cdr import ClockWire, JointStateWire, Sample
from pdtm_ros.ros.servo_time import TickClock, stamp_seconds

__all__ = ["INTERLOCK_NAME", "TEST_STATUS_NAME", "ClockWire", "JointStateWire", "Sample", "TestStatus",
           "command_ends", "decode_interlock", "decode_test_status", "encode_command", "encode_interlock",
           "encode_psd_state", "encode_test_status"]

INTERLOCK_NAME = "actuator_controller/interlock"
TEST_STATUS_NAME = "pdtc/test"
_INT_KEYS = ("trips", "checked_ns", "checked_trips", "resume_ns", "command_ns")
_VEC_KEYS = ("checked_x", "checked_f")


# -- /pdtm/interlock ----------------------------------------------------------------------------------
def encode_interlock(lock: Interlock, stamp) -> DiagnosticArray:
    """The interlock state as its DiagnosticArray (one status, ERROR while tripped), stamped ``stamp``."""
    st = DiagnosticStatus(level=bytes([0 if lock.armed else 2]), name=INTERLOCK_NAME,
                          message="armed" if lock.armed else f"tripped: {lock.detail}", hardware_id="pdtm_ros")
    vals = {"state": "armed" if lock.armed else "tripped", "detail": lock.detail}
    vals.update({k: str(getattr(lock, k)) for k in _INT_KEYS})
    vals.update({k: ",".join(repr(float(v)) for v in getattr(lock, k)) for k in _VEC_KEYS})
    vals.update({f"trip {k}": v for k, v in lock.trip.items()})
    st.values = [KeyValue(key=k, value=v) for k, v in vals.items()]
    arr = DiagnosticArray(status=[st])
    arr.header.stamp = stamp
    return arr


def decode_interlock(msg: DiagnosticArray) -> Interlock | None:
    """The interlock state a DiagnosticArray carries (None: no interlock status in it)."""
    for st in msg.status:
        if st.name != INTERLOCK_NAME:
            continue
        vals = {kv.key: kv.value for kv in st.values}
        return Interlock(armed=vals.get("state") == "armed", detail=vals.get("detail", ""),
                         trip={k[5:]: v for k, v in vals.items() if k.startswith("trip ")},
                         **{k: int(vals.get(k, -1)) for k in _INT_KEYS},
                         **{k: [float(v) for v in vals[k].split(",")] if vals.get(k) else [] for k in _VEC_KEYS})
    return None


# -- /pdtc/command --------------------------------------------------------------------------------------
def _duration(seconds: float) -> Duration:
    ns = int(round(seconds * 1e9))
    return Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def encode_command(issue: Issue, names: list[str], ramp_s: float, step_s: float) -> JointTrajectory:
    """The command of ``issue``: the ramp from d_prev to d_next (m) over ``ramp_s`` s, then the hold to
    ``step_s`` s, stamped with the DAQ sample it follows (``issue.follows``, ns)."""
    traj = JointTrajectory()
    traj.header.stamp = TickClock.time_of_ns(issue.follows)
    traj.header.frame_id = f"psd_step {issue.step - 1}"
    traj.joint_names = names
    for t, d in ((0.0, issue.d_prev), (ramp_s, issue.d_next), (step_s, issue.d_next)):
        traj.points.append(JointTrajectoryPoint(positions=[float(v) for v in d], time_from_start=_duration(t)))
    return traj


def command_ends(msg: JointTrajectory, names: list[str]):
    """(stamp ns, first positions, last positions) of a command with the joints ``names`` in order and
    two points or more, not validated (the AC's re-send check, before the gate); else None."""
    if len(msg.points) < 2 or list(msg.joint_names) != names:
        return None
    return stamp_ns(msg.header.stamp), msg.points[0].positions, msg.points[-1].positions


# -- /pdtc/state ----------------------------------------------------------------------------------------
def encode_psd_state(a: Integrated, floors: int, dt: float, ag: float) -> Float64MultiArray:
    """The PsD state of the completed step ``a`` (``dt`` s per step, ``ag`` m/s^2 its ground acceleration)."""
    n = a.step
    data = np.empty(state_size(floors))
    L = state_layout(floors)
    data[L["step"]], data[L["t"]], data[L["ag"]] = n, n * dt, ag
    data[L["t_daq"]] = stamp_seconds(TickClock.time_of_ns(a.stamp))
    data[L["d"]], data[L["v"]], data[L["a"]] = a.state.d, a.state.v, a.state.a
    data[L["f_meas"]], data[L["d_cmd"]], data[L["x_meas"]] = a.f, a.d_cmd, a.x
    msg = Float64MultiArray(data=data.tolist())
    msg.layout.dim = [MultiArrayDimension(label=",".join(STATE_FIELDS), size=len(data), stride=len(data))]
    return msg


# -- /pdtc/status ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TestStatus:
    """What /pdtc/status says: running / paused / done / aborted, after ``step`` of ``steps``, and why."""

    __test__ = False  # (not a pytest class)
    status: str
    step: int
    steps: int
    detail: str


def encode_test_status(s: TestStatus, stamp) -> DiagnosticArray:
    level = {STATUS_RUNNING: 0, STATUS_DONE: 0, STATUS_ABORTED: 2}.get(s.status, 1)
    st = DiagnosticStatus(level=bytes([level]), name=TEST_STATUS_NAME, message=s.status, hardware_id="pdtm_ros")
    st.values = [KeyValue(key="step", value=str(s.step)), KeyValue(key="steps", value=str(s.steps)),
                 KeyValue(key="detail", value=s.detail)]
    arr = DiagnosticArray(status=[st])
    arr.header.stamp = stamp
    return arr


def decode_test_status(msg) -> TestStatus:
    """The test status of a /pdtc/status message (a rclpy or a rosbags DiagnosticArray)."""
    st = msg.status[0]
    vals = {kv.key: kv.value for kv in st.values}
    return TestStatus(st.message, int(vals.get("step", 0)), int(vals.get("steps", 0)), vals.get("detail", ""))
