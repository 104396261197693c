"""The params file's schema: every key of every section with its kind, rule, default, SI unit, who sets it and
what it means (docs/configuration.md is generated from it, :mod:`.reference`; :mod:`.config` validates by it).
The ground-motion keys come from their one table, :data:`pdtm_ros.core.motion_keys.MOTION_KEYS`.
"""
from __future__ import annotations

from typing import Any, NamedTuple

from pdtm_ros.core.motion_keys import MOTION_KEYS

NODES = ("pdtc", "actuator_controller", "hydraulic_actuators", "building", "recorder", "hardware_bridge")
SHARED = "/**"

# Schema: section -> key -> Key. kind: 'float', 'int', 'str', 'bool', 'vec' (one per floor), 'strvec', 'list';
# rule: 'pos', 'nonneg', 'any', or a tuple of choices; default None = required; unit: SI; who sets it:
# USER (the test's config), LAUNCHER (``pdtm rig`` / ``rehearse`` / ``site`` write it into the params file they
# hand the nodes, from their options; a test's config may give it too) or LAUNCH_ONLY (only the launcher: a test's
# config given to a pdtm command may not hold it, load_test_config refuses it; a node started by hand takes it from
# its params file like any other key).  docs/configuration.md is generated from this table (params/reference.py).
_F, _I, _S, _B, _V, _SV, _L = "float", "int", "str", "bool", "vec", "strvec", "list"
USER, LAUNCHER, LAUNCH_ONLY = "user", "launcher", "launcher only"


class Key(NamedTuple):
    kind: str
    rule: Any
    default: Any
    unit: str
    who: str
    doc: str


def _u(kind, rule, default, unit, doc) -> Key:
    return Key(kind, rule, default, unit, USER, doc)


def _l(kind, rule, default, unit, doc, who=LAUNCHER) -> Key:
    return Key(kind, rule, default, unit, who, doc)


SCHEMA: dict[str, dict[str, Key]] = {
    SHARED: {
        "servo_rate_hz": _u(_F, "pos", 1024.0, "Hz", "rate of the DAQ, the AC's servo loop and the emulated plant"),
        "time_step": _u(_F, "pos", None, "s", "T_e: earthquake time per PsD step"),
        "ramp_time": _u(_F, "pos", None, "s", "lab time of each step's ramp to the new command, a whole number of "
                        "servo periods"),
        "hold_time": _u(_F, "nonneg", None, "s", "lab time the command is held before the PDTC reads the DAQ, whole "
                        "servo periods"),
        "ramp_shape": _u(_S, ("cosine", "linear"), "cosine", "–", "shape of the ramp from d_n to d_{n+1}"),
        "clock_mode": _l(_S, ("sim", "real"), "sim", "–", "sim: deterministic lockstep on the servo tick; real: the "
                         "wall clock (pdtm rig --clock)", LAUNCH_ONLY),
        "ac_mode": _l(_S, ("ideal", "realistic"), "realistic", "–", "realistic: the AC closes the servo loop; ideal: "
                      "each command is imposed exactly (pdtm rig --ac)"),
        "use_sim_time": _l(_B, "any", False, "–", "rclpy's own parameter; the launcher sets it for the sim-clock "
                           "recorder"),
        "record": _l(_B, "any", False, "–", "a recorder is part of the rig: every writer waits for its readers too"),
        # every writer must know them (it waits for the recorder's reader on each before tick 0)
        "record_topics": _l(_L, "any", [], "–", "the topics the recorder records, copied from recorder.topics "
                            "(empty: every rig topic)"),
        "peer_timeout": _u(_F, "pos", 60.0, "s", "how long a node waits for its peers' readers and writers at "
                           "start-up"),
        "fault_plan": _l(_S, "any", "", "–", "a rehearsal's fault plan YAML (pdtm rehearse --faults; empty: none)"),
        "heartbeat_timeout": _u(_F, "pos", 2.0, "s", "a watched node silent this long trips the AC and pauses the "
                                "PDTC"),
    },
    "pdtc": {
        "integrator": _u(_S, ("explicit_newmark", "alpha_os", "alpha_os_tp"), "explicit_newmark", "–",
                         "the PsD integration scheme of eq. (2) (alpha_os: OpenSees AlphaOS, alpha_os_tp: AlphaOS_TP)"),
        "alpha": _u(_F, "pos", 2.0 / 3.0, "–", "α of the alpha-OS schemes, in [2/3, 1]"),
        "mass": _u(_V, "pos", None, "kg", "numerical floor masses M, one per floor"),
        "story_stiffness": _u(_V, "pos", None, "N/m", "the PDTC's estimate of the initial story stiffnesses K"),
        "damping_ratio": _u(_F, "nonneg", 0.05, "–", "numerical viscous damping ratio C of the PsD equation"),
        "damping_kind": _u(_S, ("rayleigh", "modal"), "rayleigh", "–", "rayleigh (on modes 1 and n) or modal damping"),
        **{f"motion.{k}": _u(m.kind, m.rule, m.default, m.unit, m.doc) for k, m in MOTION_KEYS.items()},
        "checkpoint": _l(_S, "any", "", "–", "file the PDTC rewrites after every completed step (empty: none; pdtm "
                         "rig: OUT/pdtc_checkpoint.json)", LAUNCH_ONLY),
        "resume": _l(_B, "any", False, "–", "start from that checkpoint after a crash (pdtm rig --resume)",
                     LAUNCH_ONLY),
    },
    "actuator_controller": {
        "gd": _u(_V, "any", None, "A/m", "displacement gain G^d of eq. (1), per floor"),
        "gf": _u(_V, "any", None, "A/N", "force gain G^f of eq. (1), per floor"),
        "kh": _u(_V, "pos", None, "N/m", "the actuators' hydraulic stiffness K_h, for the condition (5) check; equals "
                 "hydraulic_actuators.kh"),
        "limits.displacement": _u(_V, "pos", None, "m", "interlock: trip beyond this |x| measured, within the "
                                  "actuators' stroke"),
        "limits.force": _u(_V, "pos", None, "N", "interlock: trip beyond this |f| measured, within the actuators' "
                           "f_max"),
        "limits.tracking_error": _u(_V, "pos", None, "m", "interlock: trip beyond this |d − x|, d the command tracked"),
        "limits.current": _u(_V, "pos", None, "A", "interlock: trip beyond this |u| of the AC's output, within u_max"),
        "trip_ramp_time": _u(_F, "pos", 0.125, "s", "after a trip the target ramps to the last completed step's "
                             "command in this time"),
        "watchdog.daq_periods": _u(_I, "pos", 1024, "servo periods", "real clock: no accepted DAQ sample for this "
                                   "long trips the AC"),
        "watchdog.command_timeout": _u(_F, "pos", 1.0, "s", "real clock: the next step's command this late (or this "
                                       "stale) trips the AC"),
        "watchdog.peers": _u(_L, "any", [], "–", "nodes whose heartbeats the AC watches (empty: every node heard "
                             "from when the test starts or on its topics' other end, but the recorder)"),
    },
    "hydraulic_actuators": {
        "kh": _u(_V, "pos", None, "N/m", "hydraulic stiffness K_h of eq. (3)"),
        "kq": _u(_V, "pos", None, "(m/s)/A", "current influence K_q of eq. (3)"),
        "u_max": _u(_V, "pos", None, "A", "rated servo-valve current (the current saturates there)"),
        "valve_tau": _u(_V, "nonneg", None, "s", "servo-valve first-order lag"),
        "leakage": _u(_V, "nonneg", None, "(m/s)/N", "piston leakage coefficient (acts as force feedback)"),
        "f_max": _u(_V, "pos", None, "N", "force capacity (relief valves)"),
        "stroke": _u(_V, "pos", None, "m", "half stroke: |x| beyond it is counted as a stroke excess"),
        "current_lag_max": _u(_F, "nonneg", 0.002, "s", "real clock: the valves wait rather than hold a current that "
                              "answers a sample older than this (0: never wait)"),
        "current_wait_max": _u(_F, "pos", 0.02, "s", "real clock: the longest a servo interval waits for that "
                               "fresher current before it runs on the one held"),
    },
    "building": {
        "mass": _u(_V, "pos", None, "kg", "the specimen's floor masses"),
        "story_stiffness": _u(_V, "pos", None, "N/m", "the specimen's initial story stiffnesses"),
        "yield_force": _u(_V, "pos", None, "N", "story yield shears"),
        "post_yield_ratio": _u(_V, "nonneg", None, "–", "post-yield stiffness over initial stiffness, per story"),
        "hysteresis": _u(_SV, ("elastic", "bilinear", "qhyst"), None, "–", "story force-deformation law, per story"),
        "damping_ratio": _u(_F, "nonneg", 0.02, "–", "the specimen's own (physical) Rayleigh damping ratio"),
        "noise_seed": _u(_I, "nonneg", 0, "–", "seed of the instruments' noise"),
        "displacement.sigma": _u(_V, "nonneg", None, "m", "displacement transducers' noise standard deviation"),
        "displacement.bias": _u(_V, "any", None, "m", "displacement transducers' constant offset"),
        "displacement.range": _u(_V, "pos", None, "m", "displacement transducers' full scale, ±"),
        "displacement.bits": _u(_I, "nonneg", 16, "–", "A/D resolution of the displacement channels over ±range "
                                "(0: none)"),
        "force.sigma": _u(_V, "nonneg", None, "N", "load cells' noise standard deviation"),
        "force.bias": _u(_V, "any", None, "N", "load cells' constant offset"),
        "force.range": _u(_V, "pos", None, "N", "load cells' full scale, ±"),
        "force.bits": _u(_I, "nonneg", 16, "–", "A/D resolution of the force channels over ±range (0: none)"),
    },
    "recorder": {
        "topics": _u(_L, "any", [], "–", "topics to record (empty: all; the result's own topics are always "
                     "recorded)"),
        "output": _l(_S, "any", "bags/rig", "–", "the bag directory (pdtm rig: OUT/bag)", LAUNCH_ONLY),
    },
    # the link to a lab device (docs/hardware.md); the device reads this section too
    "hardware_bridge": {
        "link": _l(_S, ("tcp", "udp"), "tcp", "–", "the link to the lab device (pdtm rig --link)"),
        "host": _u(_S, "any", "127.0.0.1", "–", "the device's address"),
        "port": _l(_I, "nonneg", 0, "–", "the device's port (pdtm rig --plant bridge picks a free one)", LAUNCH_ONLY),
        "floors": _l(_I, "nonneg", 0, "–", "floors the device must have (0: any)"),
        "resend_timeout": _u(_F, "pos", 0.02, "s", "UDP, sim clock: resend a frame whose answer has not come in this "
                             "time"),
        "link_timeout": _u(_F, "pos", 10.0, "s", "no answer (sim) or no sample (real) for this long: the link has "
                           "failed"),
        "drop_every": _u(_I, "nonneg", 0, "–", "UDP fault injection: each end drops every Nth datagram it would send "
                         "(0: none)"),
        "current_lag_max": _u(_F, "nonneg", 0.002, "s", "real clock: the device waits rather than run past the sample "
                              "its newest current answers by more than this"),
        "current_wait_max": _u(_F, "pos", 0.02, "s", "real clock: the longest a device tick waits for that fresher "
                               "current before it runs on the one held"),
    },
}


_USER_KEY = Key(_S, "any", "", "–", USER, "")  # (use_sim_time in a node's section: rclpy's own)


def launch_only_keys() -> list[tuple[str, str]]:
    """(section, key) of every key only the launcher sets (a test's config may not hold them)."""
    return [(sec, k) for sec, keys in SCHEMA.items() for k, e in keys.items() if e.who == LAUNCH_ONLY]
