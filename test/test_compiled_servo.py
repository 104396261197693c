"""The compiled servo path (issue 30): the composed plant's servo ticks and the AC's, each process's in one
nopython loop on rcl (pdtm_ros/ros/compiled), against the nodes' Python path — real rclpy, real processes,
`pdtm rig --servo`."""
import json

import pytest

from conftest import CONFIG, SHORT, batch_run, pdtm
from pdtm_ros.io.bag import read_messages
from pdtm_ros.interfaces import SERVO_TOPICS, T_PSD_STATE
from pdtm_ros.nodes.recorder import SERVO_TAKE
from pdtm_ros.ros.lab_node import SERVO_LOOP
from test_rig import _equals_reference

batch_run("rig-realistic-compiled")(lambda d: (
    "rig", CONFIG, "--duration", SHORT, "--ac", "realistic", "--clock", "sim", "--servo", "compiled",
    "--out", d / "out", "--quiet", "--timeout", 210))
batch_run("rig-realistic-none-compiled")(lambda d: (
    "rig", CONFIG, "--duration", SHORT, "--ac", "realistic", "--clock", "sim", "--servo", "compiled",
    "--compose", "none", "--out", d / "out", "--quiet", "--timeout", 210))
COMPILED = {"rig-realistic-compiled": {"plant", "actuator_controller"},  # the processes with a compiled loop
            "rig-realistic-none-compiled": {"actuator_controller"}}


@pytest.mark.batch_runs(*COMPILED)
@pytest.mark.parametrize("job", list(COMPILED))
def test_the_compiled_loops_equal_the_reference(batch_runs, reference, job):
    """The AC and the composed plant (--compose plant), or the AC alone (--compose none: the building and the
    actuators on their Python path), ticked by their compiled loops, give the reference run's numbers, every
    tick."""
    ref_result, counts = _equals_reference(batch_runs[job], reference, "realistic")
    ticks = ref_result["steps"] * (ref_result["ramp_ticks"] + ref_result["hold_ticks"])
    assert counts["/ac/valve_current"] == ticks
    assert ticks + 1 <= counts["/daq/measurement"] <= ticks + 2
    result = json.loads((batch_runs[job][1] / "result.json").read_text())
    compiled = {process for process, nodes in result["processes"].items()
                if all(result["node_reports"][n].get(SERVO_LOOP) for n in nodes)}
    assert compiled == COMPILED[job], result["node_reports"]
    assert result["node_reports"]["actuator_controller"]["published /ac/valve_current"] == str(ticks)
    assert result["node_reports"]["recorder"][SERVO_TAKE] == "compiled take"  # (its bag: the test below)


@pytest.mark.batch_runs("rig-realistic", *COMPILED)
@pytest.mark.parametrize("job", list(COMPILED))
def test_both_servo_paths_record_the_same_bytes(batch_runs, job):
    """Every servo message of the compiled path's bag is, byte for byte, at the same bag time (its tick) and in
    order, the Python path's, and every PsD state is the Python path's byte for byte, in order (sim clock: the
    same test gives the same messages whatever runs the ticks, and whichever take the recorder used: its
    Python path's in the first, the compiled one in the second).  A PsD state's bag time is not compared: it
    arrives by callback and gets the newest tick the recorder had taken then (io/bag.py TickTime), which
    depends on how the recorder's executor was scheduled; two runs of one path differ there by a tick."""
    runs = [batch_runs[name][1] for name in ("rig-realistic", job)]
    takes = [json.loads((out / "result.json").read_text())["node_reports"]["recorder"][SERVO_TAKE] for out in runs]
    assert takes == ["python", "compiled take"], takes
    bags = [out / "bag" for out in runs]
    for topic in (*SERVO_TOPICS, T_PSD_STATE):
        timed = topic != T_PSD_STATE
        python, compiled = ([(time if timed else None, raw) for _t, time, raw in read_messages(bag, [topic])]
                            for bag in bags)
        assert len(python) > 29, topic  # (at least one message a PsD step on each)
        assert len(compiled) == len(python), topic
        assert compiled == python, topic


@pytest.mark.parametrize("extra, why", [
    (("--clock", "real"), "sim clock only"),
    (("--compose", "all"), "--compose all"),
    (("--ac", "ideal"), "need the realistic AC"),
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
