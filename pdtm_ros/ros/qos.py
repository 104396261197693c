"""The rig's QoS profiles as rclpy objects, from the kinds of :mod:`pdtm_ros.interfaces` (the README's topic map)."""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from pdtm_ros.interfaces import LATCHED, LIVE, LIVE_DIRECT, STEP, QosSpec, rig_topic_specs, servo_spec


def qos_profile(spec: QosSpec) -> QoSProfile:
    """The :class:`QoSProfile` of a QoS kind."""
    history = HistoryPolicy[spec.history.upper()]
    extra = {"depth": spec.depth} if history == HistoryPolicy.KEEP_LAST else {}
    return QoSProfile(history=history, reliability=ReliabilityPolicy[spec.reliability.upper()],
                      durability=DurabilityPolicy[spec.durability.upper()], **extra)


def servo_qos(sim: bool) -> QoSProfile:
    """Servo-rate streams (see :data:`pdtm_ros.interfaces.SERVO_SIM` / ``SERVO_REAL``)."""
    return qos_profile(servo_spec(sim))


STEP_QOS = qos_profile(STEP)
LATCHED_QOS = qos_profile(LATCHED)
LIFECYCLE_QOS = QoSProfile(depth=10)  # rcl_lifecycle's ~/transition_event writer: rcl's default (reliable, volatile)
LIVE_QOS = qos_profile(LIVE)  # the recorder's copies for live views
LIVE_DIRECT_QOS = qos_profile(LIVE_DIRECT)  # a live view's own servo readers (no recorder)


def rig_topics(cfg) -> dict[str, tuple[str, QoSProfile]]:
    """:func:`pdtm_ros.interfaces.rig_topic_specs` with rclpy profiles: name -> (ROS type, QoS offered)."""
    return {t: (ty, qos_profile(spec)) for t, (ty, spec) in rig_topic_specs(cfg).items()}
