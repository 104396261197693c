"""The test configuration: one ROS 2 params file for ``pdtm`` commands and for every node.

Layout (``ros2 run ... --ros-args --params-file FILE`` reads the same file)::

    /**:
      ros__parameters: {servo_rate_hz, time_step, ramp_time, hold_time, ...}   # shared
    pdtc:
      ros__parameters: {integrator, mass, story_stiffness, motion: {...}, ...}
    actuator_controller: ...
    hydraulic_actuators: ...
    building: ...
    recorder: ...
    hardware_bridge: {link, host, port, ...}   # only for a lab device behind the hardware link

Nested mappings are ROS parameter namespaces (``motion.source``).  Every key is
validated on load; a violation raises :class:`ConfigError` whose one-line
message names the key and the rule.  Units are SI (KEY_DOCS; docs/configuration.md).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from pdtm_ros.interfaces import rig_topic_specs

NODES = ("pdtc", "actuator_controller", "hydraulic_actuators", "building", "recorder", "hardware_bridge")
SHARED = "/**"
# interlock limits of the AC that must stay within what the actuators can do: limit key -> actuator key
_LIMIT_CAPS = {"limits.displacement": ("stroke", "m"), "limits.force": ("f_max", "N"), "limits.current": ("u_max", "A")}


class ConfigError(ValueError):
    """A configuration value is missing, unknown or breaks a rule."""


# Schema: key -> (kind, rule, default). kind: 'float', 'int', 'str', 'bool', 'vec' (one per floor),
# 'strvec', 'list'. rule: 'pos', 'nonneg', 'any', or a tuple of choices. default None = required.
_F, _I, _S, _B, _V, _SV, _L = "float", "int", "str", "bool", "vec", "strvec", "list"
SCHEMA: dict[str, dict[str, tuple]] = {
    SHARED: {
        "servo_rate_hz": (_F, "pos", 1024.0),
        "time_step": (_F, "pos", None),
        "ramp_time": (_F, "pos", None),
        "hold_time": (_F, "nonneg", None),
        "ramp_shape": (_S, ("cosine", "linear"), "cosine"),
        "clock_mode": (_S, ("sim", "real"), "sim"),
        "ac_mode": (_S, ("ideal", "realistic"), "realistic"),
        "use_sim_time": (_B, "any", False),
        "record": (_B, "any", False),
        # the topics the rig's recorder records, as every writer must know them (it waits for the recorder's
        # reader on each before tick 0): pdtm rig sets it from recorder.topics; [] = every rig topic
        "record_topics": (_L, "any", []),
        "peer_timeout": (_F, "pos", 60.0),
        "fault_plan": (_S, "any", ""),
        "heartbeat_timeout": (_F, "pos", 2.0),
    },
    "pdtc": {
        "integrator": (_S, ("explicit_newmark", "alpha_os", "alpha_os_tp"), "explicit_newmark"),
        "alpha": (_F, "pos", 2.0 / 3.0),
        "mass": (_V, "pos", None),
        "story_stiffness": (_V, "pos", None),
        "damping_ratio": (_F, "nonneg", 0.05),
        "damping_kind": (_S, ("rayleigh", "modal"), "rayleigh"),
        "motion.source": (_S, "any", "el_centro"),
        "motion.component": (_S, ("180", "270"), "180"),
        "motion.units": (_S, ("g", "m/s2"), "g"),
        "motion.dt": (_F, "nonneg", 0.0),
        "motion.scale": (_F, "pos", 1.0),
        "motion.duration": (_F, "nonneg", 0.0),
        "motion.seed": (_I, "nonneg", 0),
        "motion.pga": (_F, "pos", 3.0),
        "checkpoint": (_S, "any", ""),  # file the PDTC rewrites after every step ('' = none)
        "resume": (_B, "any", False),  # start from that file (pdtm rig --resume)
    },
    "actuator_controller": {
        "gd": (_V, "any", None),
        "gf": (_V, "any", None),
        "kh": (_V, "pos", None),
        "limits.displacement": (_V, "pos", None),
        "limits.force": (_V, "pos", None),
        "limits.tracking_error": (_V, "pos", None),
        "limits.current": (_V, "pos", None),
        "trip_ramp_time": (_F, "pos", 0.125),
        "watchdog.daq_periods": (_I, "pos", 1024),
        "watchdog.command_timeout": (_F, "pos", 1.0),
        "watchdog.peers": (_L, "any", []),
    },
    "hydraulic_actuators": {
        "kh": (_V, "pos", None),
        "kq": (_V, "pos", None),
        "u_max": (_V, "pos", None),
        "valve_tau": (_V, "nonneg", None),
        "leakage": (_V, "nonneg", None),
        "f_max": (_V, "pos", None),
        "stroke": (_V, "pos", None),
        "current_lag_max": (_F, "nonneg", 0.002),
        "current_wait_max": (_F, "pos", 0.02),
    },
    "building": {
        "mass": (_V, "pos", None),
        "story_stiffness": (_V, "pos", None),
        "yield_force": (_V, "pos", None),
        "post_yield_ratio": (_V, "nonneg", None),
        "hysteresis": (_SV, ("elastic", "bilinear", "qhyst"), None),
        "damping_ratio": (_F, "nonneg", 0.02),
        "noise_seed": (_I, "nonneg", 0),
        "displacement.sigma": (_V, "nonneg", None),
        "displacement.bias": (_V, "any", None),
        "displacement.range": (_V, "pos", None),
        "displacement.bits": (_I, "nonneg", 16),
        "force.sigma": (_V, "nonneg", None),
        "force.bias": (_V, "any", None),
        "force.range": (_V, "pos", None),
        "force.bits": (_I, "nonneg", 16),
    },
    "recorder": {
        "topics": (_L, "any", []),
        "output": (_S, "any", "bags/rig"),
    },
    # the link to a lab device (docs/hardware.md); the device reads this section too
    "hardware_bridge": {
        "link": (_S, ("tcp", "udp"), "tcp"),
        "host": (_S, "any", "127.0.0.1"),
        "port": (_I, "nonneg", 0),
        "floors": (_I, "nonneg", 0),
        "resend_timeout": (_F, "pos", 0.02),
        "link_timeout": (_F, "pos", 10.0),
        "drop_every": (_I, "nonneg", 0),
        "current_lag_max": (_F, "nonneg", 0.002),
        "current_wait_max": (_F, "pos", 0.02),
    },
}


# What each key of SCHEMA means, for the generated configuration reference (docs/configuration.md, written by
# ``python scripts/docs_reference.py``): key -> (SI unit, who sets it, one line). LAUNCHER: ``pdtm rig`` /
# ``rehearse`` / ``site`` write the key into the params file they hand the nodes (from their options); a node
# started by hand takes it from its file like any other key. Validation does not read this table.
USER, LAUNCHER = "user", "launcher"
KEY_DOCS: dict[str, dict[str, tuple[str, str, str]]] = {
    SHARED: {
        "servo_rate_hz": ("Hz", USER, "rate of the DAQ, the AC's servo loop and the emulated plant"),
        "time_step": ("s", USER, "T_e: earthquake time per PsD step"),
        "ramp_time": ("s", USER, "lab time of each step's ramp to the new command, a whole number of servo periods"),
        "hold_time": ("s", USER, "lab time the command is held before the PDTC reads the DAQ, whole servo periods"),
        "ramp_shape": ("–", USER, "shape of the ramp from d_n to d_{n+1}"),
        "clock_mode": ("–", LAUNCHER, "sim: deterministic lockstep on the servo tick; real: the wall clock "
                       "(pdtm rig --clock)"),
        "ac_mode": ("–", LAUNCHER, "realistic: the AC closes the servo loop; ideal: each command is imposed "
                    "exactly (pdtm rig --ac)"),
        "use_sim_time": ("–", LAUNCHER, "rclpy's own parameter; the launcher sets it for the sim-clock recorder"),
        "record": ("–", LAUNCHER, "a recorder is part of the rig: every writer waits for its readers too"),
        "record_topics": ("–", LAUNCHER, "the topics the recorder records, copied from recorder.topics "
                          "(empty: every rig topic)"),
        "peer_timeout": ("s", USER, "how long a node waits for its peers' readers and writers at start-up"),
        "fault_plan": ("–", LAUNCHER, "a rehearsal's fault plan YAML (pdtm rehearse --faults; empty: none)"),
        "heartbeat_timeout": ("s", USER, "a watched node silent this long trips the AC and pauses the PDTC"),
    },
    "pdtc": {
        "integrator": ("–", USER, "the PsD integration scheme of eq. (2) (alpha_os: OpenSees AlphaOS, "
                       "alpha_os_tp: AlphaOS_TP)"),
        "alpha": ("–", USER, "α of the alpha-OS schemes, in [2/3, 1]"),
        "mass": ("kg", USER, "numerical floor masses M, one per floor"),
        "story_stiffness": ("N/m", USER, "the PDTC's estimate of the initial story stiffnesses K"),
        "damping_ratio": ("–", USER, "numerical viscous damping ratio C of the PsD equation"),
        "damping_kind": ("–", USER, "rayleigh (on modes 1 and n) or modal damping"),
        "motion.source": ("–", USER, "el_centro, kanai_tajimi, or a .AT2 / CSV / text ground-motion file"),
        "motion.component": ("–", USER, "El Centro 1940 component (PEER RSN6)"),
        "motion.units": ("–", USER, "units of a ground-motion file's accelerations"),
        "motion.dt": ("s", USER, "sample interval of a file that does not state one (0: from the file)"),
        "motion.scale": ("–", USER, "scale factor on the record's accelerations"),
        "motion.duration": ("s", USER, "length of the record tested (0: all of it)"),
        "motion.seed": ("–", USER, "seed of the Kanai-Tajimi synthetic record"),
        "motion.pga": ("m/s²", USER, "peak ground acceleration of the Kanai-Tajimi record"),
        "checkpoint": ("–", LAUNCHER, "file the PDTC rewrites after every completed step (empty: none)"),
        "resume": ("–", LAUNCHER, "start from that checkpoint after a crash (pdtm rig --resume)"),
    },
    "actuator_controller": {
        "gd": ("A/m", USER, "displacement gain G^d of eq. (1), per floor"),
        "gf": ("A/N", USER, "force gain G^f of eq. (1), per floor"),
        "kh": ("N/m", USER, "the actuators' hydraulic stiffness K_h, for the condition (5) check; equals "
               "hydraulic_actuators.kh"),
        "limits.displacement": ("m", USER, "interlock: trip beyond this |x| measured, within the actuators' stroke"),
        "limits.force": ("N", USER, "interlock: trip beyond this |f| measured, within the actuators' f_max"),
        "limits.tracking_error": ("m", USER, "interlock: trip beyond this |d − x|, d the command tracked"),
        "limits.current": ("A", USER, "interlock: trip beyond this |u| of the AC's output, within u_max"),
        "trip_ramp_time": ("s", USER, "after a trip the target ramps to the last completed step's command in this time"),
        "watchdog.daq_periods": ("servo periods", USER, "real clock: no accepted DAQ sample for this long trips the AC"),
        "watchdog.command_timeout": ("s", USER, "real clock: the next step's command this late (or this stale) trips "
                                     "the AC"),
        "watchdog.peers": ("–", USER, "nodes whose heartbeats the AC watches (empty: every node heard from when the "
                           "test starts, but the recorder)"),
    },
    "hydraulic_actuators": {
        "kh": ("N/m", USER, "hydraulic stiffness K_h of eq. (3)"),
        "kq": ("(m/s)/A", USER, "current influence K_q of eq. (3)"),
        "u_max": ("A", USER, "rated servo-valve current (the current saturates there)"),
        "valve_tau": ("s", USER, "servo-valve first-order lag"),
        "leakage": ("(m/s)/N", USER, "piston leakage coefficient (acts as force feedback)"),
        "f_max": ("N", USER, "force capacity (relief valves)"),
        "stroke": ("m", USER, "half stroke: |x| beyond it is counted as a stroke excess"),
        "current_lag_max": ("s", USER, "real clock: the valves wait rather than hold a current that answers a "
                            "sample older than this (0: never wait)"),
        "current_wait_max": ("s", USER, "real clock: the longest a servo interval waits for that fresher current "
                             "before it runs on the one held"),
    },
    "building": {
        "mass": ("kg", USER, "the specimen's floor masses"),
        "story_stiffness": ("N/m", USER, "the specimen's initial story stiffnesses"),
        "yield_force": ("N", USER, "story yield shears"),
        "post_yield_ratio": ("–", USER, "post-yield stiffness over initial stiffness, per story"),
        "hysteresis": ("–", USER, "story force-deformation law, per story"),
        "damping_ratio": ("–", USER, "the specimen's own (physical) Rayleigh damping ratio"),
        "noise_seed": ("–", USER, "seed of the instruments' noise"),
        "displacement.sigma": ("m", USER, "displacement transducers' noise standard deviation"),
        "displacement.bias": ("m", USER, "displacement transducers' constant offset"),
        "displacement.range": ("m", USER, "displacement transducers' full scale, ±"),
        "displacement.bits": ("–", USER, "A/D resolution of the displacement channels over ±range (0: none)"),
        "force.sigma": ("N", USER, "load cells' noise standard deviation"),
        "force.bias": ("N", USER, "load cells' constant offset"),
        "force.range": ("N", USER, "load cells' full scale, ±"),
        "force.bits": ("–", USER, "A/D resolution of the force channels over ±range (0: none)"),
    },
    "recorder": {
        "topics": ("–", USER, "topics to record (empty: all; the result's own topics are always recorded)"),
        "output": ("–", LAUNCHER, "the bag directory (pdtm rig: OUT/bag)"),
    },
    "hardware_bridge": {
        "link": ("–", LAUNCHER, "the link to the lab device (pdtm rig --link)"),
        "host": ("–", USER, "the device's address"),
        "port": ("–", LAUNCHER, "the device's port (pdtm rig --plant bridge picks a free one)"),
        "floors": ("–", LAUNCHER, "floors the device must have (0: any)"),
        "resend_timeout": ("s", USER, "UDP, sim clock: resend a frame whose answer has not come in this time"),
        "link_timeout": ("s", USER, "no answer (sim) or no sample (real) for this long: the link has failed"),
        "drop_every": ("–", USER, "UDP fault injection: each end drops every Nth datagram it would send (0: none)"),
        "current_lag_max": ("s", USER, "real clock: the device waits rather than run past the sample its newest "
                            "current answers by more than this"),
        "current_wait_max": ("s", USER, "real clock: the longest a device tick waits for that fresher current "
                             "before it runs on the one held"),
    },
}

class _RosYamlLoader(yaml.SafeLoader):
    """YAML as ROS 2 reads a params file: ``1e-3`` and ``5E+6`` are numbers (PyYAML's YAML 1.1
    rules would make them strings)."""


_RosYamlLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"))


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, name + "."))
        else:
            out[name] = v
    return out


@dataclass
class LabConfig:
    """Validated parameters: ``sections[node][key]`` with shared keys merged into every node."""

    path: str
    shared: dict[str, Any]
    sections: dict[str, dict[str, Any]]

    @property
    def n_floors(self) -> int:
        return _floor_count(self.sections) or 0

    def node(self, name: str) -> dict[str, Any]:
        """Parameters as node ``name`` sees them (shared, then its own section)."""
        merged = dict(self.shared)
        merged.update(self.sections.get(name, {}))
        return merged

    def with_overrides(self, **shared) -> "LabConfig":
        new_shared = dict(self.shared)
        new_shared.update({k: v for k, v in shared.items() if v is not None})
        return validate(self.path, new_shared, {k: dict(v) for k, v in self.sections.items()})

    def to_params_yaml(self) -> str:
        """The config as a ROS 2 params file (what the rig hands to every node)."""
        doc = {SHARED: {"ros__parameters": _nest(self.shared)}}
        for name in NODES:
            if name in self.sections:
                doc[name] = {"ros__parameters": _nest(self.sections[name])}
        return yaml.safe_dump(doc, sort_keys=False)


def _nest(flat: dict[str, Any]) -> dict:
    """Dotted keys to nested mappings; empty lists are left out (ROS cannot type them)."""
    out: dict = {}
    for key, v in flat.items():
        if isinstance(v, list) and not v:
            continue
        parts = key.split(".")
        cur = out
        for p in parts[:-1]:
            cur = cur.setdefault(p, {})
        cur[parts[-1]] = v
    return out


def load_config(path: str | Path) -> LabConfig:
    """Read and validate a params file; raises ConfigError with a one-line message."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{path}: no such config file (try config/two_story_qhyst.yaml)")
    return parse_params(p.read_text(), str(path))


def parse_params(text: str, source: str, partial: bool = False) -> LabConfig:
    """Validate a params file's text.  ``partial``: only the sections it has (e.g. the parameters a
    single node published on /pdtm/test_parameters)."""
    try:
        doc = yaml.load(text, Loader=_RosYamlLoader)
    except yaml.YAMLError as exc:
        line = getattr(getattr(exc, "problem_mark", None), "line", None)
        where = f" line {line + 1}" if line is not None else ""
        raise ConfigError(f"{source}{where}: not valid YAML ({getattr(exc, 'problem', exc)})") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"{source}: expected a ROS 2 params file (a mapping of node names)")
    shared: dict[str, Any] = {}
    sections: dict[str, dict[str, Any]] = {}
    for node, body in doc.items():
        if node not in SCHEMA:
            raise ConfigError(f"{source}: unknown section {node!r}: use {SHARED!r} or one of {', '.join(NODES)}")
        if not isinstance(body, dict) or set(body) != {"ros__parameters"}:
            raise ConfigError(f"{source}: section {node!r} must contain exactly 'ros__parameters'")
        params = _flatten(body["ros__parameters"] or {})
        if node == SHARED:
            shared = params
        else:
            sections[node] = params
    return validate(source, shared, sections, only=tuple(sections) if partial else None)


def _check_number(where: str, v: Any, kind: str, rule) -> float | int:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{where}: expected a number, got {v!r}")
    if isinstance(v, float) and not math.isfinite(v):
        raise ConfigError(f"{where}: must be finite, got {v}")
    if kind == _I and not (isinstance(v, int) or float(v).is_integer()):
        raise ConfigError(f"{where}: expected an integer, got {v!r}")
    if rule == "pos" and not v > 0:
        raise ConfigError(f"{where}: must be > 0, got {v}")
    if rule == "nonneg" and not v >= 0:
        raise ConfigError(f"{where}: must be >= 0, got {v}")
    return int(v) if kind == _I else float(v)


def _floor_count(sections: dict) -> int | None:
    """Number of floors: the length of the first per-floor vector found (building.mass first)."""
    for node in ("building", "pdtc", "actuator_controller", "hydraulic_actuators"):
        for key, (kind, _rule, _default) in SCHEMA[node].items():
            v = sections.get(node, {}).get(key)
            if kind == _V and isinstance(v, list) and v:
                return len(v)
    return None


def validate(path: str, shared: dict, sections: dict, only: tuple[str, ...] | None = None) -> LabConfig:
    """Fill defaults, check every key's type and rule, vector lengths and cross-section rules.

    ``only`` restricts the check to some node sections (a node validates what
    it was given: the shared keys and its own section).
    """
    wanted = NODES if only is None else tuple(only)
    for node in wanted:
        sections.setdefault(node, {})
    n = _floor_count(sections)
    needs_floors = any(kind in (_V, _SV) for node in wanted for (kind, _r, _d) in SCHEMA[node].values())
    if not n and needs_floors:
        raise ConfigError(f"{path}: building.mass: required, a list with one floor mass (kg) per floor")
    checked: dict[str, dict[str, Any]] = {}
    for node, schema in SCHEMA.items():
        if node != SHARED and node not in wanted:
            continue
        given = shared if node == SHARED else sections[node]
        for key in given:
            if key == "use_sim_time" and node != SHARED:
                continue  # rclpy's own parameter, allowed per node
            if key not in schema:
                hint = ", ".join(sorted(schema))
                raise ConfigError(f"{path}: {node}.{key}: unknown key (known: {hint})")
        out = {}
        for key, (kind, rule, default) in schema.items():
            where = f"{path}: {node}.{key}"
            if key not in given:
                if default is None:
                    raise ConfigError(f"{where}: required key missing")
                out[key] = list(default) if isinstance(default, list) else default
                continue
            v = given[key]
            if kind in (_F, _I):
                out[key] = _check_number(where, v, kind, rule)
            elif kind == _S:
                if not isinstance(v, str):
                    v = str(v)
                if isinstance(rule, tuple) and v not in rule:
                    raise ConfigError(f"{where}: {v!r} is not one of {', '.join(rule)}")
                out[key] = v
            elif kind == _B:
                if not isinstance(v, bool):
                    raise ConfigError(f"{where}: expected true or false, got {v!r}")
                out[key] = v
            elif kind in (_V, _SV):
                if not isinstance(v, list) or len(v) != n:
                    raise ConfigError(f"{where}: expected a list of {n} values (one per floor), got {v!r}")
                if kind == _V:
                    out[key] = [_check_number(f"{where}[{i}]", x, _F, rule) for i, x in enumerate(v)]
                else:
                    for i, x in enumerate(v):
                        if x not in rule:
                            raise ConfigError(f"{where}[{i}]: {x!r} is not one of {', '.join(rule)}")
                    out[key] = list(v)
            else:
                if not isinstance(v, list):
                    raise ConfigError(f"{where}: expected a list, got {v!r}")
                out[key] = list(v)
        if node != SHARED and "use_sim_time" in given:
            if not isinstance(given["use_sim_time"], bool):
                raise ConfigError(f"{path}: {node}.use_sim_time: expected true or false")
            out["use_sim_time"] = given["use_sim_time"]
        checked[node] = out
    cfg = LabConfig(path, checked.pop(SHARED), checked)
    _cross_checks(cfg)
    return cfg


def node_config(node: str, params: dict[str, Any], source: str) -> LabConfig:
    """Validate the parameters one node received (shared keys + its own section)."""
    shared = {k: v for k, v in params.items() if k in SCHEMA[SHARED]}
    own = {k: v for k, v in params.items() if k not in SCHEMA[SHARED]}
    return validate(source, shared, {node: own}, only=(node,))


def _cross_checks(cfg: LabConfig) -> None:
    p = cfg.path
    sec = cfg.sections
    chosen = sec.get("recorder", {}).get("topics")
    if chosen:
        available = rig_topic_specs(cfg)
        unknown = [t for t in chosen if t not in available]
        if unknown:
            raise ConfigError(f"{p}: recorder.topics: {unknown} are not rig topics with clock_mode "
                              f"{cfg.shared['clock_mode']} and ac_mode {cfg.shared['ac_mode']} "
                              f"(known: {', '.join(sorted(available))})")
    if "actuator_controller" in sec:
        for peer in sec["actuator_controller"]["watchdog.peers"]:
            if not isinstance(peer, str) or not peer or peer == "actuator_controller":
                raise ConfigError(f"{p}: actuator_controller.watchdog.peers: {peer!r} is not another node's name "
                                  "(leave the key out to watch every node heard from when the test starts)")
    if "actuator_controller" in sec and "hydraulic_actuators" in sec:
        for i, (a, b) in enumerate(zip(sec["actuator_controller"]["kh"], sec["hydraulic_actuators"]["kh"])):
            if abs(a - b) > 1e-9 * abs(b):
                raise ConfigError(f"{p}: actuator_controller.kh[{i}]: the AC's Kh ({a:g} N/m) must equal the "
                                  f"emulated actuators' hydraulic_actuators.kh[{i}] ({b:g} N/m)")
        for key, (cap, unit) in _LIMIT_CAPS.items():
            for i, (a, b) in enumerate(zip(sec["actuator_controller"][key], sec["hydraulic_actuators"][cap])):
                if a > b:
                    raise ConfigError(f"{p}: actuator_controller.{key}[{i}]: {a:g} {unit} exceeds the actuators' "
                                      f"hydraulic_actuators.{cap}[{i}] = {b:g} {unit}; a limit must lie within it")
    hb = sec.get("hardware_bridge")
    if hb is not None:
        if hb["port"] > 65535:
            raise ConfigError(f"{p}: hardware_bridge.port: at most 65535, got {hb['port']}")
        if hb["drop_every"] and hb["link"] != "udp":
            raise ConfigError(f"{p}: hardware_bridge.drop_every: datagram loss is a UDP fault; set link: udp "
                              "or drop_every: 0")
    if "pdtc" not in sec:
        _check_schedule(cfg)
        return
    pd = sec["pdtc"]
    if not (2.0 / 3.0 - 1e-9 <= pd["alpha"] <= 1.0):
        raise ConfigError(f"{p}: pdtc.alpha: must lie in [2/3, 1] for alpha-OS, got {pd['alpha']}")
    _check_schedule(cfg)
    _check_motion_source(cfg)


def _check_schedule(cfg: LabConfig) -> None:
    s, p = cfg.shared, cfg.path
    ticks = s["servo_rate_hz"] * s["ramp_time"]
    if round(ticks) < 1 or abs(ticks - round(ticks)) > 1e-6:
        raise ConfigError(f"{p}: /**.ramp_time: must be a whole number (>= 1) of servo periods "
                          f"(1/{s['servo_rate_hz']:g} s), got {s['ramp_time']} s = {ticks:g} periods")
    hold = s["servo_rate_hz"] * s["hold_time"]
    if abs(hold - round(hold)) > 1e-6:
        raise ConfigError(f"{p}: /**.hold_time: must be a whole number of servo periods "
                          f"(1/{s['servo_rate_hz']:g} s), got {s['hold_time']} s = {hold:g} periods")
    b = cfg.sections.get("building")
    for key in ("displacement.bits", "force.bits"):
        if b and b[key] > 32:
            raise ConfigError(f"{p}: building.{key}: at most 32 bits, got {b[key]}")


def _check_motion_source(cfg: LabConfig) -> None:
    p = cfg.path
    src = cfg.sections["pdtc"]["motion.source"]
    if src not in ("el_centro", "kanai_tajimi"):
        mp = Path(src)
        if not mp.is_absolute():
            mp = Path(p).parent / mp
        if not mp.is_file():
            raise ConfigError(f"{p}: pdtc.motion.source: {src!r} is neither 'el_centro', 'kanai_tajimi' "
                              "nor a readable ground-motion file")
