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
message names the key and the rule.  Every key's SI unit, meaning and who sets it are in
:data:`~pdtm_ros.params.schema.SCHEMA` (docs/configuration.md is generated from it).  A :class:`LabConfig` is frozen: a changed
config is a new one, :meth:`LabConfig.replace`, validated again.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import yaml

# (the schema's names are the config's too: pdtm_ros.params.config.SCHEMA, LAUNCH_ONLY, ...)
from pdtm_ros.params.schema import (_B, _F, _I, _L, _S, _SV, _USER_KEY, _V, LAUNCH_ONLY, LAUNCHER, NODES,  # noqa: F401
                                    SCHEMA, SHARED, USER, Key, launch_only_keys)

# interlock limits of the AC that must stay within what the actuators can do: limit key -> actuator key
_LIMIT_CAPS = {"limits.displacement": ("stroke", "m"), "limits.force": ("f_max", "N"), "limits.current": ("u_max", "A")}


class ConfigError(ValueError):
    """A configuration value is missing, unknown or breaks a rule."""


class _RosYamlLoader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):
    """YAML as ROS 2 reads a params file: ``1e-3`` and ``5E+6`` are numbers (PyYAML's YAML 1.1
    rules would make them strings).  libyaml's parser when PyYAML has it (``CSafeLoader``: the same
    documents, the same constructor and resolvers, parsed in C), else PyYAML's own."""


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


class _Frozen(dict):
    """A section of a :class:`LabConfig`: a dict that refuses changes (a changed config is ``cfg.replace(...)``)."""

    def _refuse(self, *_args, **_kwargs):
        raise TypeError("a LabConfig is frozen: make a changed one with cfg.replace(...)")

    __setitem__ = __delitem__ = update = pop = popitem = clear = setdefault = __ior__ = _refuse

    def __reduce__(self):  # (copy, deepcopy, pickle: a Dask task's config)
        return _Frozen, (dict(self),)


@dataclass(frozen=True)
class LabConfig:
    """Validated parameters: ``sections[node][key]`` with shared keys merged into every node.  Frozen (its
    mappings too): :meth:`replace` gives a changed, validated copy."""

    path: str
    shared: Mapping[str, Any]
    sections: Mapping[str, Mapping[str, Any]]

    def __post_init__(self):
        object.__setattr__(self, "shared", _Frozen(self.shared))
        object.__setattr__(self, "sections", _Frozen({k: _Frozen(v) for k, v in self.sections.items()}))

    @property
    def n_floors(self) -> int:
        return _floor_count(self.sections) or 0

    def node(self, name: str) -> dict[str, Any]:
        """Parameters as node ``name`` sees them (shared, then its own section)."""
        merged = dict(self.shared)
        merged.update(self.sections.get(name, {}))
        return merged

    def replace(self, **changes) -> "LabConfig":
        """A new config, validated again: a shared key by its name (``ramp_time=0.05``), a node's keys by the
        section's name (``pdtc={"motion.duration": 0.5}``: the keys given change, the others stay).  The
        launch-only keys too (what the launcher passes).  This one is left as it is."""
        shared = dict(self.shared)
        sections = {k: dict(v) for k, v in self.sections.items()}
        for name, value in changes.items():
            if name in NODES:
                if not isinstance(value, Mapping):
                    raise TypeError(f"replace({name}=...): the section's keys to change, as a mapping")
                sections.setdefault(name, {}).update(value)
            else:
                shared[name] = value
        only = None if set(NODES) <= set(sections) else tuple(sections)
        return validate(self.path, shared, sections, only=only)

    def with_overrides(self, **shared) -> "LabConfig":
        """:meth:`replace` of shared keys, those given as None left as they are."""
        return self.replace(**{k: v for k, v in shared.items() if v is not None})

    def to_params_yaml(self, launch_keys: bool = True) -> str:
        """The config as a ROS 2 params file (what the rig hands to every node); ``launch_keys`` False: a test's
        config, without the keys only the launcher sets (a file for a pdtm command)."""
        def keep(section: str, d: Mapping) -> dict:
            return {k: v for k, v in d.items() if launch_keys or SCHEMA[section].get(k, _USER_KEY).who != LAUNCH_ONLY}

        doc = {SHARED: {"ros__parameters": _nest(keep(SHARED, self.shared))}}
        for name in NODES:
            if name in self.sections:
                doc[name] = {"ros__parameters": _nest(keep(name, self.sections[name]))}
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
    """Read and validate a params file as the nodes read it (launch-only keys allowed); raises ConfigError with
    a one-line message."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{path}: no such config file (try config/two_story_qhyst.yaml)")
    return parse_params(p.read_text(), str(path))


def load_test_config(path: str | Path) -> LabConfig:
    """Read and validate a test's config as a ``pdtm`` command takes it: the user's schema, without the keys
    only the launcher sets (:data:`LAUNCH_ONLY`: a ConfigError names the option that sets it)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{path}: no such config file (try config/two_story_qhyst.yaml)")
    return parse_params(p.read_text(), str(path), user=True)


def parse_params(text: str, source: str, partial: bool = False, user: bool = False) -> LabConfig:
    """Validate a params file's text.  ``partial``: only the sections it has (e.g. the parameters a
    single node published on /pdtm/test_parameters).  ``user``: a test's config (see load_test_config)."""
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
        if user:
            for key in params:
                entry = SCHEMA[node].get(key)
                if entry is not None and entry.who == LAUNCH_ONLY:
                    raise ConfigError(f"{source}: {node}.{key}: set by the launcher, not by the test's config "
                                      f"({entry.doc}); remove it from the file")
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
        for key, entry in SCHEMA[node].items():
            v = sections.get(node, {}).get(key)
            if entry.kind == _V and isinstance(v, list) and v:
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
    needs_floors = any(e.kind in (_V, _SV) for node in wanted for e in SCHEMA[node].values())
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
        for key, (kind, rule, default, *_doc) in schema.items():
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
        from pdtm_ros.interfaces import rig_topic_specs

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
