"""Tests for pdtm_ros.params.config: the shipped params file loads, every rule fails loudly and clearly.

Bad configs are made by loading the shipped YAML, mutating it and dumping it to
``tmp_path``; every failure must be a :class:`ConfigError` whose message is one
line and names the offending key.
"""
from __future__ import annotations

import copy
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a source tree without install
    sys.path.insert(0, str(ROOT))

from pdtm_ros.params import assembly  # noqa: E402
from pdtm_ros.params.config import NODES, SCHEMA, SHARED, ConfigError, load_config  # noqa: E402
from pdtm_ros.params.config import LabConfig as Config  # noqa: E402
from pdtm_ros.core.integrators import explicit_newmark_limit  # noqa: E402

SHIPPED = ROOT / "config" / "two_story_qhyst.yaml"


# --------------------------------------------------------------------------- helpers

def shipped_doc() -> dict:
    return yaml.safe_load(SHIPPED.read_text())


def params(doc: dict, section: str) -> dict:
    body = doc[section]
    if body.get("ros__parameters") is None:  # an empty section ("ros__parameters:" with nothing under it)
        body["ros__parameters"] = {}
    return body["ros__parameters"]


def dump(doc: dict, tmp_path: Path, name: str = "test.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


def set_key(doc: dict, section: str, dotted: str, value) -> dict:
    """Set ``section``'s parameter ``dotted`` (e.g. 'motion.source') in a params doc; returns doc."""
    cur = params(doc, section)
    parts = dotted.split(".")
    for part in parts[:-1]:
        cur = cur.setdefault(part, {})
    cur[parts[-1]] = value
    return doc


def del_key(doc: dict, section: str, dotted: str) -> dict:
    cur = params(doc, section)
    parts = dotted.split(".")
    for part in parts[:-1]:
        cur = cur[part]
    del cur[parts[-1]]
    return doc


def config_error(path: Path) -> str:
    """load_config(path) must raise ConfigError; returns its message after checking it is one line."""
    with pytest.raises(ConfigError) as info:
        load_config(path)
    return one_line(info.value)


def one_line(exc: BaseException) -> str:
    msg = str(exc)
    assert msg.strip(), "empty error message"
    assert "\n" not in msg, f"multi-line error message: {msg!r}"
    return msg


def bad(tmp_path: Path, section: str, dotted: str, value) -> str:
    return config_error(dump(set_key(shipped_doc(), section, dotted, value), tmp_path))


# --------------------------------------------------------------------------- the shipped config

def test_shipped_config_loads():
    cfg = load_config(SHIPPED)
    assert isinstance(cfg, Config)
    assert cfg.n_floors == 2
    assert cfg.shared["servo_rate_hz"] == 1024.0
    assert cfg.shared["time_step"] == 0.01
    # 64 + 96 servo periods per PsD step
    assert round(cfg.shared["ramp_time"] * 1024) == 64
    assert round(cfg.shared["hold_time"] * 1024) == 96
    assert cfg.sections["pdtc"]["integrator"] == "explicit_newmark"
    assert cfg.sections["pdtc"]["motion.source"] == "el_centro"
    assert cfg.sections["pdtc"]["motion.duration"] == 20.0
    assert cfg.sections["building"]["hysteresis"] == ["qhyst", "qhyst"]
    assert cfg.sections["building"]["displacement.bits"] == 18
    assert isinstance(cfg.sections["building"]["displacement.bits"], int)
    assert cfg.sections["building"]["mass"] == [30000.0, 30000.0]
    # defaults are filled in (motion.units is not in the shipped file)
    assert cfg.sections["pdtc"]["motion.units"] == "g"
    assert cfg.shared["use_sim_time"] is False
    # every schema key is present after validation
    for node, schema in SCHEMA.items():
        got = cfg.shared if node == SHARED else cfg.sections[node]
        assert set(got) == set(schema), node


def test_node_view_merges_shared_parameters():
    cfg = load_config(SHIPPED)
    pd = cfg.node("pdtc")
    assert pd["time_step"] == 0.01 and pd["integrator"] == "explicit_newmark"
    b = cfg.node("building")
    assert b["servo_rate_hz"] == 1024.0 and b["mass"] == [30000.0, 30000.0]


def test_shipped_config_passes_the_loop_checks():
    cfg = load_config(SHIPPED)
    design = assembly.check_loop(cfg)
    assert np.all(design.condition5) and design.sampled_stable
    integ = assembly.make_integrator_from(cfg)
    assert integ.name == "explicit_newmark"


# --------------------------------------------------------------------------- unknown keys and sections

@pytest.mark.parametrize("section, key", [
    (SHARED, "servo_rate"),
    ("pdtc", "integrater"),
    ("pdtc", "motion.sorce"),
    ("actuator_controller", "gain"),
    ("hydraulic_actuators", "kv"),
    ("building", "masses"),
    ("building", "force.sigmas"),
    ("recorder", "topic"),
])
def test_unknown_key_in_any_section(tmp_path, section, key):
    msg = bad(tmp_path, section, key, 1.0)
    assert f"{section}.{key}" in msg
    assert "unknown key" in msg


def test_unknown_section(tmp_path):
    doc = shipped_doc()
    doc["pdtcc"] = {"ros__parameters": {"mass": [1.0, 1.0]}}
    msg = config_error(dump(doc, tmp_path))
    assert "unknown section" in msg and "'pdtcc'" in msg


def test_section_without_ros_parameters(tmp_path):
    doc = shipped_doc()
    doc["building"] = dict(params(doc, "building"))  # forgot the ros__parameters level
    msg = config_error(dump(doc, tmp_path))
    assert "'building'" in msg and "ros__parameters" in msg


# --------------------------------------------------------------------------- vectors

@pytest.mark.parametrize("section, key", [
    ("pdtc", "mass"),
    ("pdtc", "story_stiffness"),
    ("actuator_controller", "gd"),
    ("actuator_controller", "gf"),
    ("hydraulic_actuators", "kh"),
    ("hydraulic_actuators", "stroke"),
    ("building", "story_stiffness"),
    ("building", "yield_force"),
    ("building", "hysteresis"),
    ("building", "displacement.sigma"),
    ("building", "force.range"),
])
@pytest.mark.parametrize("change", ["longer", "shorter", "scalar"])
def test_wrong_vector_length(tmp_path, section, key, change):
    doc = shipped_doc()
    cur = params(doc, section)
    for part in key.split(".")[:-1]:
        cur = cur[part]
    leaf = key.split(".")[-1]
    v = cur[leaf]
    cur[leaf] = {"longer": v + [v[0]], "shorter": v[:1], "scalar": v[0]}[change]
    msg = config_error(dump(doc, tmp_path))
    assert f"{section}.{key}" in msg
    assert "list of 2 values" in msg


def test_building_mass_defines_the_floor_count(tmp_path):
    """Three building floors: every two-entry vector elsewhere is now the wrong length."""
    doc = shipped_doc()
    params(doc, "building")["mass"] = [1.0e4, 1.0e4, 1.0e4]
    msg = config_error(dump(doc, tmp_path))
    assert "list of 3 values" in msg


@pytest.mark.parametrize("value", [[], None, 30000.0])
def test_building_mass_required_as_a_list(tmp_path, value):
    msg = bad(tmp_path, "building", "mass", value)
    assert "building.mass" in msg


@pytest.mark.parametrize("section, key", [
    ("pdtc", "mass"), ("pdtc", "story_stiffness"), ("building", "mass"), ("building", "story_stiffness"),
])
@pytest.mark.parametrize("floor, value", [(0, 0.0), (1, -1.0e3)])
def test_non_positive_mass_or_stiffness(tmp_path, section, key, floor, value):
    doc = shipped_doc()
    params(doc, section)[key][floor] = value
    msg = config_error(dump(doc, tmp_path))
    assert f"{section}.{key}[{floor}]" in msg
    assert "must be > 0" in msg


def test_bad_hysteresis_choice(tmp_path):
    msg = bad(tmp_path, "building", "hysteresis", ["qhyst", "plastic"])
    assert "building.hysteresis[1]" in msg and "'plastic'" in msg and "qhyst" in msg


def test_negative_nonneg_value(tmp_path):
    msg = bad(tmp_path, "hydraulic_actuators", "valve_tau", [0.002, -0.001])
    assert "hydraulic_actuators.valve_tau[1]" in msg and ">= 0" in msg


# --------------------------------------------------------------------------- numbers

@pytest.mark.parametrize("section, key, value", [
    (SHARED, "time_step", math.nan),
    (SHARED, "servo_rate_hz", math.inf),
    ("pdtc", "damping_ratio", math.nan),
    ("pdtc", "mass", [30000.0, math.nan]),
    ("building", "force.sigma", [math.nan, 200.0]),
    ("hydraulic_actuators", "kh", [-math.inf, 1.2e9]),
])
def test_nan_or_inf_rejected(tmp_path, section, key, value):
    path = dump(set_key(shipped_doc(), section, key, value), tmp_path)
    assert ".nan" in path.read_text() or ".inf" in path.read_text()  # really the YAML literal
    msg = config_error(path)
    assert f"{section}.{key}" in msg
    assert "finite" in msg


def test_yaml_nan_literal_in_hand_written_file(tmp_path):
    text = SHIPPED.read_text().replace("time_step: 0.01 ", "time_step: .nan ")
    assert ".nan" in text
    p = tmp_path / "nan.yaml"
    p.write_text(text)
    msg = config_error(p)
    assert "/**.time_step" in msg and "finite" in msg


@pytest.mark.parametrize("section, key, value", [
    (SHARED, "time_step", "fast"),
    (SHARED, "ramp_time", "0.0625"),
    ("pdtc", "alpha", "two thirds"),
    ("pdtc", "mass", [30000.0, "heavy"]),
    ("pdtc", "motion.scale", "1.0"),
    ("building", "displacement.bits", "18"),
    ("building", "noise_seed", [1]),
    ("actuator_controller", "gd", [30.0, True]),
])
def test_string_or_other_non_number_where_a_number_is_expected(tmp_path, section, key, value):
    msg = bad(tmp_path, section, key, value)
    assert f"{section}.{key}" in msg
    assert "expected a number" in msg


def test_integer_key_rejects_fraction(tmp_path):
    msg = bad(tmp_path, "building", "force.bits", 12.5)
    assert "building.force.bits" in msg and "integer" in msg


def test_too_many_adc_bits(tmp_path):
    msg = bad(tmp_path, "building", "displacement.bits", 48)
    assert "building.displacement.bits" in msg and "32" in msg


def test_bool_key_rejects_string(tmp_path):
    msg = bad(tmp_path, SHARED, "use_sim_time", "yes please")
    assert "/**.use_sim_time" in msg and "true or false" in msg


@pytest.mark.parametrize("section, key, value", [
    ("pdtc", "integrator", "runge_kutta"),
    (SHARED, "ramp_shape", "square"),
    ("pdtc", "motion.units", "ft/s2"),
])
def test_choice_keys(tmp_path, section, key, value):
    msg = bad(tmp_path, section, key, value)
    assert f"{section}.{key}" in msg and repr(value) in msg and "not one of" in msg


def test_alpha_outside_range(tmp_path):
    msg = bad(tmp_path, "pdtc", "alpha", 0.5)
    assert "pdtc.alpha" in msg and "2/3" in msg


def test_required_key_missing(tmp_path):
    msg = config_error(dump(del_key(shipped_doc(), SHARED, "time_step"), tmp_path))
    assert "/**.time_step" in msg and "required" in msg


# --------------------------------------------------------------------------- servo periods

@pytest.mark.parametrize("ramp", [0.063, 0.0625 + 0.5 / 1024, 0.0001])
def test_ramp_time_not_a_whole_number_of_servo_periods(tmp_path, ramp):
    msg = bad(tmp_path, SHARED, "ramp_time", ramp)
    assert "/**.ramp_time" in msg
    assert "whole number" in msg and "servo period" in msg


def test_ramp_time_checked_against_the_servo_rate(tmp_path):
    # 0.0625 s is 64 periods at 1024 Hz but 62.5 at 1000 Hz
    msg = bad(tmp_path, SHARED, "servo_rate_hz", 1000.0)
    assert "/**.ramp_time" in msg and "62.5" in msg


def test_ramp_time_of_whole_periods_accepted(tmp_path):
    cfg = load_config(dump(set_key(shipped_doc(), SHARED, "ramp_time", 96 / 1024), tmp_path))
    assert round(cfg.shared["ramp_time"] * 1024) == 96


def test_hold_time_not_a_whole_number_of_servo_periods(tmp_path):
    msg = bad(tmp_path, SHARED, "hold_time", 0.09)
    assert "/**.hold_time" in msg and "whole number" in msg


def test_zero_ramp_time_rejected(tmp_path):
    msg = bad(tmp_path, SHARED, "ramp_time", 0.0)
    assert "/**.ramp_time" in msg and "> 0" in msg


# --------------------------------------------------------------------------- condition (5)

@pytest.mark.parametrize("gd, gf, floor", [
    ([30.0, 30.0], [2.0e-8, 7.0e-8], 1),   # Kh Gf = 24 < Gd = 30 on floor 1
    ([30.0, 90.0], [7.0e-8, 7.0e-8], 2),   # Gd = 90 > Kh Gf = 84 on floor 2
    ([0.0, 30.0], [7.0e-8, 7.0e-8], 1),    # Gd > 0 fails
])
def test_condition_5_violation(tmp_path, gd, gf, floor):
    doc = shipped_doc()
    params(doc, "actuator_controller").update(gd=gd, gf=gf)
    cfg = load_config(dump(doc, tmp_path))  # a per-key valid file: (5) is an assembly check
    design = assembly.loop_design(cfg)
    assert not design.condition5[floor - 1]
    with pytest.raises(ConfigError) as info:
        assembly.check_loop(cfg)
    msg = one_line(info.value)
    assert "condition (5)" in msg and f"floor {floor}" in msg and "actuator_controller" in msg
    with pytest.raises(ConfigError) as info:
        assembly.make_test(cfg, "realistic")
    assert "condition (5)" in one_line(info.value)
    # the ideal AC has no servo loop, so the same gains do not matter there
    test = assembly.make_test(cfg, "ideal")
    assert test.actuators is None


def test_condition_5_boundary(tmp_path):
    """Kh Gf == Gd is not 'Kh Gf > Gd'; a hair above passes (5)."""
    doc = shipped_doc()
    params(doc, "actuator_controller").update(gd=[84.0, 30.0], gf=[7.0e-8, 7.0e-8])
    cfg = load_config(dump(doc, tmp_path))
    assert not assembly.loop_design(cfg).condition5[0]
    params(doc, "actuator_controller").update(gd=[83.0, 30.0])
    cfg = load_config(dump(doc, tmp_path))
    assert assembly.loop_design(cfg).condition5[0]


# --------------------------------------------------------------------------- T_e stability

def test_unstable_time_step_for_explicit_newmark(tmp_path):
    cfg0 = load_config(SHIPPED)
    m, c, k = assembly.pdtc_matrices(cfg0)
    limit = explicit_newmark_limit(m, k, c)
    w_max = float(np.sqrt(np.max(np.linalg.eigvals(np.linalg.solve(m, k)).real)))
    te = 0.05
    assert te * w_max > 2.0 and te > limit
    cfg = load_config(dump(set_key(shipped_doc(), SHARED, "time_step", te), tmp_path))
    with pytest.raises(ConfigError) as info:
        assembly.make_integrator_from(cfg)
    msg = one_line(info.value)
    assert "/**.time_step" in msg
    assert "stability limit" in msg and f"{limit:.6g}" in msg
    assert "> 2" in msg
    with pytest.raises(ConfigError):
        assembly.make_test(cfg, "ideal")


def test_stable_time_step_just_below_the_limit(tmp_path):
    cfg = load_config(dump(set_key(shipped_doc(), SHARED, "time_step", 0.045), tmp_path))
    assert assembly.make_integrator_from(cfg).dt == 0.045


def test_alpha_os_accepts_a_large_time_step(tmp_path):
    doc = set_key(shipped_doc(), SHARED, "time_step", 0.05)
    set_key(doc, "pdtc", "integrator", "alpha_os")
    cfg = load_config(dump(doc, tmp_path))
    assert assembly.make_integrator_from(cfg).name == "alpha_os"


# --------------------------------------------------------------------------- motion source

@pytest.mark.parametrize("source", ["no_such_record.AT2", "/definitely/not/here.csv", "elcentro"])
def test_non_existent_motion_file(tmp_path, source):
    msg = bad(tmp_path, "pdtc", "motion.source", source)
    assert "pdtc.motion.source" in msg and repr(source) in msg


def test_relative_motion_file_resolves_next_to_the_config(tmp_path):
    t = np.arange(0, 1.0, 0.01)
    acc = np.round(0.1 * np.sin(2 * np.pi * 2 * t), 6)
    rows = "\n".join(f"{ti:.2f},{ai:.6f}" for ti, ai in zip(t, acc))
    (tmp_path / "quake.csv").write_text("time,accel\n" + rows + "\n")
    cfg = load_config(dump(set_key(shipped_doc(), "pdtc", "motion.source", "quake.csv"), tmp_path))
    motion = assembly.make_motion(cfg)
    assert motion.npts == len(t)
    assert motion.pga == pytest.approx(np.abs(acc).max() * 9.80665, rel=1e-9)


def test_unreadable_motion_file_surfaces_as_config_error(tmp_path):
    (tmp_path / "quake.csv").write_text("time,accel\n0,0.1\n0.01,oops\n")
    cfg = load_config(dump(set_key(shipped_doc(), "pdtc", "motion.source", "quake.csv"), tmp_path))
    with pytest.raises(ConfigError) as info:
        assembly.make_motion(cfg)
    msg = one_line(info.value)
    assert "pdtc.motion" in msg and "quake.csv" in msg and "'oops'" in msg


# --------------------------------------------------------------------------- file-level errors

def test_missing_config_file(tmp_path):
    msg = config_error(tmp_path / "absent.yaml")
    assert "absent.yaml" in msg and "no such config file" in msg


def test_invalid_yaml(tmp_path):
    p = tmp_path / "broken.yaml"
    p.write_text("/**:\n  ros__parameters:\n    time_step: [0.01\n")
    msg = config_error(p)
    assert "broken.yaml" in msg and "YAML" in msg


def test_not_a_mapping(tmp_path):
    p = tmp_path / "list.yaml"
    p.write_text("- 1\n- 2\n")
    assert "ROS 2 params file" in config_error(p)


# --------------------------------------------------------------------------- round trip

def _assert_same(a: Config, b: Config):
    assert a.shared == b.shared
    assert a.sections == b.sections


def test_to_params_yaml_round_trips(tmp_path):
    cfg = load_config(SHIPPED)
    text = cfg.to_params_yaml()
    doc = yaml.safe_load(text)
    assert list(doc) == [SHARED, *NODES]
    assert all(set(body) == {"ros__parameters"} for body in doc.values())
    # dotted keys are ROS parameter namespaces again
    assert params(doc, "pdtc")["motion"]["source"] == "el_centro"
    assert params(doc, "building")["force"]["bits"] == 18
    p = tmp_path / "roundtrip.yaml"
    p.write_text(text)
    again = load_config(p)
    _assert_same(cfg, again)
    assert again.to_params_yaml() == text


def test_to_params_yaml_round_trips_non_default_values(tmp_path):
    doc = shipped_doc()
    set_key(doc, "pdtc", "integrator", "alpha_os")
    set_key(doc, "pdtc", "alpha", 0.8)
    set_key(doc, "pdtc", "motion.source", "kanai_tajimi")
    set_key(doc, "pdtc", "motion.seed", 7)
    del_key(doc, "pdtc", "motion.component")
    set_key(doc, SHARED, "ramp_shape", "linear")
    set_key(doc, SHARED, "hold_time", 0.0)
    set_key(doc, "building", "hysteresis", ["bilinear", "elastic"])
    set_key(doc, "recorder", "topics", ["/clock", "/pdtc/command"])
    cfg = load_config(dump(doc, tmp_path, "a.yaml"))
    p = tmp_path / "b.yaml"
    p.write_text(cfg.to_params_yaml())
    again = load_config(p)
    _assert_same(cfg, again)
    assert again.sections["pdtc"]["alpha"] == 0.8
    assert again.sections["recorder"]["topics"] == ["/clock", "/pdtc/command"]


def test_defaults_are_not_shared_between_configs(tmp_path):
    """Mutating one loaded config must not leak into the next (e.g. a shared default list)."""
    doc = shipped_doc()
    params(doc, "recorder").pop("topics", None)  # recorder.topics comes from the schema default
    path = dump(doc, tmp_path)
    a = load_config(path)
    assert a.sections["recorder"]["topics"] == []
    a.sections["recorder"]["topics"].append("/leak")
    b = load_config(path)
    assert b.sections["recorder"]["topics"] == []
    assert SCHEMA["recorder"]["topics"][2] == []


def test_with_overrides_revalidates():
    cfg = load_config(SHIPPED)
    faster = cfg.with_overrides(ramp_time=32 / 1024)
    assert round(faster.shared["ramp_time"] * 1024) == 32
    assert cfg.shared["ramp_time"] == 0.0625  # original untouched
    with pytest.raises(ConfigError) as info:
        cfg.with_overrides(ramp_time=0.001)
    assert "/**.ramp_time" in one_line(info.value)
    copy.deepcopy(cfg)  # plain data, copyable


def test_exponent_without_decimal_point_is_a_number_as_in_ros(tmp_path):
    """ROS 2 reads `1e-10` as a double; so must the loader (PyYAML alone would give a string)."""
    text = SHIPPED.read_text().replace("leakage: [1.0e-10, 1.0e-10]", "leakage: [1e-10, 1E-10]")
    assert "leakage: [1e-10, 1E-10]" in text
    path = tmp_path / "exp.yaml"
    path.write_text(text)
    cfg = load_config(path)
    assert cfg.sections["hydraulic_actuators"]["leakage"] == [1e-10, 1e-10]


def test_a_config_is_frozen_and_replace_gives_a_validated_copy():
    cfg = load_config(SHIPPED)
    with pytest.raises(TypeError):
        cfg.sections["pdtc"]["motion.duration"] = 1.0
    with pytest.raises(TypeError):
        cfg.shared["ramp_time"] = 1.0
    short = cfg.replace(ramp_time=32 / 1024, pdtc={"motion.duration": 1.0})
    assert short.sections["pdtc"]["motion.duration"] == 1.0 and round(short.shared["ramp_time"] * 1024) == 32
    assert cfg.sections["pdtc"]["motion.duration"] == 20.0 and cfg.shared["ramp_time"] == 0.0625  # left as it was
    assert short.sections["pdtc"]["integrator"] == cfg.sections["pdtc"]["integrator"]  # the other keys stay
    with pytest.raises(ConfigError) as info:
        cfg.replace(pdtc={"motion.duration": -1.0})
    assert "pdtc.motion.duration" in one_line(info.value)


def test_a_tests_config_may_not_hold_the_launchers_keys(tmp_path):
    from pdtm_ros.params.config import launch_only_keys, load_test_config

    assert set(launch_only_keys()) == {(SHARED, "clock_mode"), ("pdtc", "checkpoint"), ("pdtc", "resume"),
                                       ("recorder", "output"), ("hardware_bridge", "port")}
    assert load_test_config(SHIPPED).shared["clock_mode"] == "sim"  # (the launcher's default until it sets it)
    for section, key, value in ((SHARED, "clock_mode", "real"), ("hardware_bridge", "port", 5000)):
        path = dump(set_key(shipped_doc(), section, key, value), tmp_path, f"{key}.yaml")
        assert load_config(path)  # a params file as the nodes read it: allowed
        with pytest.raises(ConfigError) as info:
            load_test_config(path)
        assert f"{section}.{key}: set by the launcher" in one_line(info.value)
    text = load_config(SHIPPED).replace(clock_mode="real").to_params_yaml(launch_keys=False)
    assert "clock_mode" not in text and load_test_config(dump(yaml.safe_load(text), tmp_path, "back.yaml"))
