"""Lab safety: interlocks and the safe hold (core), boundary validation, watchdogs, e-stop, pause/resume.

Core tests drive the servo loop of the shipped test with a :class:`ServoGuard`; rig tests start real
rclpy node processes (``pdtm rig``, or the launcher's RigRun where the launcher would stop the rig
first) each in its own DDS domain (``ros_env``), and talk to them with the operator commands.

Stated numbers: a limit trips on the first DAQ sample beyond it (0 ticks late); the hold target
reaches the hold position ``trip_ramp_time`` (128 ticks) after the trip; 224 ticks after it (ramp +
the step's hold ticks) the valve currents are below 1 % of the test's peak and the sim rig's AC stops.
"""
from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import yaml

from conftest import CONFIG, ROOT, pdtm, project_processes
from pdtm_ros import assembly
from pdtm_ros.bag import custom_data, deserialize, read_messages
from pdtm_ros.config import ConfigError, load_config
from pdtm_ros.core.interlocks import LIMITS
from pdtm_ros.core.psd_test import run_realistic
from pdtm_ros.history import history_from_bag

RAMP, SETTLE = 128, 96  # trip_ramp_time 0.125 s and hold_time 0.09375 s at 1024 Hz


# --------------------------------------------------------------------------- core: limits and the hold

def _quiet_config(duration: float = 3.0):
    """The shipped test, noise-free instruments (the hold's smoothness is then the law's, not the noise's)."""
    cfg = load_config(CONFIG)
    cfg.sections["pdtc"]["motion.duration"] = duration
    b = cfg.sections["building"]
    b["displacement.sigma"], b["force.sigma"] = [0.0, 0.0], [0.0, 0.0]
    return cfg


@pytest.fixture(scope="module")
def quiet_reference():
    cfg = _quiet_config()
    return cfg, run_realistic(assembly.make_test(cfg, "realistic"))


def _servo_quantity(servo, name):
    return {"displacement": np.abs(servo["x_meas"]), "force": np.abs(servo["f_meas"]),
            "tracking_error": np.abs(servo["d_cmd"] - servo["x_meas"]), "current": np.abs(servo["u"])}[name]


def _first_violation(servo, name, limit, ticks_per_step):
    """The first servo tick whose check fails, from the unguarded run's history (plain numpy): every
    tick's sample, command and output, and at each step boundary the sample against the step's end."""
    bad = np.flatnonzero((_servo_quantity(servo, name) > limit).any(axis=1))
    first = int(bad[0]) if len(bad) else None
    if name == "tracking_error":
        k = np.arange(ticks_per_step, len(servo["u"]), ticks_per_step)
        end = np.abs(servo["d_cmd"][k - 1] - servo["x_meas"][k]) > limit
        kb = k[end.any(axis=1)]
        if len(kb) and (first is None or kb[0] < first):
            first = int(kb[0])
    return first


@pytest.mark.parametrize("name", LIMITS)
def test_each_limit_trips_on_the_first_sample_beyond_it_and_holds(quiet_reference, name):
    cfg0, ref = quiet_reference
    limit = 0.5 * _servo_quantity(ref.servo, name).max(axis=0)  # reached in the strong motion
    cfg = copy.deepcopy(cfg0)
    cfg.sections["actuator_controller"][f"limits.{name}"] = limit.tolist()
    test = assembly.make_test(cfg, "realistic")
    guard = assembly.make_guard(cfg, test.controller)
    hist = run_realistic(test, guard=guard)
    expected = _first_violation(ref.servo, name, limit, test.schedule.ticks)
    trip = hist.trip
    assert trip is not None and trip.cause == name, trip
    assert trip.tick == expected  # 0 ticks late
    assert trip.value > trip.limit == limit[trip.floor - 1]
    k = trip.tick
    servo = hist.servo
    # everything before the trip is the unguarded run's
    for key in ("u", "x_meas", "f_meas", "d_cmd"):
        np.testing.assert_array_equal(servo[key][:k], ref.servo[key][:k])
    # the steps integrated are those completed before the trip; the hold goes to the last one's command
    done = len(hist.d) - 1
    assert done == k // test.schedule.ticks
    np.testing.assert_array_equal(guard.hold_position, hist.d_cmd[-1])
    # the hold: target at the hold position after RAMP ticks and there to the end; RAMP + SETTLE ticks in all
    assert len(servo["u"]) == k + RAMP + SETTLE
    np.testing.assert_array_equal(servo["d_cmd"][k + RAMP - 1:], np.tile(hist.d_cmd[-1], (SETTLE + 1, 1)))
    # no step change of current: at the trip and through the hold, no tick-to-tick change larger than the
    # test's own ramps make (x3), far below the jump of going to the hold target at once
    du = np.abs(np.diff(servo["u"], axis=0))
    normal = du[: k - 1].max()
    jump = (np.asarray(cfg.sections["actuator_controller"]["gd"]) * np.abs(ref.servo["d_cmd"][k] - hist.d_cmd[-1])).max()
    assert np.abs(servo["u"][k] - ref.servo["u"][k]).max() <= 1e-3 * max(jump, normal)  # the trip tick: eq. (1)'s
    assert du[k - 1:].max() <= 3 * normal
    assert du[k - 1:].max() < 0.25 * jump or jump < normal
    # held: the valves nearly closed and the specimen still at the end
    assert np.abs(servo["u"][-1]).max() < 0.01 * np.abs(ref.servo["u"]).max()
    moved = np.abs(servo["x_true"][-1] - servo["x_true"][-32]).max()
    assert moved < 0.01 * max(np.abs(servo["x_true"][k] - hist.d_cmd[-1]).max(), 1e-4)


def test_armed_guard_changes_nothing():
    """With the shipped limits nothing trips: the guarded reference equals the bare one bit for bit."""
    cfg = load_config(CONFIG)
    cfg.sections["pdtc"]["motion.duration"] = 1.0
    bare = run_realistic(assembly.make_test(cfg, "realistic"))
    test = assembly.make_test(cfg, "realistic")
    guarded = run_realistic(test, guard=assembly.make_guard(cfg, test.controller))
    assert guarded.trip is None
    for key in ("d", "v", "a", "x_meas", "f_meas", "d_cmd"):
        np.testing.assert_array_equal(getattr(guarded, key), getattr(bare, key))
    for key, v in bare.servo.items():
        np.testing.assert_array_equal(guarded.servo[key], v)


def _guard(ramp=8):
    cfg = load_config(CONFIG)
    guard = assembly.make_guard(cfg)
    guard.ramp = type(guard.ramp)(ramp, 0, "cosine")
    return guard


def test_reset_only_once_every_cause_is_gone():
    g = _guard()
    z = np.zeros(2)
    x, f = np.array([0.001, 0.002]), np.array([1e4, 2e4])
    g.current(x, f, x)
    g.hold_position = np.array([0.0005, 0.001])
    assert g.reset_blockers(x, f) == []  # armed: nothing to clear
    far = np.array([0.3, 0.002])  # beyond the 0.2 m displacement limit
    g.current(far, f, far)
    assert g.trip.cause == "displacement" and g.trip.floor == 1 and g.trip.tick == 1
    assert "hold ramp in progress" in g.reset_blockers(far, f)[0]
    for _ in range(8):
        g.current(far, f, None)
    assert "displacement still beyond" in g.reset_blockers(far, f)[0]
    assert "current still beyond" in g.reset_blockers(x, f)[0]  # the last output, from the far sample
    g.current(x, f, None)
    assert g.reset_blockers(x, f) == []
    assert g.trip_now("estop", "second cause", 99) is False and g.trip.cause == "displacement"  # first kept
    g.reset()
    assert g.trip is None and g.trips == 1
    np.testing.assert_array_equal(g.target, g.hold_position)
    # an e-stop: the hold starts from the last target
    g.current(x, f, x)
    assert g.trip_now("estop", "e-stop: test", 5)
    u = g.current(x, f, None).copy()
    np.testing.assert_allclose(g.target, x + (g.hold_position - x) * g.ramp._fractions[0])
    assert np.isfinite(u).all() and g.trips == 2
    # a non-finite sample is never within a limit
    g.reset()
    g.current(np.array([np.nan, 0.0]), z, z)
    assert g.trip.cause == "displacement"


def test_lost_feedback_closes_the_valves_then_reacquires_bumplessly():
    g = _guard(ramp=10)
    x, f = np.array([0.001, 0.002]), np.array([1e4, 2e4])
    u0 = g.current(x, f, x + 0.0005).copy()
    assert g.lose_feedback("DAQ stale", 3)
    outs = [g.current(x, f, None).copy() for _ in range(12)]
    assert g.trip.cause == "watchdog"
    steps = np.abs(np.diff(np.vstack([u0, *outs]), axis=0))
    assert steps.max() <= np.abs(u0).max() * 0.2  # a cosine ramp over 10 ticks, no step
    np.testing.assert_array_equal(outs[-1], 0.0)
    assert "no DAQ feedback" in g.reset_blockers(x, f)[0]
    g.regain_feedback(x, f)
    u = g.current(x, f, None)
    jump = (g.gd * np.abs(x + g.gf * f / g.gd - g.hold_position)).max()  # eq. (1) straight on the hold target
    assert np.abs(u).max() <= 0.03 * jump  # bumpless: from zero along the ramp (first of 10 ticks: 2.4 %)
    for _ in range(10):
        g.current(x, f, None)
    assert g.reset_blockers(x, f) == []


def _doc():
    return yaml.safe_load(CONFIG.read_text())


@pytest.mark.parametrize("key,value,needle", [
    ("limits.current", [0.2, 0.08], "exceeds the actuators' hydraulic_actuators.u_max[0]"),
    ("limits.displacement", [0.2, 0.3], "hydraulic_actuators.stroke[1]"),
    ("limits.force", [2.0e6, 8.0e5], "hydraulic_actuators.f_max[0]"),
    ("limits.tracking_error", [0.005], "expected a list of 2 values"),
    ("limits.force", [8.0e5, -1.0], "must be > 0"),
    ("watchdog.peers", ["building", "bulding"], "'bulding' is not a peer node"),
    ("watchdog.daq_periods", 0, "must be > 0"),
    ("trip_ramp_time", 0.0, "must be > 0"),
])
def test_bad_safety_config_is_one_clear_line(tmp_path, key, value, needle):
    doc = _doc()
    cur = doc["actuator_controller"]["ros__parameters"]
    *parents, leaf = key.split(".")
    for part in parents:
        cur = cur[part]
    cur[leaf] = value
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    msg = str(exc.value)
    assert needle in msg and "\n" not in msg and f"actuator_controller.{key}" in msg, msg


def test_limits_are_required(tmp_path):
    doc = _doc()
    del doc["actuator_controller"]["ros__parameters"]["limits"]["current"]
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError, match=r"actuator_controller.limits.current: required key missing"):
        load_config(path)


# --------------------------------------------------------------------------- boundary validation

def _js(names, position, effort, k, rate=1024.0):
    from pdtm_ros.nodes.common import TickClock, joint_state

    return joint_state(names, TickClock(rate).stamp(k), position=position, effort=effort)


def test_joint_state_gate_refuses_and_counts_each_kind():
    from pdtm_ros.nodes.boundary import JointStateGate, Rejects

    first = []
    rejects = Rejects(lambda topic, reason, detail: first.append(reason))
    gate = JointStateGate("/daq/measurement", ["floor_1", "floor_2"], rejects)
    ok = ["floor_1", "floor_2"]
    ns, x, f = gate.accept(_js(ok, [0.001, 0.002], [10.0, 20.0], 5))
    np.testing.assert_array_equal(x, [0.001, 0.002])
    np.testing.assert_array_equal(f, [10.0, 20.0])
    bad = [
        (_js(ok, [np.nan, 0.0], [1.0, 2.0], 6), "nan_inf"),
        (_js(ok, [0.0, 0.0], [np.inf, 2.0], 7), "nan_inf"),
        (_js(ok, [0.0], [1.0, 2.0], 8), "length"),
        (_js(ok, [0.0, 0.0], [1.0, 2.0, 3.0], 9), "length"),
        (_js(["floor_1", "floor_9"], [0.0, 0.0], [1.0, 2.0], 10), "unknown_joint"),
        (_js(["floor_1"], [0.0], [1.0], 11), "missing_joint"),
        (_js(["floor_1", "floor_1"], [0.0, 0.0], [1.0, 2.0], 12), "duplicate_joint"),
        (_js(ok, [0.0, 0.0], [1.0, 2.0], 5), "stamp_backwards"),  # the same stamp again
        (_js(ok, [0.0, 0.0], [1.0, 2.0], 2), "stamp_backwards"),
    ]
    for msg, reason in bad:
        assert gate.accept(msg) is None, reason
    assert rejects.counts == {"/daq/measurement nan_inf": 2, "/daq/measurement length": 2,
                              "/daq/measurement unknown_joint": 1, "/daq/measurement missing_joint": 1,
                              "/daq/measurement duplicate_joint": 1, "/daq/measurement stamp_backwards": 2}
    assert first == ["nan_inf", "length", "unknown_joint", "missing_joint", "duplicate_joint", "stamp_backwards"]
    # joints in another order are put in floor order; a refused message did not move the stamp on
    ns2, x, f = gate.accept(_js(["floor_2", "floor_1"], [0.002, 0.001], [20.0, 10.0], 6))
    assert ns2 > ns
    np.testing.assert_array_equal(x, [0.001, 0.002])
    np.testing.assert_array_equal(f, [10.0, 20.0])


def test_trajectory_gate_refuses_malformed_commands():
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from pdtm_ros.nodes.boundary import Rejects, TrajectoryGate
    from pdtm_ros.nodes.common import TickClock

    rejects = Rejects()
    gate = TrajectoryGate("/pdtc/command", ["floor_1", "floor_2"], rejects)

    def traj(k, points, names=("floor_1", "floor_2")):
        msg = JointTrajectory(joint_names=list(names))
        msg.header.stamp = TickClock(1024.0).stamp(k)
        msg.points = [JointTrajectoryPoint(positions=p) for p in points]
        return msg

    ns, a, b = gate.accept(traj(160, [[0.0, 0.0], [0.001, 0.002], [0.001, 0.002]]))
    np.testing.assert_array_equal(b, [0.001, 0.002])
    assert gate.accept(traj(320, [[0.0, 0.0], [float("nan"), 0.0]])) is None
    assert gate.accept(traj(321, [[0.0, 0.0], [0.001]])) is None
    assert gate.accept(traj(322, [[0.0, 0.0]])) is None
    assert gate.accept(traj(323, [[0.0, 0.0], [0.0, 0.0]], names=("floor_1", "roof"))) is None
    assert gate.accept(traj(100, [[0.0, 0.0], [0.0, 0.0]])) is None
    assert rejects.counts == {"/pdtc/command nan_inf": 1, "/pdtc/command length": 2,
                              "/pdtc/command unknown_joint": 1, "/pdtc/command stamp_backwards": 1}
