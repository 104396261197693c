"""The distributed rig: real rclpy nodes in real processes, started by `pdtm rig`.

Each rig here gets its own DDS domain and localhost-only discovery (the
``ros_env`` fixture).  Motions are short so that the module stays within a
couple of minutes; node start-up (imports, DDS discovery) dominates, so
the sim-clock runs that several tests check are run once per session
(conftest's batch runs ``rig-ideal`` and ``rig-realistic``, shared with
test_analysis.py), and the sim-clock tests that stop a rig midway are
batch scenarios, run alongside the other batch jobs.
"""
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import (CONFIG, ROOT, SHORT, assert_integrates_measured_forces, batch_run, batch_scenario, node_pid,
                      pdtm, project_processes, shm_held_by, stall_tolerant, start_rig, wait_for_step)
from pdtm_ros.io.bag import bag_metadata, custom_data
from pdtm_ros.platform.dds import lock_held
from pdtm_ros.ros.intra_process import container_profile_prefix
from pdtm_ros.records.history import history_from_bag


def _rig(tmp_path, env, ac, clock="sim", duration=SHORT, name=None, timeout=240):
    out = tmp_path / (name or f"rig-{ac}-{clock}")
    proc = pdtm("rig", CONFIG, "--duration", duration, "--ac", ac, "--clock", clock, "--out", out, "--quiet",
                "--timeout", timeout - 30, env=env, timeout=timeout)
    return proc, out


COMPOSE_MODES = ("plant", "none", "all")  # plant (the default) is conftest's rig-ideal / rig-realistic
for _ac in ("ideal", "realistic"):
    for _mode in COMPOSE_MODES[1:]:
        batch_run(f"rig-{_ac}-{_mode}")(lambda d, ac=_ac, mode=_mode: (
            "rig", CONFIG, "--duration", SHORT, "--ac", ac, "--clock", "sim", "--compose", mode,
            "--out", d / "out", "--quiet", "--timeout", 210))


def _rig_run_name(ac: str, mode: str) -> str:
    return f"rig-{ac}" if mode == "plant" else f"rig-{ac}-{mode}"


@pytest.mark.batch_runs(*(_rig_run_name(ac, m) for ac in ("ideal", "realistic") for m in COMPOSE_MODES))
@pytest.mark.parametrize("mode", COMPOSE_MODES)
@pytest.mark.parametrize("ac", ["ideal", "realistic"])
def test_sim_rig_equals_reference(batch_runs, reference, ac, mode):
    """Every compose mode (which nodes share a process) gives the reference run's numbers."""
    ref_result, counts = _equals_reference(batch_runs[_rig_run_name(ac, mode)], reference, ac)
    assert counts["/pdtc/state"] == ref_result["steps"] + 1
    if ac == "realistic":
        ticks = ref_result["steps"] * (ref_result["ramp_ticks"] + ref_result["hold_ticks"])
        assert counts["/ac/valve_current"] == ticks
        # the plant runs at most one tick past the last PDTC reading (the AC output is one period behind)
        assert ticks + 1 <= counts["/daq/measurement"] <= ticks + 2


def _equals_reference(run, reference, ac, config=CONFIG) -> tuple[dict, dict]:
    """The sim rig ``run`` (batch outcome) of ``config`` completed, gave the reference run's numbers to 1e-9
    and left no process: (the reference's result, the bag's message count per topic)."""
    proc, out = run
    assert proc.returncode == 0, proc.stdout + proc.stderr
    ref, ref_result, _ = reference(SHORT, ac, config)
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "completed" and result["bag_status"] == "completed"
    assert json.loads(result["dropped_messages"]) == {}
    # every process's CPU share, the PDTC's too (gone when the test ended: from its last report); how much
    # CPU each used is a figure of the machine (bench/bench_rig.py), not asserted here
    assert set(result["cpu_share"]) == set(result["processes"])
    assert all(isinstance(c, float) and c >= 0 for c in result["cpu_share"].values()), result["cpu_share"]
    if ac == "realistic":  # where the CPU went in the test phase, by process and thread, where the launcher's
        # sampler saw the process in that phase (a short phase on a loaded machine may show none)
        threads = result["test_phase_threads"]
        assert set(threads) <= set(result["processes"])
        for entry in threads.values():
            assert 0 <= entry["window_s"] <= result["test_phase_s"]
            assert all(use["cpu_s"] >= 0 for use in entry["threads"].values())
    hist = history_from_bag(out / "bag", 2, 1024.0)
    assert len(hist.d) == len(ref["d"]) == ref_result["steps"] + 1
    for key in ("d", "v", "a", "d_cmd", "x_meas", "f_meas", "x_true", "r_true", "t", "ag"):
        rig_v, ref_v = getattr(hist, key), ref[key]
        scale = max(np.abs(ref_v).max(), 1e-300)
        assert np.abs(rig_v - ref_v).max() <= 1e-9 * scale, key
    assert result["peak_displacement"] == pytest.approx(ref_result["peak_displacement"], rel=1e-9)
    # every node ran to the end and left; nothing of this rig is still running
    assert project_processes(str(out)) == []
    meta = bag_metadata(out / "bag")
    assert meta["storage_identifier"] == "mcap"
    return ref_result, {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}


def _recording(d, topics: list[str]) -> Path:
    """The shipped config with ``recorder.topics`` set to ``topics``, written into ``d``."""
    doc = yaml.safe_load(CONFIG.read_text())
    doc["recorder"]["ros__parameters"]["topics"] = topics
    (d / "recording.yaml").write_text(yaml.safe_dump(doc))
    return d / "recording.yaml"


batch_run("rig-some-topics")(lambda d: ("rig", _recording(d, ["/daq/measurement"]), "--duration", SHORT, "--clock",
                                        "sim", "--out", d / "out", "--quiet", "--timeout", 210))


@pytest.mark.batch_runs("rig-some-topics")
def test_a_recorder_of_some_topics_records_them_and_what_the_result_needs(batch_runs, reference):
    """``recorder.topics`` lists the DAQ only: the writers of the other servo topics do not wait for the
    recorder, the bag holds the DAQ and what the result and pdtm analyze need, and the numbers are the reference's."""
    ref_result, counts = _equals_reference(batch_runs["rig-some-topics"], reference, "realistic")
    out = batch_runs["rig-some-topics"][1]
    analysed = pdtm("analyze", out, "--out", out / "analysis")
    assert analysed.returncode == 0, analysed.stdout + analysed.stderr
    assert set(counts) - {"/pdtm/params_file"} == {"/daq/measurement", "/pdtc/state", "/pdtc/status",
                                                   "/building/true_state", "/pdtm/test_parameters"}
    ticks = ref_result["steps"] * (ref_result["ramp_ticks"] + ref_result["hold_ticks"])
    assert ticks + 1 <= counts["/daq/measurement"] <= ticks + 2


def test_a_recorder_topic_the_rig_does_not_carry_is_refused_before_anything_starts(tmp_path, ros_env):
    cfg = _recording(tmp_path, ["/clock"])  # a real-clock rig has no /clock
    out = tmp_path / "out"
    proc = pdtm("rig", cfg, "--duration", SHORT, "--clock", "real", "--out", out, "--quiet",
                env=ros_env, timeout=60)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "recorder.topics: ['/clock'] are not rig topics" in proc.stderr and "/daq/measurement" in proc.stderr
    assert not out.exists() or not any(out.iterdir())


@pytest.mark.batch_runs("rig-ideal", "rig-realistic")
def test_realistic_rig_tracks_with_error_ideal_without(batch_runs):
    """The ideal AC imposes the command exactly; the realistic one leaves a tracking error."""
    proc, out = batch_runs["rig-ideal"]
    assert proc.returncode == 0, proc.stderr
    ideal = history_from_bag(out / "bag", 2, 1024.0)
    np.testing.assert_array_equal(ideal.x_true, ideal.d_cmd)
    proc, out = batch_runs["rig-realistic"]
    assert proc.returncode == 0, proc.stderr
    real = history_from_bag(out / "bag", 2, 1024.0)
    err = np.abs(real.x_true - real.d_cmd)[1:]
    assert err.max() > 1e-3 * np.abs(real.d_cmd).max()


@pytest.mark.parametrize("rate", [1024.0, 2048.0])
def test_real_clock_rig_completes_and_integrates_the_measured_forces(tmp_path, ros_env, rate):
    """Real clock at the lab's two servo rates, the plant composed (the default): a short motion completes, the
    bag holds every step, and the PDTC's displacements are eq. (2) on the measured forces (conftest).  Its
    watchdogs ride out this machine's stalls (conftest.stall_tolerant); its timing is a bench figure
    (bench/bench_rig.py: late ticks, closure, lab/wall against the bare deadline loop)."""
    cfg = stall_tolerant(tmp_path, servo_rate_hz=rate)
    out = tmp_path / "rig"
    proc = pdtm("rig", cfg, "--duration", "0.2", "--ac", "realistic", "--clock", "real", "--out", out, "--quiet",
                "--timeout", 200, env=ros_env, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "completed" and result["servo_rate_hz"] == rate and result["steps"] == 19
    assert result["processes"]["plant"] == ["building", "hydraulic_actuators"]
    assert result["node_reports"]["actuator_controller"]["trips"] == "0"
    assert custom_data(out / "bag")["pdtm.status"] == "completed"
    assert_integrates_measured_forces(out, cfg)


def _start_rig(tmp_path, env, name, duration="3", servo="python"):
    out = tmp_path / name
    return start_rig(out, env, duration, servo=servo), out


def _wait_for_steps(out, proc):
    """Block until the test is under way and has run a few steps (its PDTC's checkpoint says step 5)."""
    wait_for_step(out, proc, 5)


_node_pid = node_pid  # (conftest: its own process or the lab_container hosting it)


def _killed_node_stops_the_rig(tmp_path, ros_env, servo="python", node="hydraulic_actuators"):
    """SIGKILL of the process hosting ``node`` mid-test (``servo``: its ticks' path)."""
    proc, out = _start_rig(tmp_path, ros_env, "killed", servo=servo)
    try:
        _wait_for_steps(out, proc)
        container = _node_pid(out, node)
        shm = shm_held_by(container)
        assert shm  # (the container's participant: a segment and its ports)
        os.kill(container, signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1  # (docs/rig.md: a crash of a node or a container stops the rig, exit 1)
    assert node in stderr and "died" in stderr, stderr
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "aborted" and node in result["reason"]
    assert custom_data(out / "bag")["pdtm.status"] == "aborted"
    assert project_processes(str(out)) == []
    # the container's DDS profile went when its participant had read it: a SIGKILL leaves no file behind
    assert list(Path(tempfile.gettempdir()).glob(container_profile_prefix(container) + "*")) == []
    # nor its Fast DDS shared memory: the launcher removed what the dead process left in /dev/shm (this one's, or
    # that of a rig of the batch that ended meanwhile: each removes every dead process's files made since it
    # started, so result.json's dead_shm_removed may be the other's). A port of the container's may be in use
    # again, its number taken by a participant started since (in another domain): then a live process holds it
    assert [p for p in shm if p.exists() and not lock_held(p)] == [], shm
    assert not any(p.with_name(p.name[:-3]).exists() for p in shm if "port" not in p.name), shm  # its segments
    return stderr, result


batch_scenario("rig-killed-node", cost=1.0)(_killed_node_stops_the_rig)
# the composed plant's compiled loop killed inside its wait on rcl (ros/compiled/plant_loop.py)
batch_scenario("rig-killed-node-compiled", cost=1.0)(lambda d, env: _killed_node_stops_the_rig(d, env, "compiled"))


# the AC's compiled loop killed (its process holds the AC alone; its loop thread waits on rcl for a DAQ sample)
batch_scenario("rig-killed-ac-compiled", cost=1.0)(
    lambda d, env: _killed_node_stops_the_rig(d, env, "compiled", "actuator_controller"))
KILLED = ["rig-killed-node", "rig-killed-node-compiled", "rig-killed-ac-compiled"]


@pytest.mark.batch_runs(*KILLED)
@pytest.mark.parametrize("job", KILLED)
def test_killed_node_stops_the_rig(batch_runs, job):
    batch_runs[job]  # the scenario above, in the session's batch


@pytest.mark.batch_runs("rig-killed-ac-compiled")
def test_a_killed_compiled_ac_is_named_with_its_last_log_lines(batch_runs):
    stderr, result = batch_runs["rig-killed-ac-compiled"]
    said = "node 'actuator_controller' died (exit code -9)"
    assert said in stderr and said in result["reason"], stderr
    assert "last lines of" in result["reason"] and "actuator_controller.log" in result["reason"], result["reason"]


@pytest.mark.batch_runs("rig-killed-node", "rig-killed-node-compiled")
@pytest.mark.parametrize("job", ["rig-killed-node", "rig-killed-node-compiled"])
def test_killed_container_stops_the_rig_and_names_its_nodes(batch_runs, job):
    """The default rig composes the plant: killing hydraulic_actuators (above) killed its container, with
    the building in it; the launcher names the process, every node it hosted, and shows its last log lines
    (on either servo path)."""
    stderr, result = batch_runs[job]
    said = "process 'plant' (nodes building, hydraulic_actuators) died (exit code -9)"
    assert said in stderr and said in result["reason"], stderr
    assert "last lines of" in result["reason"] and "plant.log" in result["reason"]
    assert "[building]" in result["reason"] or "[hydraulic_actuators]" in result["reason"], result["reason"]


STUCK_SHUTDOWN = """
import os, signal, sys, time
from pdtm_ros.ros import runner
from pdtm_ros.nodes.building import BuildingNode

runner.SHUTDOWN_LIMIT_S = 1.0


class StuckBuilding(BuildingNode):
    def destroy_node(self):  # a ROS shutdown that never ends (as a DDS participant's teardown might)
        print("destroy_node: stuck", file=sys.stderr, flush=True)
        time.sleep(3600)


def stopped_at_once():
    node = StuckBuilding()
    os.kill(os.getpid(), signal.SIGTERM)  # (the launcher gone: PR_SET_PDEATHSIG's SIGTERM)
    return node


raise SystemExit(runner.run_node(stopped_at_once, ["building", "--ros-args", "--params-file", sys.argv[1]]))
"""


def test_a_node_process_whose_ros_shutdown_hangs_still_ends_and_says_so(ros_env):
    """A node process never outlives its rig: stopped by SIGTERM, with its node's destruction stuck (here for
    an hour), it exits SHUTDOWN_LIMIT_S after its node stopped (1 s here), with its exit code (0: a signal
    before the test) and a line on stderr that says why (ros/runner.py)."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", STUCK_SHUTDOWN, str(CONFIG)], cwd=ROOT, env=ros_env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert "stopped before the test started: signal SIGTERM" in proc.stderr and "destroy_node: stuck" in lines
    assert lines[-1] == ("building: still not ended 1 s after its nodes stopped (its ROS shutdown is stuck); "
                         "exiting now with code 0"), proc.stderr


def test_the_shared_memory_of_dead_processes_goes_and_the_living_keep_theirs(tmp_path):
    """remove_dead_shm's rules on a directory laid out as Fast DDS lays out /dev/shm: a segment or port whose lock
    file nobody holds goes, with its lock file and a port's semaphore; one a live process holds stays, as do those
    from before the rig started, one made less than SETTLE_S ago (a participant still being made), and files of
    another program."""
    import fcntl
    from pdtm_ros.platform.dds import SETTLE_S, remove_dead_shm

    now = time.time()

    def made(name: str, age: float) -> Path:
        for f in (name, f"{name}_el") + ((f"sem.{name}_mutex",) if "port" in name else ()):
            (tmp_path / f).write_bytes(b"x")
            os.utime(tmp_path / f, (now - age, now - age))
        return tmp_path / f"{name}_el"

    made("fastrtps_0123456789abcdef", 10)  # dead
    made("fastrtps_port7011", 10)  # dead
    alive = made("fastrtps_fedcba9876543210", 10)
    made("fastrtps_00000000deadbeef", 1000)  # dead, from before the rig
    made("fastrtps_port7012", SETTLE_S / 4)  # dead or in the making: too young to tell
    (tmp_path / "someone_else_el").write_bytes(b"x")
    with open(alive, "rb") as holder:
        fcntl.flock(holder, fcntl.LOCK_EX)
        assert remove_dead_shm(now - 100, tmp_path) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([
        "fastrtps_fedcba9876543210", "fastrtps_fedcba9876543210_el",
        "fastrtps_00000000deadbeef", "fastrtps_00000000deadbeef_el",
        "fastrtps_port7012", "fastrtps_port7012_el", "sem.fastrtps_port7012_mutex", "someone_else_el"])


@batch_scenario("rig-sigterm", cost=0.8)
def _sigterm_stops_the_rig_and_marks_the_bag_aborted(tmp_path, ros_env):
    proc, out = _start_rig(tmp_path, ros_env, "sigterm")
    try:
        _wait_for_steps(out, proc)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0
    assert "SIGTERM" in stderr
    meta = custom_data(out / "bag")
    assert meta["pdtm.status"] == "aborted"
    assert json.loads((out / "result.json").read_text())["status"] == "aborted"
    assert project_processes(str(out)) == []


@pytest.mark.batch_runs("rig-sigterm")
def test_sigterm_stops_the_rig_and_marks_the_bag_aborted(batch_runs):
    batch_runs["rig-sigterm"]  # the scenario above, in the session's batch


def _bad_config(tmp_path, mutate):
    doc = yaml.safe_load(CONFIG.read_text())
    mutate(doc)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.mark.parametrize("what,mutate,needle", [
    ("condition (5)", lambda d: d["actuator_controller"]["ros__parameters"].update(gd=[100.0, 100.0]),
     "condition (5)"),
    ("unstable T_e", lambda d: d["/**"]["ros__parameters"].update(time_step=0.05, ramp_time=0.0625),
     "stability limit"),
])
def test_bad_config_never_starts_the_rig(tmp_path, ros_env, what, mutate, needle):
    cfg = _bad_config(tmp_path, mutate)
    out = tmp_path / "never"
    proc = pdtm("rig", cfg, "--duration", SHORT, "--out", out, "--quiet", env=ros_env, timeout=60)
    assert proc.returncode == 2, (what, proc.stdout, proc.stderr)
    assert proc.stderr.startswith("pdtm: error:") and needle in proc.stderr, proc.stderr
    assert not out.exists()
    assert project_processes(str(out)) == []
