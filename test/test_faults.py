"""Fault plans (core/faults.py): reading them, and what each fault does to a sample, a limit, a message."""
import json

import numpy as np
import pytest
import yaml
from conftest import assert_integrates_measured_forces, pdtm, stall_tolerant

from pdtm_ros.core.actuator import ActuatorParams
from pdtm_ros.core.faults import ActuatorFaults, FaultPlan, FaultPlanError, SensorFaults, TopicFaults
from pdtm_ros.io.bag import custom_data

TOPICS = ["/daq/measurement", "/ac/valve_current", "/pdtc/command"]


def plan(tmp_path, faults, seed=0, real_clock=True, n=2) -> FaultPlan:
    path = tmp_path / "faults.yaml"
    path.write_text(yaml.safe_dump({"seed": seed, "faults": faults}))
    return FaultPlan.load(path, n, topics=TOPICS, real_clock=real_clock)


@pytest.mark.parametrize("faults, needle", [
    ([{"kind": "latency", "topic": "/daq/measurement"}], "'delay' is required"),
    ([{"kind": "latency", "topic": "/nope", "delay": 0.01}], "not a rig topic"),
    ([{"kind": "drop", "topic": "/daq/measurement", "rate": 1.5}], "rate: expected a number in [0, 1]"),
    ([{"kind": "sensor", "channel": "force", "floor": 3, "mode": "bias", "value": 1.0}], "floor: expected a number in [1, 2]"),
    ([{"kind": "sensor", "channel": "strain", "floor": 1, "mode": "bias", "value": 1.0}], "channel: expected one of"),
    ([{"kind": "sensor", "channel": "force", "floor": 1, "mode": "stuck", "value": 1.0}], "do not apply"),
    ([{"kind": "actuator", "floor": 1, "mode": "capacity", "value": 1e5, "start": 2, "end": 1}], "must come after start"),
    ([{"kind": "earthquake"}], "kind: expected one of"),
])
def test_bad_plans_say_what_is_wrong(tmp_path, faults, needle):
    with pytest.raises(FaultPlanError, match="faults\\[0\\]") as err:
        plan(tmp_path, faults)
    assert needle in str(err.value)


def test_unreadable_plan_and_topic_faults_in_lockstep(tmp_path):
    with pytest.raises(FaultPlanError, match="cannot read it"):
        FaultPlan.load(tmp_path / "missing.yaml", 2)
    with pytest.raises(FaultPlanError, match="needs the real clock"):
        plan(tmp_path, [{"kind": "drop", "topic": "/daq/measurement", "rate": 0.1}], real_clock=False)


def test_sensor_faults_act_only_in_their_window(tmp_path):
    p = plan(tmp_path, [
        {"kind": "sensor", "channel": "displacement", "floor": 1, "mode": "bias", "value": 0.002, "start": 1, "end": 2},
        {"kind": "sensor", "channel": "force", "floor": 2, "mode": "stuck", "start": 1, "end": 2},
        {"kind": "sensor", "channel": "force", "floor": 1, "mode": "dropout", "start": 3},
    ])
    faults = SensorFaults(p, 1 / 1024)
    out = []
    for t in (0.5, 1.0, 1.5, 2.5, 3.5):
        x, f = np.array([0.01, 0.02]), np.array([100.0 * t, 200.0 * t])
        faults.apply(t, x, f)
        out.append((x.copy(), f.copy()))
    assert out[0][0][0] == 0.01 and out[1][0][0] == pytest.approx(0.012) and out[3][0][0] == 0.01
    assert out[1][1][1] == 200.0 and out[2][1][1] == 200.0  # stuck at its reading when the fault began
    assert out[3][1][1] == 500.0  # free again after the window
    assert np.isnan(out[4][1][0]) and not np.isnan(out[3][1][0])


def test_spikes_come_at_their_rate(tmp_path):
    p = plan(tmp_path, [{"kind": "sensor", "channel": "force", "floor": 1, "mode": "spike", "value": 5e4, "rate": 20}])
    faults, h = SensorFaults(p, 1 / 1024), 1 / 1024
    spikes = 0
    for k in range(1024 * 20):
        x, f = np.zeros(2), np.zeros(2)
        faults.apply(k * h, x, f)
        spikes += f[0] != 0.0
        assert abs(f[0]) in (0.0, 5e4)
    assert 300 < spikes < 500  # 20 per s over 20 s = 400 expected


def test_topic_faults_delay_and_drop(tmp_path):
    p = plan(tmp_path, [{"kind": "latency", "topic": "/daq/measurement", "delay": 0.005},
                        {"kind": "jitter", "topic": "/daq/measurement", "sigma": 0.002, "start": 10},
                        {"kind": "drop", "topic": "/ac/valve_current", "rate": 0.1}], seed=3)
    daq, cur = TopicFaults(p, "/daq/measurement"), TopicFaults(p, "/ac/valve_current")
    assert not TopicFaults(p, "/pdtc/command")
    assert daq.delay(1.0) == 0.005
    late = np.array([daq.delay(11.0) for _ in range(4000)]) - 0.005
    assert late.min() >= 0 and late.mean() == pytest.approx(0.002 * np.sqrt(2 / np.pi), rel=0.05)
    lost = sum(cur.delay(1.0) is None for _ in range(10000))
    assert 900 < lost < 1100
    drops = [{"kind": "drop", "topic": "/ac/valve_current", "rate": 0.3}]
    faults = [TopicFaults(plan(tmp_path, drops, seed=seed), "/ac/valve_current") for seed in (5, 5, 6)]
    runs = [[f.delay(0.0) for _ in range(200)] for f in faults]
    assert runs[0] == runs[1] != runs[2]  # a rehearsal repeats exactly with the same seed


def test_actuator_faults_lower_limits_and_restore_them(tmp_path):
    params = ActuatorParams(kh=np.full(2, 1e9), kq=np.full(2, 3.0), u_max=np.full(2, 0.1), tau=np.zeros(2),
                            c_leak=np.zeros(2), f_max=np.full(2, 5e5), stroke=np.full(2, 0.1))
    p = plan(tmp_path, [{"kind": "actuator", "floor": 2, "mode": "capacity", "value": 1e5, "start": 1, "end": 2},
                        {"kind": "actuator", "floor": 1, "mode": "saturation", "value": 0.02, "start": 1.5}])
    faults = ActuatorFaults(p, params)
    faults.apply(0.5)
    assert params.f_max.tolist() == [5e5, 5e5] and params.u_max.tolist() == [0.1, 0.1]
    faults.apply(1.6)
    assert params.f_max.tolist() == [5e5, 1e5] and params.u_max.tolist() == [0.02, 0.1]
    faults.apply(2.5)
    assert params.f_max.tolist() == [5e5, 5e5] and params.u_max.tolist() == [0.02, 0.1]


REHEARSAL_HANG_S = 600  # s: `pdtm rehearse --timeout` in the rig tests below, a hang guard only


def _rehearse(cfg, faults, out, env, *extra):
    return pdtm("rehearse", cfg, "--faults", faults, "--duration", "0.2", "--out", out, "--quiet",
                "--timeout", REHEARSAL_HANG_S, *extra, env=env, timeout=REHEARSAL_HANG_S + 300)


def test_rehearsal_on_the_rig_reports_faults_and_completion(tmp_path, ros_env):
    """Real clock, a short motion, a biased load cell from 0.2 s of lab time (a fault of the plant's
    transducers, not of the signal path): the report says the test completed with every step, nothing is
    counted as a recording drop, and the PDTC integrated the (biased) measured forces it got.  No operator
    resets a rehearsal: its watchdogs ride out this machine's stalls, and the emulated plant waits through an
    AC's stall for its next current (conftest.stall_tolerant, plant_waits: the plan loses no DAQ sample, so
    every sample is answered), so that only the fault plan acts on it.  The signal-path faults that rule out
    the plant's wait (lost DAQ samples) are counted in the test below."""
    faults = tmp_path / "faults.yaml"
    faults.write_text(yaml.safe_dump({"seed": 2, "faults": [
        {"kind": "sensor", "channel": "force", "floor": 1, "mode": "bias", "value": 2000.0, "start": 0.2}]}))
    out = tmp_path / "reh"
    cfg = stall_tolerant(tmp_path)
    proc = _rehearse(cfg, faults, out, ros_env)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    r = json.loads((out / "rehearsal.json").read_text())
    assert r["completed"] and r["steps_completed"] == r["steps"] == 19
    assert r["faults"] == ["force floor 1: bias 2000, from 0.2 s"], r["faults"]
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "completed" and result["bag_status"] == "completed"
    assert result["node_reports"]["actuator_controller"]["trips"] == "0"
    assert result["dropped_messages"] in ("{}", {}), result["dropped_messages"]
    assert (out / "rehearsal.png").stat().st_size > 10_000 and "COMPLETED" in (out / "rehearsal.md").read_text()
    assert_integrates_measured_forces(out, cfg)


def test_a_rehearsal_that_drops_daq_samples_counts_each_as_its_plan_draws_it(tmp_path, ros_env):
    """Real clock, 5 % of the DAQ samples lost on the way (a signal-path fault): the building counts each one it
    drops, exactly as the plan's seeded generator draws them (fault i: its own generator, seeded [seed, i];
    one draw per sample it sends, lost below the rate), and none is mistaken for a recording drop (the
    recorder has every sample the building did publish).  Whether the test completes is not asserted: the
    plant cannot wait for an answer to a sample the AC never got (conftest.stall_tolerant, plant_waits=False),
    so a stall of the AC alone may trip an interlock; the rehearsal then holds and ends after its hold
    timeout.  Either way the exit code, the report and the bag agree: every step the PDTC completed is in the
    bag, integrated from the measured forces (the test above asserts completion, on a plan the plant waits
    through)."""
    seed, rate = 2, 0.05
    faults = tmp_path / "faults.yaml"
    faults.write_text(yaml.safe_dump({"seed": seed, "faults": [
        {"kind": "drop", "topic": "/daq/measurement", "rate": rate}]}))
    out = tmp_path / "reh"
    cfg = stall_tolerant(tmp_path, plant_waits=False)  # (the plan drops DAQ samples)
    proc = _rehearse(cfg, faults, out, ros_env, "--hold-timeout", 5)
    r = json.loads((out / "rehearsal.json").read_text())
    assert proc.returncode == (0 if r["completed"] else 1), proc.stderr + proc.stdout
    md = (out / "rehearsal.md").read_text()
    assert ("COMPLETED" if r["completed"] else "DID NOT COMPLETE") in md and (out / "rehearsal.png").is_file()
    assert r["steps"] == 19 and r["faults"] == ["drop on /daq/measurement: 5.0% lost, from 0 s"], r
    result = json.loads((out / "result.json").read_text())
    building = result["node_reports"]["building"]
    dropped = int(building.get("fault-dropped /daq/measurement", 0))
    sent = int(building["published /daq/measurement"]) + dropped  # the samples it tried to send
    expected = int((np.random.default_rng([seed, 0]).random(sent) < rate).sum())
    assert sent > 0 and dropped == expected, (dropped, expected, sent)
    assert int(r["fault_effects"].get("building: fault-dropped /daq/measurement", 0)) == dropped, r["fault_effects"]
    # the bag (whose custom data an aborted result.json does not copy): every sample the building published
    meta = custom_data(out / "bag")
    assert json.loads(meta["pdtm.recorded_counts"])["/daq/measurement"] == int(building["published /daq/measurement"])
    assert json.loads(meta["pdtm.dropped"]) == {}, meta["pdtm.dropped"]
    assert_integrates_measured_forces(out, cfg, r["steps_completed"])


def test_a_tripped_rehearsal_ends_after_its_hold_timeout_and_says_why(tmp_path, ros_env):
    """No operator in a rehearsal: a displacement limit the test crosses trips the AC, the PDTC holds, and
    after --hold-timeout the rehearsal ends, not completed, with the trip in its report (sim clock)."""
    from conftest import CONFIG

    doc = yaml.safe_load(CONFIG.read_text())
    doc["actuator_controller"]["ros__parameters"]["limits"]["displacement"] = [3.0e-5, 3.0e-5]
    config = tmp_path / "limits.yaml"
    config.write_text(yaml.safe_dump(doc))
    faults = tmp_path / "faults.yaml"
    faults.write_text(yaml.safe_dump({"seed": 1, "faults": [
        {"kind": "sensor", "channel": "force", "floor": 1, "mode": "bias", "value": 2000.0}]}))
    out = tmp_path / "reh"
    proc = pdtm("rehearse", config, "--faults", faults, "--clock", "sim", "--duration", "0.3", "--out", out,
                "--quiet", "--hold-timeout", 3, "--timeout", REHEARSAL_HANG_S, env=ros_env,
                timeout=REHEARSAL_HANG_S + 300)
    assert proc.returncode == 1, proc.stderr + proc.stdout
    assert "DID NOT COMPLETE" in proc.stdout and "displacement limit" in proc.stdout, proc.stdout
    r = json.loads((out / "rehearsal.json").read_text())
    assert not r["completed"] and r["steps_completed"] < r["steps"]
    # ended by the hold timeout (not by --timeout, a hang guard)
    assert json.loads((out / "result.json").read_text())["reason"].startswith("the PDTC held for 3 s")
    assert r["bag_status"] == "aborted"


def test_rehearsal_refuses_a_bad_plan_before_starting(tmp_path, ros_env):
    faults = tmp_path / "faults.yaml"
    faults.write_text(yaml.safe_dump({"faults": [{"kind": "latency", "topic": "/building/position", "delay": 0.01}]}))
    proc = pdtm("rehearse", "--faults", faults, "--duration", "0.2", "--out", tmp_path / "x", env=ros_env, timeout=60)
    assert proc.returncode == 2 and "not a rig topic" in proc.stderr and not (tmp_path / "x").exists()


def test_shipped_example_plan_is_valid():
    from conftest import ROOT

    p = FaultPlan.load(ROOT / "config" / "faults_example.yaml", 2, topics=TOPICS)
    assert [f.kind for f in p.faults] == ["jitter", "drop", "sensor", "sensor", "actuator"]
