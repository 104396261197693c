"""The compiled servo path (issue 30): the composed plant's servo ticks in one nopython loop on rcl
(pdtm_ros/ros/compiled), against the nodes' Python path — real rclpy, real processes, `pdtm rig --servo`."""
import pytest

from conftest import CONFIG, SHORT, batch_run, pdtm
from pdtm_ros.io.bag import read_messages
from pdtm_ros.interfaces import SERVO_TOPICS, T_PSD_STATE
from test_rig import _equals_reference

batch_run("rig-realistic-compiled")(lambda d: (
    "rig", CONFIG, "--duration", SHORT, "--ac", "realistic", "--clock", "sim", "--servo", "compiled",
    "--out", d / "out", "--quiet", "--timeout", 210))


@pytest.mark.batch_runs("rig-realistic-compiled")
def test_the_compiled_plant_loop_equals_the_reference(batch_runs, reference):
    """The composed plant ticked by the compiled loop gives the reference run's numbers, every tick."""
    ref_result, counts = _equals_reference(batch_runs["rig-realistic-compiled"], reference, "realistic")
    ticks = ref_result["steps"] * (ref_result["ramp_ticks"] + ref_result["hold_ticks"])
    assert counts["/ac/valve_current"] == ticks
    assert ticks + 1 <= counts["/daq/measurement"] <= ticks + 2


@pytest.mark.batch_runs("rig-realistic", "rig-realistic-compiled")
def test_both_servo_paths_record_the_same_bytes(batch_runs):
    """Every servo message and every PsD state of the compiled path's bag is, byte for byte and in order, the
    Python path's (sim clock: the same test gives the same messages whatever runs the ticks)."""
    bags = [batch_runs[name][1] / "bag" for name in ("rig-realistic", "rig-realistic-compiled")]
    for topic in (*SERVO_TOPICS, T_PSD_STATE):
        python, compiled = ([raw for _t, _time, raw in read_messages(bag, [topic])] for bag in bags)
        assert len(python) > 29, topic  # (at least one message a PsD step on each)
        assert len(compiled) == len(python), topic
        assert compiled == python, topic


@pytest.mark.parametrize("extra, why", [
    (("--clock", "real"), "sim clock only"),
    (("--compose", "none"), "runs the composed plant"),
    (("--ac", "ideal"), "needs the realistic AC"),
    (("--faults", "SENSOR_PLAN", "--clock", "sim"), "injects no faults"),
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
