"""The compiled servo path (issue 30): the composed plant's servo ticks and the AC's, each process's in one
nopython loop on rcl (pdtm_ros/ros/compiled), against the nodes' Python path — real rclpy, real processes,
`pdtm rig --servo`."""
import json

import numpy as np
import pytest
import yaml

from conftest import CONFIG, SHORT, assert_same_servo_messages, batch_run, config_with_line, pdtm
from pdtm_ros.nodes.recorder import SERVO_TAKE
from pdtm_ros.ros.lab_node import SERVO_LOOP
from pdtm_ros.records.history import history_from_bag
from test_rig import _equals_reference

# The suite's test on a specimen that yields within SHORT: story yield shears of 300 and 150 N instead of 150
# and 110 kN (yield drifts F_y / K_0 of 12.5 and 8.3 µm), so both Q-hyst stories leave their elastic branch
# (test_the_yielding_specimen_yields_in_both_stories) and the hysteresis kernels run on both servo paths.
YIELD_FORCE = (300.0, 150.0)
YIELDING = config_with_line(CONFIG, r"^    yield_force: \[150\.0e\+3, 110\.0e\+3\](.*)$",
                            lambda m: f"    yield_force: [{YIELD_FORCE[0]}, {YIELD_FORCE[1]}]{m.group(1)}")


def _rig(config, ac, servo, *extra):
    return lambda d: ("rig", config, "--duration", SHORT, "--ac", ac, "--clock", "sim", "--servo", servo, *extra,
                      "--out", d / "out", "--quiet", "--timeout", 210)


batch_run("rig-realistic-compiled")(_rig(CONFIG, "realistic", "compiled"))
batch_run("rig-realistic-none-compiled")(_rig(CONFIG, "realistic", "compiled", "--compose", "none"))
batch_run("rig-ideal-compiled")(_rig(CONFIG, "ideal", "compiled"))
batch_run("rig-yielding")(_rig(YIELDING, "realistic", "python"))
batch_run("rig-yielding-compiled")(_rig(YIELDING, "realistic", "compiled"))
# each compiled job: (its config, AC, the Python path's job of the same test, the processes with a compiled loop)
COMPILED = {"rig-realistic-compiled": (CONFIG, "realistic", "rig-realistic", {"plant", "actuator_controller"}),
            "rig-realistic-none-compiled": (CONFIG, "realistic", "rig-realistic", {"actuator_controller"}),
            "rig-ideal-compiled": (CONFIG, "ideal", "rig-ideal", set()),  # (no servo-rate loop: the recorder's take)
            "rig-yielding-compiled": (YIELDING, "realistic", "rig-yielding", {"plant", "actuator_controller"})}


@pytest.mark.batch_runs(*COMPILED)
@pytest.mark.parametrize("job", list(COMPILED))
def test_the_compiled_loops_equal_the_reference(batch_runs, reference, job):
    """The AC and the composed plant (--compose plant), or the AC alone (--compose none: the building and the
    actuators on their Python path), ticked by their compiled loops, give the reference run's numbers, every
    tick; so does the ideal AC's rig, whose recorder alone takes compiled."""
    config, ac, _python, loops = COMPILED[job]
    ref_result, counts = _equals_reference(batch_runs[job], reference, ac, config)
    result = json.loads((batch_runs[job][1] / "result.json").read_text())
    compiled = {process for process, nodes in result["processes"].items()
                if all(result["node_reports"][n].get(SERVO_LOOP) for n in nodes)}
    assert compiled == loops, result["node_reports"]
    assert result["node_reports"]["recorder"][SERVO_TAKE] == "compiled take"  # (its bag: the test below)
    if ac == "ideal":  # one DAQ sample a step, at the step's end (the building imposes each command)
        assert counts["/daq/measurement"] >= ref_result["steps"]
        return
    ticks = ref_result["steps"] * (ref_result["ramp_ticks"] + ref_result["hold_ticks"])
    assert counts["/ac/valve_current"] == ticks
    assert ticks + 1 <= counts["/daq/measurement"] <= ticks + 2
    assert result["node_reports"]["actuator_controller"]["published /ac/valve_current"] == str(ticks)


@pytest.mark.batch_runs("rig-yielding-compiled")
def test_the_yielding_specimen_yields_in_both_stories(batch_runs):
    """The yielding test exercises the hysteresis: each story's drift, from the bag's true state, goes past its
    yield drift F_y / K_0 (the building's parameters), so both paths' equality above covers yielding stories."""
    doc = yaml.safe_load(YIELDING.read_text())["building"]["ros__parameters"]
    assert tuple(doc["yield_force"]) == YIELD_FORCE
    yield_drift = np.array(YIELD_FORCE) / np.array(doc["story_stiffness"])
    x = history_from_bag(batch_runs["rig-yielding-compiled"][1] / "bag", 2, 1024.0).x_true
    drift = np.abs(np.diff(np.column_stack([np.zeros(len(x)), x]), axis=1)).max(axis=0)
    assert (drift > yield_drift).all(), (drift, yield_drift)


@pytest.mark.batch_runs(*(job for entry in COMPILED.items() for job in (entry[0], entry[1][2])))
@pytest.mark.parametrize("job", list(COMPILED))
def test_both_servo_paths_record_the_same_bytes(batch_runs, job):
    """The compiled path's bag records the Python path's servo messages and PsD states
    (conftest.assert_same_servo_messages: sim clock, the same test gives the same messages whatever runs the
    ticks), whichever take the recorder used: its Python path's in the first, the compiled one in the
    second."""
    runs = [batch_runs[name][1] for name in (COMPILED[job][2], job)]
    takes = [json.loads((out / "result.json").read_text())["node_reports"]["recorder"][SERVO_TAKE] for out in runs]
    assert takes == ["python", "compiled take"], takes
    topics = assert_same_servo_messages(*(out / "bag" for out in runs))
    assert len(topics) == (4 if COMPILED[job][1] == "ideal" else 7), topics  # (ideal: no current, no force)


@pytest.mark.parametrize("extra, why", [
    (("--clock", "real"), "sim clock only"),
    (("--compose", "all"), "--compose all"),
    (("--faults", "SENSOR_PLAN", "--clock", "sim"), "inject no faults"),
])
def test_what_the_compiled_loop_cannot_run_is_refused_before_anything_starts(tmp_path, extra, why):
    out = tmp_path / "out"
    command = "rehearse" if extra[0] == "--faults" else "rig"
    if command == "rehearse":  # a plan the sim clock can run: a stuck displacement transducer
        plan = tmp_path / "plan.yaml"
        plan.write_text("faults:\n  - {kind: sensor, channel: displacement, floor: 1, mode: stuck, start: 0.1}\n")
        extra = tuple(str(plan) if e == "SENSOR_PLAN" else e for e in extra)
    proc = pdtm(command, CONFIG, "--duration", SHORT, "--servo", "compiled", *extra, "--out", out, "--quiet")
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--servo compiled" in lines[0] and why in lines[0], proc.stderr
    assert not out.exists()
