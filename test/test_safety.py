"""Lab safety: interlocks and the safe hold (core), boundary validation, watchdogs, e-stop, pause/resume.

Core tests drive the servo loop of the shipped test with a :class:`ServoGuard`; rig tests start real
rclpy node processes (``pdtm rig``, or the launcher's RigRun where the launcher would stop the rig
first) each in its own DDS domain (``ros_env``), and talk to them with the operator commands. The
sim-clock rig tests are batch scenarios (conftest.py): they run alongside the session's other batch
jobs, and each test function re-raises its scenario's failure.

Stated numbers: a limit trips on the first DAQ sample beyond it (0 ticks late); the hold target
reaches the hold position ``trip_ramp_time`` (128 ticks) after the trip; 224 ticks after it (ramp +
the step's hold ticks) the valve currents are below 1 % of the test's peak and the sim rig's AC stops.
"""
from __future__ import annotations

import contextlib
import copy
import json
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import yaml

from conftest import (CONFIG, OPERATOR_RUN, ROOT, assert_integrates_measured_forces, batch_scenario,
                      batch_scenario_per_servo_path, per_servo_path, pdtm, project_processes, reset_after_the_hold_ramp,
                      stall_tolerant, start_rig, wait_for_tick0)
from pdtm_ros.params import assembly
from pdtm_ros.io.bag import custom_data, deserialize, read_messages
from pdtm_ros.params.config import ConfigError, load_config
from pdtm_ros.core.interlocks import LIMITS
from pdtm_ros.core.psd_test import run_realistic
from pdtm_ros.records.history import history_from_bag

RAMP, SETTLE = 128, 96  # trip_ramp_time 0.125 s and hold_time 0.09375 s at 1024 Hz


# --------------------------------------------------------------------------- core: limits and the hold

def _quiet_config(duration: float = 3.0):
    """The shipped test, noise-free instruments (the hold's smoothness is then the law's, not the noise's)."""
    cfg = load_config(CONFIG)
    cfg = cfg.replace(pdtc={"motion.duration": duration})
    return cfg.replace(building={"displacement.sigma": [0.0, 0.0], "force.sigma": [0.0, 0.0]})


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
    cfg = cfg.replace(actuator_controller={f"limits.{name}": limit.tolist()})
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
    cfg = cfg.replace(pdtc={"motion.duration": 1.0})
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
    ("watchdog.peers", ["building", "actuator_controller"], "'actuator_controller' is not another node's name"),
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

def _daq_bytes(names, position, effort, k, rate=1024.0) -> bytes:
    """A DAQ message's CDR bytes, as a raw subscription delivers them."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    from pdtm_ros.ros.servo_time import TickClock

    msg = JointState(name=list(names), position=list(map(float, position)), effort=list(map(float, effort)))
    msg.header.stamp = TickClock(rate).stamp(k)
    return bytes(serialize_message(msg))


def _js(names, position, effort, k, rate=1024.0):
    """A DAQ message as the controllers' gates get it: its CDR bytes decoded by ros/servo_cdr.py."""
    from pdtm_ros.ros.servo_cdr import JointStateWire

    return JointStateWire(["floor_1", "floor_2"], ("position", "effort")).decode(
        _daq_bytes(names, position, effort, k, rate))


def test_joint_state_gate_refuses_and_counts_each_kind():
    from pdtm_ros.ros.message_checks import JointStateGate, Rejects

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

    from pdtm_ros.ros.message_checks import Rejects, TrajectoryGate
    from pdtm_ros.ros.servo_time import TickClock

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


def test_the_watchdog_timer_skips_one_check_after_its_node_stood_still_never_two(monkeypatch):
    """A check right after the node's own stall would judge peers on data still in its queue: skipped
    once; a node late on every run (a loaded machine) still checks every other run."""
    from pdtm_ros.ros import safety

    class FakeNode:
        def __init__(self):
            self.timer, self.warnings = None, []

        def create_timer(self, _period, fn):
            self.timer = fn

        def get_name(self):
            return "actuator_controller"

        def get_logger(self):
            return self

        def warning(self, text):
            self.warnings.append(text)

    now = [100.0]
    monkeypatch.setattr(safety.time, "monotonic", lambda: now[0])
    node, checks = FakeNode(), []
    watchdog = safety.WatchdogTimer(node, 0.05, lambda: checks.append(now[0]))
    for t in (100.0, 100.05, 100.10, 101.30, 101.35, 101.55, 101.75, 101.95, 102.0):
        now[0] = t
        node.timer()
    # 101.30: a 1.2 s stall, skipped (and logged); then late by 0.2 s on every run: every other one checks
    assert checks == [100.0, 100.05, 100.10, 101.35, 101.75, 102.0]
    assert watchdog.figures() == {"watchdog stalls": 4, "longest watchdog gap s": pytest.approx(1.2)}
    assert len(node.warnings) == 1 and "stood still 1.20 s" in node.warnings[0]


# --------------------------------------------------------------------------- the rig: real node processes

@contextlib.contextmanager
def _rig(tmp_path, env, name, duration, config=CONFIG, servo="python"):
    """`pdtm rig` (sim clock) in the background, once its test is under way; killed if still running at the end."""
    out = tmp_path / name
    proc = start_rig(out, env, duration, config, timeout=900, servo=servo)
    try:
        wait_for_tick0(out, proc)
        yield proc, out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def _completed(proc, out) -> dict:
    """Wait for the rig to finish its test: result.json, which must say completed, every step once."""
    _stdout, stderr = proc.communicate(timeout=900)
    assert proc.returncode == 0, stderr
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "completed" and result["bag_status"] == "completed"
    assert _steps_in_bag(out / "bag") == list(range(result["steps"] + 1))  # no step lost or doubled
    return result


def _status(env, *where) -> str:
    res = pdtm("status", *where, env=env, timeout=60)
    assert res.returncode == 0, res.stderr
    return res.stdout


def _wait_status(env, where, needle, timeout=120.0) -> str:
    deadline = time.monotonic() + timeout
    while True:
        text = _status(env, *where)
        if needle in text:
            return text
        if time.monotonic() > deadline:
            pytest.fail(f"{needle!r} never showed in pdtm status: {text}")
        time.sleep(0.5)


def _reference(tmp_path, duration):
    out = tmp_path / "reference"
    pdtm("simulate", CONFIG, "--duration", duration, "--out", out, "--quiet", check=True)
    return np.load(out / "history.npz")


def _assert_equal_runs(hist, ref):
    """The test's result equals the reference run's (the sim rig is bit-identical; 1e-9 as test_rig)."""
    assert len(hist.d) == len(ref["d"])
    for key in ("d", "v", "a", "d_cmd", "x_meas", "f_meas", "x_true", "r_true", "t", "ag"):
        scale = max(np.abs(ref[key]).max(), 1e-300)
        assert np.abs(getattr(hist, key) - ref[key]).max() <= 1e-9 * scale, key


def _wait_published(env, node, topic, count, timeout=120.0) -> None:
    """Block until ``node`` says on /diagnostics (every second) that it has published at least ``count``
    messages on ``topic``; fail if it does not within ``timeout`` s."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor

    from pdtm_ros.interfaces import T_DIAGNOSTICS

    from pdtm_ros.ros.qos import STEP_QOS

    seen: list[int] = []

    def on_diag(msg):
        for st in msg.status:
            if st.name == node:
                seen.extend(int(kv.value) for kv in st.values if kv.key == f"published {topic}")

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(env["ROS_DOMAIN_ID"]))
    try:
        probe = rclpy.create_node("safety_probe", context=ctx, start_parameter_services=False)
        probe.create_subscription(DiagnosticArray, T_DIAGNOSTICS, on_diag, STEP_QOS)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(probe)
        deadline = time.monotonic() + timeout
        while not seen or seen[-1] < count:
            if time.monotonic() > deadline:
                pytest.fail(f"{node} never reported {count} messages published on {topic}: {seen[-5:]}")
            executor.spin_once(timeout_sec=0.1)
    finally:
        ctx.try_shutdown()


def _steps_in_bag(bag) -> list[int]:
    return [int(deserialize(raw, "std_msgs/msg/Float64MultiArray").data[0])
            for _t, _s, raw in read_messages(bag, ["/pdtc/state"])]


def _interlock_states(bag) -> list[dict]:
    out = []
    for _t, _s, raw in read_messages(bag, ["/pdtm/interlock"]):
        st = deserialize(raw, "diagnostic_msgs/msg/DiagnosticArray").status[0]
        out.append({kv.key: kv.value for kv in st.values})
    return out


def _currents(bag, rate=1024.0):
    """(tick, u) of every /ac/valve_current message in the bag, in tick order."""
    ticks, u = [], []
    for _t, _s, raw in read_messages(bag, ["/ac/valve_current"]):
        msg = deserialize(raw, "sensor_msgs/msg/JointState")
        ticks.append(int(round((msg.header.stamp.sec * 1e9 + msg.header.stamp.nanosec) * rate / 1e9)))
        u.append(msg.effort)
    order = np.argsort(ticks, kind="stable")
    return np.asarray(ticks)[order], np.asarray(u)[order]


@batch_scenario("safety-pause", cost=2.2)
def _pause_and_resume_end_exactly_as_an_uninterrupted_run(tmp_path, ros_env):
    with _rig(tmp_path, ros_env, "paused", OPERATOR_RUN) as (proc, out):
        res = pdtm("pause", out, env=ros_env, timeout=60)
        assert res.returncode == 0, res.stderr
        paused_at = res.stdout
        first = _wait_status(ros_env, [out], "pdtc: paused")
        assert "holding after step" in first and "operator pause" in first
        held_at = first.split("holding after step ")[1].split("/")[0]
        # a later request the PDTC answers: it still holds after that step, and took none meanwhile
        again = pdtm("pause", out, env=ros_env, timeout=60)
        assert again.returncode == 0 and f"paused after step {held_at}/" in again.stdout, again.stdout + again.stderr
        assert _status(ros_env, out) == first
        res = pdtm("resume", out, env=ros_env, timeout=60)
        assert res.returncode == 0 and "resumed after step" in res.stdout, res.stdout + res.stderr
        steps = _completed(proc, out)["steps"]
    held = int(res.stdout.split("resumed after step ")[1].split("/")[0])
    assert 0 < held < steps and f"step {held}/{steps}" in paused_at, (paused_at, res.stdout)  # paused mid-test
    _assert_equal_runs(history_from_bag(out / "bag", 2, 1024.0), _reference(tmp_path, OPERATOR_RUN))


@pytest.mark.batch_runs("safety-pause")
def test_pause_and_resume_end_exactly_as_an_uninterrupted_run(batch_runs):
    batch_runs["safety-pause"]  # the scenario above, in the session's batch


# the compiled AC loop: the e-stop returns it to Python mid-block, the reset is served on its thread
@batch_scenario_per_servo_path("safety-estop", cost=2.0)
def _estop_trips_the_rig_holds_and_a_reset_resumes_it(tmp_path, ros_env, servo):
    with _rig(tmp_path, ros_env, "estop", OPERATOR_RUN, servo=servo) as (proc, out):
        res = pdtm("estop", out, "--reason", "rehearsal", env=ros_env, timeout=60)
        assert res.returncode == 0 and "interlock tripped: e-stop: rehearsal" in res.stdout, res.stdout + res.stderr
        text = _wait_status(ros_env, [out], "pdtc: paused")
        assert "interlock: TRIPPED, 1 trip(s): e-stop: rehearsal" in text and "interlock tripped" in text, text
        res = pdtm("resume", out, env=ros_env, timeout=60)
        assert res.returncode == 1 and "pdtm reset first" in res.stderr  # nothing resumes without a reset
        # the hold ramp lasts 128 ticks: a reset before its end is refused, "hold ramp in progress"; given
        # again until it is over
        res = reset_after_the_hold_ramp(out, env=ros_env)
        assert res.returncode == 0 and "interlock reset" in res.stdout, res.stdout + res.stderr
        result = _completed(proc, out)  # the abandoned step ran again, once
    assert result["node_reports"]["actuator_controller"]["trips"] == "1"
    # what a rig guarantees, tripped and reset or not: every step in the bag, eq. (2) integrated from the
    # measured forces (the same floats), the DAQ within the transducer's error
    assert_integrates_measured_forces(out, CONFIG)
    trips = [s for s in _interlock_states(out / "bag") if s["state"] == "tripped"]
    assert trips and trips[0]["trip cause"] == "estop" and trips[0]["detail"] == "e-stop: rehearsal"
    k_trip = int(trips[0]["trip tick"])
    ticks, u = _currents(out / "bag")
    np.testing.assert_array_equal(ticks, np.arange(len(ticks)))  # every tick answered once, none twice
    du = np.abs(np.diff(u, axis=0)).max(axis=1)
    normal = du[: k_trip - 1].max()
    assert du[k_trip - 1: k_trip + RAMP + SETTLE].max() <= 3 * normal  # no step change of current


@pytest.mark.batch_runs(*per_servo_path("safety-estop"))
@pytest.mark.parametrize("job", per_servo_path("safety-estop"))
def test_estop_trips_the_rig_holds_and_a_reset_resumes_it(batch_runs, job):
    batch_runs[job]  # the scenario above, in the session's batch


def _config_with(tmp_path, **limits):
    doc = _doc()
    doc["actuator_controller"]["ros__parameters"]["limits"].update(limits)
    path = tmp_path / "limits.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


# the AC's (and the composed plant's) compiled loops: the trip inside a compiled block, the hold's ticks compiled
@batch_scenario_per_servo_path("safety-limit", cost=1.4)
def _a_limit_trips_the_rig_as_it_trips_the_reference(tmp_path, ros_env, servo):
    path = _config_with(tmp_path, displacement=[3.0e-5, 3.0e-5])
    cfg = load_config(path)
    cfg = cfg.replace(pdtc={"motion.duration": 0.3})
    test = assembly.make_test(cfg, "realistic")
    ref = run_realistic(test, guard=assembly.make_guard(cfg, test.controller))
    assert ref.trip is not None and ref.trip.cause == "displacement"
    with _rig(tmp_path, ros_env, "limit", "0.3", config=path, servo=servo) as (proc, out):
        text = _wait_status(ros_env, [out], "interlock: TRIPPED")
        assert "displacement limit on floor" in text
        _wait_status(ros_env, [out], "pdtc: paused")
        # the hold is over: the AC has sent its last current (the recorder takes what is in flight when stopped)
        _wait_published(ros_env, "actuator_controller", "/ac/valve_current", ref.trip.tick + RAMP + SETTLE)
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=120)
    assert proc.returncode != 0  # the test did not finish
    assert custom_data(out / "bag")["pdtm.status"] == "aborted"
    trips = [s for s in _interlock_states(out / "bag") if s["state"] == "tripped"]
    assert int(trips[0]["trip tick"]) == ref.trip.tick and trips[0]["trip floor"] == repr(ref.trip.floor)
    ticks, u = _currents(out / "bag")
    np.testing.assert_array_equal(ticks, np.arange(ref.trip.tick + RAMP + SETTLE))  # then the AC stopped
    np.testing.assert_array_equal(u, ref.servo["u"])
    assert _steps_in_bag(out / "bag") == list(range(len(ref.d)))
    assert project_processes(str(out)) == []
    return trips[0]


@pytest.mark.batch_runs(*per_servo_path("safety-limit"))
@pytest.mark.parametrize("job", per_servo_path("safety-limit"))
def test_a_limit_trips_the_rig_as_it_trips_the_reference(batch_runs, job):
    """A displacement limit the 0.3 s test crosses: the sim rig's AC trips on the same sample as the
    reference with the same guard, holds with the same currents, bit for bit, and the PDTC pauses
    with the steps completed before the trip; on either servo path, with the same trip report."""
    trip = batch_runs[job]  # the scenario above, in the session's batch
    assert trip == batch_runs[per_servo_path("safety-limit")[0]]


_INJECT = textwrap.dedent("""
    import sys, time
    from pdtm_ros.ros.qos import LATCHED_QOS, servo_qos  # (and localhost-only DDS, as the rig's)
    from pdtm_ros.ros.codecs import decode_interlock
    import rclpy
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
    rclpy.init()
    node = rclpy.create_node("bad_data_injector")
    daq = node.create_publisher(JointState, "/daq/measurement", servo_qos(True))
    cmd = node.create_publisher(JointTrajectory, "/pdtc/command", LATCHED_QOS)
    # started with the rig, this waits until the AC has verified the end of step 1 (an interlock message
    # with checked_ns > 0, the stamp of tick 160's sample): the AC has then taken DAQ samples 0..160, and
    # the stamp-0 sample below is behind its last one (300 s: a hang guard only)
    checked = []
    node.create_subscription(DiagnosticArray, "/pdtm/interlock",
                             lambda m: checked.append(getattr(decode_interlock(m), "checked_ns", -1)), LATCHED_QOS)
    end = time.monotonic() + 300
    while not any(ns > 0 for ns in checked):
        if time.monotonic() > end:
            sys.exit(f"the AC verified no step in time: {checked[-5:]}")
        rclpy.spin_once(node, timeout_sec=0.1)
    end = time.monotonic() + 120  # (a hang guard)
    # the DAQ's readers: the AC and the recorder (a sim-clock PDTC reads the AC's verdicts, not the DAQ)
    while (daq.get_subscription_count() < 2 or cmd.get_subscription_count() < 2) and time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    far = Time(sec=10_000)  # a stamp no sample of the test reaches: only the content makes these bad
    def js(names, pos, eff, stamp=far):
        m = JointState(name=names, position=pos, effort=eff)
        m.header.stamp = stamp
        return m
    ok = ["floor_1", "floor_2"]
    daq.publish(js(ok, [float("nan"), 0.0], [0.0, 0.0]))
    daq.publish(js(ok, [0.0, 0.0], [float("inf"), 0.0]))
    daq.publish(js(ok, [0.0], [0.0, 0.0]))
    daq.publish(js(["floor_1", "roof"], [0.0, 0.0], [0.0, 0.0]))
    daq.publish(js(["floor_1"], [0.0], [0.0]))
    daq.publish(js(ok, [0.0, 0.0], [0.0, 0.0], Time(sec=0)))  # the start of the test: gone backwards
    bad = JointTrajectory(joint_names=ok)
    bad.header.stamp = far
    bad.points = [JointTrajectoryPoint(positions=[0.0, 0.0]), JointTrajectoryPoint(positions=[float("nan"), 0.0])]
    cmd.publish(bad)
    short = JointTrajectory(joint_names=ok)
    short.header.stamp = far
    short.points = [JointTrajectoryPoint(positions=[0.0]), JointTrajectoryPoint(positions=[0.1])]
    cmd.publish(short)
    end = time.monotonic() + 10
    while not (daq.wait_for_all_acked(rclpy.duration.Duration(seconds=0.1))
               and cmd.wait_for_all_acked(rclpy.duration.Duration(seconds=0.1))) and time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    print("injected", daq.get_subscription_count(), cmd.get_subscription_count())
""")


@batch_scenario("safety-bad-data", cost=1.4)
def _bad_data_on_the_wire_is_refused_counted_and_changes_nothing(tmp_path, ros_env):
    # the injector starts with the rig (its own start-up then overlaps the rig's) and sends once the AC has
    # verified step 1 of 99
    inj = subprocess.Popen([sys.executable, "-c", _INJECT], env=ros_env, cwd=ROOT, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        with _rig(tmp_path, ros_env, "bad-data", OPERATOR_RUN) as (proc, out):
            stdout, stderr = inj.communicate(timeout=600)
            assert inj.returncode == 0 and "injected 2 2" in stdout, stdout + stderr
            result = _completed(proc, out)
    finally:
        if inj.poll() is None:
            inj.kill()
            inj.communicate()
    ac, pdtc = result["node_reports"]["actuator_controller"], result["node_reports"]["pdtc"]
    assert ac["rejected /daq/measurement nan_inf"] == "2"
    assert ac["rejected /daq/measurement length"] == "1"
    assert ac["rejected /daq/measurement unknown_joint"] == "1"
    assert ac["rejected /daq/measurement missing_joint"] == "1"
    assert ac["rejected /daq/measurement stamp_backwards"] == "1"
    assert not any(k.startswith("rejected /daq/measurement") for k in pdtc), pdtc  # it reads no DAQ in sim
    assert ac["rejected /pdtc/command nan_inf"] == "1" and ac["rejected /pdtc/command length"] == "1"
    assert ac["trips"] == "0"
    # none of it reached a valve current or the integrator: the run is the reference's
    _assert_equal_runs(history_from_bag(out / "bag", 2, 1024.0), _reference(tmp_path, OPERATOR_RUN))


@pytest.mark.batch_runs("safety-bad-data")
def test_bad_data_on_the_wire_is_refused_counted_and_changes_nothing(batch_runs):
    batch_runs["safety-bad-data"]  # the scenario above, in the session's batch


def _rig_nodes(tmp_path, env, name, clock, duration=3.0):
    """The rig's node processes as `pdtm rig` starts them, without the launcher (which would stop the
    rig at once when a node dies): the tests below watch what the others do about a dead one."""
    from pdtm_ros.launch.rig import RigRun

    cfg = load_config(stall_tolerant(tmp_path) if clock == "real" else CONFIG)
    cfg = cfg.replace(pdtc={"motion.duration": duration})
    cfg = cfg.with_overrides(clock_mode=clock, ac_mode="realistic", record=True)
    out = tmp_path / name
    cfg = cfg.replace(recorder={"output": str(out / "bag"), "use_sim_time": clock == "sim"})
    run = RigRun(cfg, out, "realistic", clock, env)
    run.start()
    return run, out, [str(out), "--domain", env["ROS_DOMAIN_ID"]]  # (out: the operator token RigRun wrote)


def _kill(run, node):
    p = run.procs[node].popen
    p.send_signal(signal.SIGKILL)
    p.wait()


def _running_and_armed(env, where, timeout=120.0) -> str:
    """Wait until the real-clock rig runs with its interlock armed.  Its watchdogs ride out this machine's
    stalls, and its plant waits through them for the AC's next current (conftest.stall_tolerant): a trip
    before any node is harmed fails the test."""
    deadline = time.monotonic() + timeout
    while True:
        text = _status(env, *where)
        assert "TRIPPED" not in text, f"a trip with every node alive: {text}"
        if "pdtc: running, step" in text and "interlock: armed" in text:
            return text
        if time.monotonic() > deadline:
            pytest.fail(f"the rig never ran armed: {text}")
        time.sleep(0.5)


def test_a_killed_building_trips_the_daq_watchdog_and_pauses_the_pdtc_real_clock(tmp_path, ros_env):
    """The first cause: a stale DAQ runs out before the building's heartbeat does (conftest.stall_tolerant keeps
    the shipped order), also when the AC itself stood still meanwhile (its watchdogs trip in the order their
    limits ran out); the PDTC pauses on it, and a reset is refused while the DAQ is silent."""
    run, out, where = _rig_nodes(tmp_path, ros_env, "killed-real", "real")
    try:
        wait_for_tick0(out, run.procs["building"].popen)
        _running_and_armed(ros_env, where)
        _kill(run, "building")
        killed = time.monotonic()
        text = _wait_status(ros_env, where, "interlock: TRIPPED", timeout=60)
        seen = time.monotonic() - killed
        ac = run.procs["actuator_controller"]
        assert "DAQ stale: no sample for" in text, text + ac.tail()
        stale = float(text.split("no sample for ")[1].split(" s")[0])
        wd = run.cfg.sections["actuator_controller"]
        assert stale >= wd["watchdog.daq_periods"] / run.cfg.shared["servo_rate_hz"]  # the watchdog's periods
        text = _wait_status(ros_env, where, "pdtc: paused")
        assert "interlock tripped: DAQ stale" in text
        res = pdtm("reset", *where, env=ros_env, timeout=60)
        assert res.returncode == 1 and "reset refused" in res.stderr and "DAQ stale: no sample for" in res.stderr
        print(f"building killed: interlock trip seen by pdtm status {seen:.1f} s later (DAQ silent {stale:.3f} s)")
    finally:
        run.stop_all()
    assert project_processes(str(out)) == []


def test_a_daq_lost_while_tripped_ramps_the_currents_down_and_says_so_real_clock(tmp_path, ros_env):
    """An e-stop holds the lab; then the building dies: the trip keeps its first cause (the e-stop), and the
    AC, noticing the silent DAQ, logs it and ramps the valve currents to zero; a reset is refused for it."""
    run, out, where = _rig_nodes(tmp_path, ros_env, "estop-then-killed", "real")
    try:
        wait_for_tick0(out, run.procs["building"].popen)
        _running_and_armed(ros_env, where)
        res = pdtm("estop", *where, "--reason", "rehearsal", env=ros_env, timeout=60)
        assert res.returncode == 0, res.stdout + res.stderr
        _kill(run, "building")
        ac = run.procs["actuator_controller"]
        deadline = time.monotonic() + 30
        while "while tripped: the valve currents ramp to zero" not in ac.tail(40) and time.monotonic() < deadline:
            time.sleep(0.5)
        assert "DAQ stale: no sample for" in ac.tail(40) and "while tripped" in ac.tail(40), ac.tail(40)
        text = _status(ros_env, *where)
        assert "e-stop: rehearsal" in text, text  # the first cause stays
        res = pdtm("reset", *where, env=ros_env, timeout=60)
        assert res.returncode == 1 and "DAQ stale: no sample for" in res.stderr, res.stdout + res.stderr
    finally:
        run.stop_all()
    assert project_processes(str(out)) == []


@batch_scenario("safety-killed-sim", cost=2.5)
def _killed_nodes_trip_the_heartbeat_watchdogs_sim_clock(tmp_path, ros_env):
    run, out, where = _rig_nodes(tmp_path, ros_env, "killed-sim", "sim")
    try:
        wait_for_tick0(out, run.procs["building"].popen)
        _wait_status(ros_env, where, "pdtc: running, step")
        _kill(run, "building")
        text = _wait_status(ros_env, where, "interlock: TRIPPED", timeout=60)
        limit = load_config(CONFIG).shared["heartbeat_timeout"]  # (the suite's: conftest.SUITE_HEARTBEAT_S)
        assert "no heartbeat from building for" in text and f"(limit {limit:g} s)" in text, text
        text = _wait_status(ros_env, where, "pdtc: paused")
        assert "interlock tripped: no heartbeat from building" in text
        _kill(run, "actuator_controller")
        text = _wait_status(ros_env, where, "no heartbeat from actuator_controller", timeout=60)
        assert "pdtc: paused" in text
        res = pdtm("resume", *where, env=ros_env, timeout=60)
        assert res.returncode == 1 and "resume refused" in res.stderr
    finally:
        run.stop_all()
    assert project_processes(str(out)) == []


@pytest.mark.batch_runs("safety-killed-sim")
def test_killed_nodes_trip_the_heartbeat_watchdogs_sim_clock(batch_runs):
    """Sim clock: no wall-clock DAQ or command watchdog (a slow machine is not a fault), but a dead peer
    is: the AC trips on the building's silence; the PDTC then also holds on the AC's."""
    batch_runs["safety-killed-sim"]  # the scenario above, in the session's batch


# --------------------------------------------------------------------------- the PDTC's step logic, in process

@pytest.fixture
def pdtc_node(tmp_path, ros_env):
    """A real PdtcNode (sim clock, realistic AC) driven by calling its callbacks in order: the message
    orders the network may produce, made deterministic."""
    import rclpy

    from pdtm_ros.nodes.pdtc import PdtcNode

    cfg = load_config(CONFIG)
    cfg = cfg.replace(pdtc={"motion.duration": 0.1})
    params = tmp_path / "params.yaml"
    params.write_text(cfg.to_params_yaml())
    rclpy.init(args=["--ros-args", "--params-file", str(params)])
    node = PdtcNode()
    yield node
    node.destroy_node()
    rclpy.shutdown()


def _lock_msg(**kw):
    from pdtm_ros.core.step_protocol import Interlock
    from pdtm_ros.ros.codecs import encode_interlock
    from pdtm_ros.ros.servo_time import TickClock

    return encode_interlock(Interlock(**kw), TickClock(1024.0).stamp(0))


def _ns(k):
    return int(round(k * 1e9 / 1024.0))


def _samples(node, ks):
    for k in ks:
        node.on_daq(_daq_bytes(["floor_1", "floor_2"], [1e-6 * k, 2e-6 * k], [10.0 * k, 20.0 * k], k))


def test_pdtc_integrates_only_verified_steps_of_the_same_trip_epoch(pdtc_node):
    node = pdtc_node
    _samples(node, [0])
    assert not node.stepper.started  # no verdict yet: nothing integrated
    node.on_interlock(_lock_msg(checked_ns=_ns(0)))
    assert node.stepper.started and node.stepper.issued and node.stepper.read_ns == _ns(160)  # step 1 commanded at tick 0
    # step 1's end sample verified, then a trip, then the sample: the step is complete (the AC holds at its end)
    _samples(node, range(1, 160))
    node.on_interlock(_lock_msg(checked_ns=_ns(160)))
    node.on_interlock(_lock_msg(armed=False, trips=1, checked_ns=_ns(160), checked_trips=0, detail="e-stop: x"))
    _samples(node, [160])
    assert node.step == 1 and not node.stepper.issued and "interlock tripped" in node.stepper.held()
    # reset: step 2 starts at the tick the AC resumes at (after its hold), not at the sample integrated
    node.on_interlock(_lock_msg(trips=1, checked_ns=_ns(160), checked_trips=0, resume_ns=_ns(384)))
    assert node.stepper.issued and node.stepper.read_ns == _ns(384 + 160) and node.stepper.cmd_trips == 1
    # a trip during step 2, its end sample taken in the hold: never integrated, step 2 abandoned
    _samples(node, range(385, 545))
    node.on_interlock(_lock_msg(armed=False, trips=2, checked_ns=_ns(384), checked_trips=1, detail="limit"))
    node.on_interlock(_lock_msg(armed=False, trips=2, checked_ns=_ns(544), checked_trips=2, detail="limit"))
    assert node.step == 1 and not node.stepper.issued and node.stepper.pending is None
    # the reset and a verdict may come in any order: step 2 runs again, once, from the resume point
    node.on_interlock(_lock_msg(trips=2, checked_ns=_ns(544), checked_trips=2, resume_ns=_ns(800)))
    assert node.stepper.issued and node.stepper.read_ns == _ns(960) and node.step == 1
    _samples(node, range(800, 961))
    assert node.step == 1  # the end sample is in, its verdict not yet
    node.on_interlock(_lock_msg(trips=2, checked_ns=_ns(960), checked_trips=2, resume_ns=_ns(800)))
    assert node.step == 2 and node.stepper.read_ns == _ns(1120)  # and step 3 follows sample 960 at once


def test_pdtc_pause_holds_between_steps_and_resumes_where_it_stopped(pdtc_node):
    node = pdtc_node
    _samples(node, [0])
    node.on_interlock(_lock_msg(checked_ns=_ns(0)))
    ok, message = node.on_pause()
    assert ok and "step 1/" in message and "in progress" in message
    _samples(node, range(1, 161))
    node.on_interlock(_lock_msg(checked_ns=_ns(160)))
    assert node.step == 1 and not node.stepper.issued and node.stepper.held() == "operator pause"  # the step finished, then held
    _samples(node, range(161, 170))  # samples keep coming (ideal/real); none is read while held
    assert node.stepper.pending is None
    ok, message = node.on_resume()
    assert ok and "resumed after step 1/" in message
    assert node.stepper.issued and node.stepper.read_ns == _ns(320)  # sim: the next command follows sample 160, as without a pause
    node.on_interlock(_lock_msg(armed=False, trips=1, checked_ns=_ns(160), detail="e-stop: y"))
    ok, message = node.on_resume()
    assert not ok and "pdtm reset first" in message


def test_real_clock_valves_run_on_the_held_current_when_no_current_comes(tmp_path, ros_env, monkeypatch):
    """A real HydraulicActuatorsNode (real clock, active) driven by calling its callbacks: a position whose current
    is too stale waits for a fresher one (ValveHold), but when the AC sends none at all (gone), the spin
    loop's wake-up (``attend``) steps it on the current held once it has waited its limit.  The valves'
    clock (the node module's ``time.monotonic``) is a fake one the test moves: the wait's window is 20 ms."""
    from types import SimpleNamespace

    import rclpy

    from pdtm_ros.core.plant import ValveHold
    from pdtm_ros.interfaces import T_FORCE
    from pdtm_ros.nodes import hydraulic_actuators
    from pdtm_ros.nodes.hydraulic_actuators import HydraulicActuatorsNode

    now = [1000.0]
    monkeypatch.setattr(hydraulic_actuators, "time", SimpleNamespace(monotonic=lambda: now[0]))
    cfg = load_config(CONFIG).with_overrides(clock_mode="real")
    params = tmp_path / "params.yaml"
    params.write_text(cfg.to_params_yaml())
    rclpy.init(args=["--ros-args", "--params-file", str(params)])
    try:
        node = HydraulicActuatorsNode()  # (self-driven: configured when made)
        node.trigger_activate()  # active: its force stream publishes (a lifecycle publisher)
        names = ["floor_1", "floor_2"]
        for k in (1, 2, 3):  # x_1..x_3: intervals 0, 1 run on the zero current held (answer to sample -1)
            node.on_position(_daq_bytes(names, [1e-4 * k, 2e-4 * k], [], k))  # (a position)
        assert node.published.get(T_FORCE, 0) == 2 and node.valves.waiting is not None and node.valves.hold.waits == 1
        assert node.valves.hold.wait_max == ValveHold.WAIT_MAX  # the shipped config's: the default
        assert node.attend() == pytest.approx(ValveHold.WAIT_MAX)  # the loop wakes when the wait is up
        now[0] += 0.75 * ValveHold.WAIT_MAX  # not yet: still waiting, the wake-up nearer
        assert node.attend() == pytest.approx(0.25 * ValveHold.WAIT_MAX) and node.published[T_FORCE] == 2
        assert node.valves.waiting is not None and node.valves.hold.gave_up == 0
        now[0] += 0.5 * ValveHold.WAIT_MAX  # past the limit, no current came: on the current held
        node.attend()
        assert node.published[T_FORCE] == 3 and node.valves.waiting is None and node.valves.hold.gave_up == 1
        assert node.valves.hold.waited == pytest.approx(1.25 * ValveHold.WAIT_MAX)
        node.destroy_node()
    finally:
        rclpy.shutdown()


def test_an_operator_request_sent_again_gets_its_first_answer_and_runs_once():
    """The operator's client sends a request again when DDS lost the answer (launch/operator.Operator.call):
    the service answers the same request id as it did the first time, without running or counting it again;
    a request without an id (another client's) is served as always."""
    from types import SimpleNamespace

    from pdtm_ros.ros.safety import OperatorRequest, operator_service

    served, logged = {}, []
    node = SimpleNamespace(create_service=lambda _type, name, cb: served.setdefault(name, cb),
                           get_logger=lambda: SimpleNamespace(warning=logged.append),
                           diagnostics=lambda *a: None, figures=dict)
    authority = SimpleNamespace(refused=0, refusal=lambda token: None if token == "secret" else "wrong token")
    runs = []
    operator_service(node, "/pdtm/pause", lambda: (runs.append(1) or True, f"paused ({len(runs)})"), authority)
    serve = served["/pdtm/pause"]

    def ask(field):
        res = serve(OperatorRequest.Request(load_namespace=field), OperatorRequest.Response())
        return res.success, res.message

    assert ask("secret\nid-1") == ask("secret\nid-1") == (True, "paused (1)") and len(runs) == 1
    assert ask("secret\nid-2") == (True, "paused (2)")
    assert ask("secret") == (True, "paused (3)") and ask("secret") == (True, "paused (4)")  # no id: each runs
    assert ask("bad\nid-3") == ask("bad\nid-3") == (False, "/pdtm/pause not authorized: wrong token")
    assert authority.refused == 1 and len(logged) == 1 and len(runs) == 4
