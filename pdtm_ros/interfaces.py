"""The rig's interfaces, free of rclpy: topic and service names, QoS kinds, message layouts, state fields.

What the launcher, the operator commands and the analysis need to know about the lab's ROS graph without
loading rclpy (the README's topic map and docs/hardware.md; ``test/test_contract.py`` checks them against
the nodes).  The rclpy side — :class:`rclpy.qos.QoSProfile` objects from the :class:`QosSpec` here — is
:mod:`pdtm_ros.ros.qos`.

Time: a servo tick k has the time stamp ``k / servo_rate_hz`` s (sim clock) or the wall-clock time of its
DAQ sample (real clock).
"""
from __future__ import annotations

from dataclasses import dataclass

# Topic names (the README's topic map)
T_CLOCK = "/clock"
T_COMMAND = "/pdtc/command"
T_PSD_STATE = "/pdtc/state"
T_STATUS = "/pdtc/status"
T_PARAMETERS = "/pdtm/test_parameters"
T_DAQ = "/daq/measurement"
T_CURRENT = "/ac/valve_current"
T_FORCE = "/actuators/force"
T_POSITION = "/building/position"
T_TRUE_STATE = "/building/true_state"
T_DIAGNOSTICS = "/diagnostics"
T_READY = "/pdtm/ready"
T_INTERLOCK = "/pdtm/interlock"
T_ESTOP = "/pdtm/estop"
T_HEARTBEAT = "/pdtm/heartbeat"
# the lab's ROS node names (what a rig's graph holds besides the operator's and the live views' nodes)
LAB_NODES = ("recorder", "building", "hydraulic_actuators", "actuator_controller", "pdtc", "hardware_bridge",
             "site_server")
# a rig node whose ROS node name is not its launch name: the site server is the PDTC to the graph (nodes/site_server.py)
ROS_NODE_NAMES = {"site_server": "pdtc"}


def ros_node_name(node: str) -> str:
    """The ROS node name of the rig's node ``node`` (its launch and log name): its services are /<that>/..."""
    return ROS_NODE_NAMES.get(node, node)
# Services (diagnostic_msgs/AddDiagnostics carrying the operator token): the AC's reset, the PDTC's pause and resume
S_RESET, S_PAUSE, S_RESUME = "/pdtm/reset", "/pdtm/pause", "/pdtm/resume"
TOKEN_ENV = "PDTM_OPERATOR_TOKEN_FILE"  # names the rig's operator token file (RUN/operator_token) to every node
TOKEN_FILE = "operator_token"  # in the rig's output directory: the operator token, mode 0600
# Managed nodes (docs/lifecycle-design.md): every lab node's standard lifecycle services ("~/" = "/<node>/"),
# its transition topic, the transitions that need the operator token, and who drives them
LIFECYCLE_SERVICES = {"change_state": "lifecycle_msgs/srv/ChangeState", "get_state": "lifecycle_msgs/srv/GetState",
                      "get_available_states": "lifecycle_msgs/srv/GetAvailableStates",
                      "get_available_transitions": "lifecycle_msgs/srv/GetAvailableTransitions",
                      "get_transition_graph": "lifecycle_msgs/srv/GetAvailableTransitions"}
LIFECYCLE_TOPIC = "transition_event"  # ~/transition_event, lifecycle_msgs/msg/TransitionEvent
TRANSITIONS = ("configure", "activate", "deactivate", "cleanup", "shutdown")
TOKEN_TRANSITIONS = ("activate", "deactivate", "cleanup")  # they change the test: the operator token, as /pdtm/reset
LIFECYCLE_ENV, LIFECYCLE_DRIVES = "PDTM_LIFECYCLE", ("self", "external")  # self: the runner configures and activates


def lifecycle_name(node: str, name: str) -> str:
    """The full name of ``node``'s lifecycle service or topic ``name`` (``/pdtc/change_state``)."""
    return f"/{node}/{name}"


CONSOLE_URL_FILE = "console.url"  # RUN/console.url (0600): the browser console's URL with the operator token

# the servo path of the processes that have a compiled servo loop (the composed plant, the AC alone: ros/compiled)
SERVO_ENV, SERVO_PATHS = "PDTM_SERVO", ("python", "compiled")
HEARTBEAT_PERIOD = 0.1  # s between a node's heartbeats (ros/safety.py watches them)
# one message per servo tick, each stamped with its tick's time (header.stamp, or /clock's own time)
SERVO_TOPICS = (T_DAQ, T_TRUE_STATE, T_CURRENT, T_FORCE, T_POSITION, T_CLOCK)
# between the emulated plant's two nodes only (a lab device replaces both: --plant bridge)
PLANT_TOPICS = (T_FORCE, T_POSITION)
# what `pdtm rig` records whatever recorder.topics says: its result (result.json) is computed from the PsD states
# and the true states, the recorder marks its bag complete when the PDTC's status says the test is done, and
# pdtm analyze reads the test from its parameters
RESULT_TOPICS = (T_PSD_STATE, T_TRUE_STATE, T_STATUS, T_PARAMETERS)
# The lab's signal paths, where a rehearsal can add latency, jitter or losses: PDTC -> AC, DAQ -> AC/PDTC,
# AC -> servo valves.  (Position and force between the emulated building and actuators are physics.)
FAULTABLE_TOPICS = (T_COMMAND, T_DAQ, T_CURRENT)

# /pdtc/status messages
STATUS_RUNNING, STATUS_DONE, STATUS_ABORTED, STATUS_PAUSED = "running", "done", "aborted", "paused"

# /pdtc/state (std_msgs/Float64MultiArray), per PsD step:
# [step, t, ag, t_daq, d(n), v(n), a(n), f_meas(n), d_cmd(n), x_meas(n)]
STATE_FIELDS = ("step", "t", "ag", "t_daq", "d", "v", "a", "f_meas", "d_cmd", "x_meas")
_STATE_SCALARS = ("step", "t", "ag", "t_daq")


def state_layout(n: int) -> dict[str, slice]:
    """Where each field of /pdtc/state sits in its data array (n floors)."""
    out, i = {}, 0
    for name in STATE_FIELDS:
        size = 1 if name in _STATE_SCALARS else n
        out[name] = slice(i, i + size)
        i += size
    return out


def state_size(n: int) -> int:
    return len(_STATE_SCALARS) + (len(STATE_FIELDS) - len(_STATE_SCALARS)) * n


def floor_names(n: int) -> list[str]:
    """Joint names of the servo messages: one joint per floor."""
    return [f"floor_{i + 1}" for i in range(n)]


@dataclass(frozen=True)
class QosSpec:
    """A QoS kind of the topic map (docs/hardware.md's QoS table): history, depth, reliability, durability."""

    name: str
    history: str  # "keep_last" | "keep_all"
    depth: int  # KEEP_LAST only
    reliability: str = "reliable"
    durability: str = "volatile"


# Servo-rate streams. Sim clock: reliable KEEP_ALL, so a reader that falls behind (the recorder on a busy
# machine) holds the lockstep back instead of losing samples. Real clock: reliable KEEP_LAST 5000 (about 5 s
# at 1 kHz): a stalled reader can never stall the servo loop, and the nice-10 recorder rides out stalls of a
# busy machine (a depth of one second lost samples under load).
SERVO_SIM = QosSpec("servo (sim clock)", "keep_all", 0)
SERVO_REAL = QosSpec("servo (real clock)", "keep_last", 5000)
STEP = QosSpec("step", "keep_last", 1000)
# Latched (transient local) streams: the per-step command and status, the test parameters, readiness.
# Depth 1000, not 1: a writer of depth 1 replaces a sample that a reader has not yet acknowledged (the
# recorder lost commands that way), and a reader of depth 1 keeps only the last of several writers'.
LATCHED = QosSpec("latched", "keep_last", 1000, durability="transient_local")


def servo_spec(sim: bool) -> QosSpec:
    return SERVO_SIM if sim else SERVO_REAL


def rig_topic_specs(cfg) -> dict[str, tuple[str, QosSpec]]:
    """Every topic a rig in this configuration (a :class:`pdtm_ros.params.config.LabConfig`) carries:
    name -> (ROS type, QoS kind offered); the servo-rate ones (SERVO_TOPICS) carry the servo QoS."""
    js = "sensor_msgs/msg/JointState"
    servo = servo_spec(cfg.shared["clock_mode"] == "sim")
    topics = {
        T_COMMAND: ("trajectory_msgs/msg/JointTrajectory", LATCHED),
        T_PSD_STATE: ("std_msgs/msg/Float64MultiArray", STEP),
        T_STATUS: ("diagnostic_msgs/msg/DiagnosticArray", LATCHED),
        T_PARAMETERS: ("std_msgs/msg/String", LATCHED),
        T_DIAGNOSTICS: ("diagnostic_msgs/msg/DiagnosticArray", STEP),
        T_DAQ: (js, servo),
        T_TRUE_STATE: (js, servo),
        T_HEARTBEAT: ("std_msgs/msg/String", STEP),
        T_ESTOP: ("std_msgs/msg/String", STEP),  # published only when someone presses it
    }
    if cfg.shared["ac_mode"] == "realistic":
        topics.update({T_CURRENT: (js, servo), T_FORCE: (js, servo), T_POSITION: (js, servo),
                       T_INTERLOCK: ("diagnostic_msgs/msg/DiagnosticArray", LATCHED)})
    if cfg.shared["clock_mode"] == "sim":
        topics[T_CLOCK] = ("rosgraph_msgs/msg/Clock", servo)
    return topics


# Live views (the browser console, the Foxglove bridge) read no servo topic: the recorder, which takes
# every servo sample anyway, republishes every live_decimation()-th tick of each servo stream it records,
# the same CDR bytes, on LIVE_NS + the topic's name (/daq/measurement -> /pdtm/live/daq/measurement),
# and only while a live view reads it.  The live topics are not rig topics (rig_topic_specs): the
# recorder does not record them (the bag holds the full-rate streams they copy).
LIVE_NS = "/pdtm/live"
LIVE_RATE_HZ = 128.0  # servo ticks/s of lab time a live view gets (1024 Hz: every 8th tick: a PsD step of the
# default test, a 64-tick ramp and a 96-tick hold, is shown by 20 points, its ramp by 8)
# Best effort: a slow live view loses samples, never holds the recorder (nor so the sim lockstep) back.
# Depth 1024: 4 s of a live stream between two batches of a live view.
LIVE = QosSpec("live", "keep_last", 1024, reliability="best_effort")
# A live view of a rig without a recorder reads the servo topics themselves (every tick: 4 s at 1 kHz);
# then each of its readers costs every servo writer one more delivery per sample.
LIVE_DIRECT = QosSpec("live, direct", "keep_last", 4096, reliability="best_effort")


def live_topic(topic: str) -> str:
    """The recorder's decimated copy of servo topic ``topic``."""
    return LIVE_NS + topic


def live_decimation(servo_rate_hz: float) -> int:
    """Servo ticks per live sample: the ticks k with k % live_decimation == 0 are shown."""
    return max(1, int(round(servo_rate_hz / LIVE_RATE_HZ)))


def recorded_topics(cfg) -> list[str]:
    """The rig topics its recorder records: ``recorder.topics`` (each one the rig carries: the config's
    validation checks it), or every rig topic when left out."""
    return list(cfg.node("recorder").get("topics") or rig_topic_specs(cfg))


def recorder_reads(cfg, topic: str) -> int:
    """Readers the rig's recorder has on ``topic`` (what its writer waits for before tick 0): 1 if the rig
    records (``record``) and the recorder records ``topic``, else 0.  A writer reads the recorder's list
    from the shared ``record_topics`` (pdtm rig copies ``recorder.topics`` there: a node sees its own section
    and the shared one only); [] = every rig topic."""
    if not cfg.shared["record"]:
        return 0
    return int(topic in (cfg.shared["record_topics"] or rig_topic_specs(cfg)))


def live_fed_topics(cfg) -> list[str]:
    """The servo topics the rig's recorder republishes for live views (none without a recorder)."""
    return [t for t in recorded_topics(cfg) if t in SERVO_TOPICS] if cfg.shared["record"] else []


def faultable_topics(cfg) -> list[str]:
    """The signal paths (FAULTABLE_TOPICS) a rig in this configuration carries: what its fault plan may name."""
    return [t for t in FAULTABLE_TOPICS if t in rig_topic_specs(cfg)]


def pdtc_reads_daq(cfg) -> bool:
    """Whether the PDTC reads /daq/measurement: not in a sim-clock rig with the realistic AC, where it
    integrates each step's end sample as the AC verified it (nodes/pdtc.py)."""
    return not (cfg.shared["clock_mode"] == "sim" and cfg.shared["ac_mode"] == "realistic")


def daq_readers(cfg) -> int:
    """Readers of /daq/measurement in this rig: the AC (realistic), the PDTC (see pdtc_reads_daq), the recorder
    (if it records it)."""
    return (cfg.shared["ac_mode"] == "realistic") + pdtc_reads_daq(cfg) + recorder_reads(cfg, T_DAQ)


def required_peers(cfg) -> set[str]:
    """Nodes the clock master waits for before tick 0 (each announces itself on /pdtm/ready)."""
    peers = {"pdtc"}
    if cfg.shared["ac_mode"] == "realistic":
        peers |= {"actuator_controller", "hydraulic_actuators"}
    if cfg.shared["record"]:
        peers.add("recorder")
    return peers


# The nodes' figures a run's result carries.  A node reports them on /diagnostics under a report key (its
# display text); the launcher's result (launch/result.py) reads a report only through these tables, so the
# display text is written in one place: here, where the nodes can take it from too.
@dataclass(frozen=True)
class Figure:
    key: str  # the report's key on /diagnostics
    field: str  # the result's field (result.json)
    kind: type = float


LATE_TICKS = "late ticks"  # every servo loop's count of ticks that missed their deadline
OVER_BUDGET = "windows over the CPU budget"  # a real-clock loop's count of windows it yielded in (servo_driver)
VALVE_SATURATED_TICKS = "valve saturated ticks"
STROKE_EXCEEDED_TICKS = "stroke exceeded ticks"
PLANT_FIGURES = tuple(Figure(k, f"plant_{f}") for k, f in (
    ("late fraction", "late_fraction"), ("tick lateness p99 s", "tick_lateness_p99_s"),
    ("lab time lag s", "lab_time_lag_s"), ("lab/wall ratio", "lab_wall_ratio"))) + (
    Figure(OVER_BUDGET, "plant_windows_over_budget", int),)  # the building's
AC_FIGURES = (tuple(Figure(k, f"ac_{k.replace(' ', '_')}") for k in (
    LATE_TICKS, "late fraction", "closure latency p50 s", "closure latency p99 s", "loop period mean s",
    "loop period p50 s", "loop period p99 s"))) + (Figure(OVER_BUDGET, "ac_windows_over_budget", int),)  # the AC's
BRIDGE_FIGURES = tuple(Figure(k, k.replace(" ", "_")) for k in (
    "round trip p50 s", "round trip p99 s", "round trips", "resends", "frames rejected", "device late ticks",
    "device waits for a current"))  # the hardware_bridge's (result["bridge"])
SITE_FIGURES = tuple(Figure(k, k.replace(" ", "_")) for k in ("step round trip p50 s", "step round trip p99 s"))
SITE_CLIENT_END = "client end"  # the site_server's: how its client ended the test
SITE_CLIENT_MESSAGES = "client "  # the site_server's: prefix of its counts of the client's messages by kind


def figures(report: dict, table: tuple[Figure, ...]) -> dict:
    """The figures of ``table`` that a node's report has, as the result's fields, typed."""
    return {f.field: f.kind(report[f.key]) for f in table if f.key in report}
