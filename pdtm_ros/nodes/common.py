"""Where the nodes' shared plumbing used to live, kept so that existing imports go on working.

It is split by role now; import from there in new code:

* :mod:`pdtm_ros.interfaces` (no rclpy): topic and service names, QoS kinds, message layouts, state fields;
* :mod:`pdtm_ros.nodes.qos`: the QoS profiles as rclpy objects;
* :mod:`pdtm_ros.nodes.timing`: tick <-> stamp, the real-clock deadline loop;
* :mod:`pdtm_ros.nodes.publishing`: counted sends, injected faults, back-pressure, raw readers;
* :mod:`pdtm_ros.nodes.lab_node`: the base node;
* :mod:`pdtm_ros.nodes.runner`: a node's process.

Importing it has no DDS side effect: a node process calls :func:`pdtm_ros.nodes.dds.keep_dds_local` when it
starts (:func:`pdtm_ros.nodes.runner.run_node`).
"""
from pdtm_ros.interfaces import (FAULTABLE_TOPICS, HEARTBEAT_PERIOD, SERVO_TOPICS, STATUS_ABORTED,  # noqa: F401
                                 STATUS_DONE, STATUS_PAUSED, STATUS_RUNNING, T_CLOCK, T_COMMAND, T_CURRENT,
                                 T_DAQ, T_DIAGNOSTICS, T_ESTOP, T_FORCE, T_HEARTBEAT, T_INTERLOCK, T_PARAMETERS,
                                 T_POSITION, T_PSD_STATE, T_READY, T_STATUS, T_TRUE_STATE, daq_readers,
                                 floor_names, pdtc_reads_daq, required_peers)
from pdtm_ros.nodes.lab_node import LabNode, Stopped, as_array  # noqa: F401
from pdtm_ros.nodes.publishing import (SLOW_PUBLISH, JointState, PeerError, PolledReader, joint_state,  # noqa: F401
                                       msg_class)
from pdtm_ros.nodes.qos import LATCHED_QOS, STEP_QOS, rig_topics, servo_qos  # noqa: F401
from pdtm_ros.nodes.runner import run_node  # noqa: F401
from pdtm_ros.nodes.timing import RealTimeLoop, TickClock, stamp_seconds  # noqa: F401
