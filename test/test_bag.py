"""Bags: round trip, a recorder killed mid-test or stopped by a signal, torn chunks, repair."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import CONFIG, ROOT, batch_scenario, pdtm, project_processes
from pdtm_ros.io.bag import (BagError, BagWriter, TopicInfo, bag_metadata, custom_data, deserialize, read_messages,
                          repair, ros2msg_schema, typestore)
from pdtm_ros.params.config import load_config
from pdtm_ros.records.history import history_from_bag


def _joint_state_cdr(i: int) -> bytes:
    ts = typestore()
    JointState = ts.types["sensor_msgs/msg/JointState"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    msg = JointState(header=Header(stamp=Time(sec=i // 1000, nanosec=(i % 1000) * 1_000_000), frame_id=""),
                     name=["floor_1", "floor_2"], position=np.array([i * 1e-6, -i * 1e-6]),
                     velocity=np.array([], dtype=float), effort=np.array([float(i), 2.0 * i]))
    return bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/JointState"))


def _write_bag(path, n=5000):
    w = BagWriter(path)
    w.add_topic(TopicInfo("/daq/measurement", "sensor_msgs/msg/JointState"))
    sent = [_joint_state_cdr(i) for i in range(n)]
    for i, data in enumerate(sent):
        w.add("/daq/measurement", data, 1_000_000 * (i + 1))
    return w, sent


def test_round_trip_keeps_cdr_bytes_and_counts(tmp_path):
    w, sent = _write_bag(tmp_path / "bag")
    w.close({"pdtm.status": "completed"})
    got = [bytes(raw) for _t, _ts, raw in read_messages(tmp_path / "bag", ["/daq/measurement"])]
    assert got == sent
    assert list(read_messages(tmp_path / "bag", ["/actuators/force"])) == []  # a topic the bag does not hold
    meta = bag_metadata(tmp_path / "bag")
    assert meta["message_count"] == len(sent) and meta["storage_identifier"] == "mcap"
    assert custom_data(tmp_path / "bag")["pdtm.status"] == "completed"


def test_the_mcap_file_says_what_ros2_tools_need(tmp_path):
    """Read with the `mcap` library (not the writer's): the ros2 profile, the type's ros2msg schema, CDR
    messages on a channel with rosbag2's offered QoS, log and publish time as given, zstd chunks."""
    from mcap.reader import make_reader

    w, sent = _write_bag(tmp_path / "bag", n=100)
    w.close({"pdtm.status": "completed"})
    with open(tmp_path / "bag" / w.file_name, "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == "ros2"
        got = list(reader.iter_messages())
        summary = reader.get_summary()
    assert [bytes(m.data) for _s, _c, m in got] == sent
    schema, channel, message = got[-1]
    assert (schema.name, schema.encoding) == ("sensor_msgs/msg/JointState", "ros2msg")
    assert schema.data.decode().startswith(ros2msg_schema("sensor_msgs/msg/JointState").decode()[:40])
    assert channel.topic == "/daq/measurement" and channel.message_encoding == "cdr"
    assert "reliability: reliable" in channel.metadata["offered_qos_profiles"]
    assert message.log_time == message.publish_time == 100 * 1_000_000
    assert summary.statistics.message_count == 100
    assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}


def test_torn_chunk_is_repaired_not_a_traceback(tmp_path):
    w, sent = _write_bag(tmp_path / "bag")
    w.close({"pdtm.status": "completed"})
    mcap = next((tmp_path / "bag").glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: int(len(data) * 0.7)])  # the end of the file lost: chunks torn, no summary
    (tmp_path / "bag" / "metadata.yaml").unlink()
    with pytest.raises(BagError, match="repair"):
        list(read_messages(tmp_path / "bag", ["/daq/measurement"]))
    proc = pdtm("analyze", tmp_path / "bag")
    assert proc.returncode == 2 and "pdtm bag repair" in proc.stderr
    proc = pdtm("bag", "repair", tmp_path / "bag", check=True)
    assert "torn tail dropped" in proc.stdout
    got = [bytes(raw) for _t, _ts, raw in read_messages(tmp_path / "bag", ["/daq/measurement"])]
    assert 0 < len(got) < len(sent) and got == sent[: len(got)]
    assert custom_data(tmp_path / "bag")["pdtm.status"] == "aborted"
    assert list((tmp_path / "bag").glob("*.mcap.damaged"))


def test_repair_of_something_that_is_no_bag(tmp_path):
    proc = pdtm("bag", "repair", tmp_path)
    assert proc.returncode == 2 and "no .mcap file" in proc.stderr
    (tmp_path / "x.mcap").write_bytes(b"not an mcap at all")
    with pytest.raises(BagError, match="not a readable MCAP"):
        repair(tmp_path)


def _steps_on_disk(bag, copy) -> int:
    """PsD steps in the complete chunks of ``bag``'s file now, as `pdtm bag repair` would keep them (on a copy
    made at ``copy``)."""
    shutil.rmtree(copy, ignore_errors=True)
    if not list(bag.glob("*.mcap")):
        return 0
    copy.mkdir()
    for f in bag.glob("*.mcap"):
        shutil.copyfile(f, copy / f.name)
    try:
        repair(copy)
        return len(history_from_bag(copy, 2, 1024.0).d)
    except BagError:  # (no channel, or no step, on disk yet)
        return 0


@batch_scenario("recorder-killed", cost=1.5)
def _recorder_killed_mid_test_leaves_a_repairable_bag(tmp_path, ros_env):
    out = tmp_path / "killed-recorder"
    proc = subprocess.Popen([sys.executable, "-m", "pdtm_ros.cli", "rig", str(CONFIG), "--duration", "3",
                             "--out", str(out), "--quiet"], cwd=ROOT, env=ros_env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        log = out / "logs" / "building.log"
        deadline = time.monotonic() + 120
        while not (log.exists() and "tick 0" in log.read_text(errors="replace")):
            assert time.monotonic() < deadline and proc.poll() is None, "the rig did not start its test"
            time.sleep(0.2)
        # a few chunks on disk: the recorder writes a 256 KiB chunk every couple of PsD steps, but on a loaded
        # machine it may lag the PDTC by tens of steps (its readers' KEEP_ALL history), so wait until a repaired
        # copy of the bag as it is on disk holds more than 5 steps, however loaded the machine is
        while _steps_on_disk(out / "bag", tmp_path / "copy") <= 5:
            assert time.monotonic() < deadline and proc.poll() is None, "the recorder wrote no 6 PsD steps"
            time.sleep(0.5)
        rec = [int(line.split(":")[0]) for line in project_processes(str(out)) if "nodes.recorder " in line]
        assert rec, project_processes(str(out))
        os.kill(rec[0], signal.SIGKILL)
        _stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0 and "recorder" in stderr
    assert json.loads((out / "result.json").read_text())["status"] == "aborted"
    assert project_processes(str(out)) == []
    bag = out / "bag"
    assert not (bag / "metadata.yaml").exists()  # never claims to be complete
    pdtm("bag", "repair", bag, check=True)
    assert custom_data(bag)["pdtm.status"] == "aborted"
    hist = history_from_bag(bag, 2, 1024.0)
    # what the repaired bag keeps is the start of the test as the sim rig ran it, which is `pdtm simulate`'s
    # run of the same config and motion (bit for bit; 1e-9 as test_rig): steps 0..n-1, none lost in between
    ref_out = tmp_path / "reference"
    pdtm("simulate", CONFIG, "--duration", "3", "--out", ref_out, "--quiet", check=True)
    with np.load(ref_out / "history.npz") as z:
        ref = {k: z[k] for k in z.files}
    n = len(hist.d)
    assert 5 < n < len(ref["d"]), (n, len(ref["d"]))  # more than the 5 steps seen on disk; not the whole test
    for key in ("t", "ag", "d", "v", "a", "d_cmd", "x_meas", "f_meas"):
        scale = max(np.abs(ref[key]).max(), 1e-300)
        assert np.abs(getattr(hist, key) - ref[key][:n]).max() <= 1e-9 * scale, key
    # the specimen's true state (/building/true_state, a servo-rate topic recorded apart) for the steps whose
    # tick reached the file: those steps first, the same numbers
    have = ~np.isnan(hist.x_true).any(axis=1)
    m = int(have.sum())
    assert m > 0 and have[:m].all(), have
    for key in ("x_true", "r_true"):
        scale = max(np.abs(ref[key]).max(), 1e-300)
        assert np.abs(getattr(hist, key)[:m] - ref[key][:m]).max() <= 1e-9 * scale, key
    shutil.rmtree(out)


@pytest.mark.batch_runs("recorder-killed")
def test_recorder_killed_mid_test_leaves_a_repairable_bag(batch_runs):
    """The scenario above (a sim-clock rig), in the session's batch."""
    batch_runs["recorder-killed"]


def test_replay_republishes_recorded_bytes_with_timing(tmp_path, ros_env):
    """`pdtm replay` in its own process: a subscriber here gets every message, in order; the replay
    takes at least the bag's duration divided by the rate."""
    w, sent = _write_bag(tmp_path / "bag", n=300)  # 300 messages, 1 ms apart
    w.close({"pdtm.status": "completed"})
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    rclpy.init(args=[])
    try:
        node = rclpy.create_node("replay_probe")
        got = []
        node.create_subscription(JointState, "/daq/measurement", lambda m: got.append(m.effort[0]),
                                 QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE), raw=False)
        # --delay: the replay's wait for discovery before it plays (a volatile topic keeps nothing for a late
        # reader): the localhost announcements take 1.5-3 s to come fast (fastdds_localhost.xml), plus a stall
        proc = subprocess.Popen([sys.executable, "-m", "pdtm_ros.cli", "replay", str(tmp_path / "bag"),
                                 "--rate", "0.5", "--delay", "10", "--quiet"], cwd=ROOT, env=ros_env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        # take every message, however long this process stood still while the replay ran (its reader's
        # history holds them); 120 s and a failed replay only end a hang
        deadline = time.monotonic() + 120
        while len(got) < 300 and time.monotonic() < deadline and proc.poll() in (None, 0):
            rclpy.spin_once(node, timeout_sec=0.05)
        out, err = proc.communicate(timeout=120)
        node.destroy_node()
    finally:
        rclpy.shutdown()
    assert proc.returncode == 0, err
    assert "300 messages republished" in out
    assert got == [float(i) for i in range(300)]
    played = float(out.split(" in ")[-1].split(" s")[0])
    # never ahead of the bag's time at the rate: 0.299 s of bag (1 ms apart) at half speed takes at least
    # 0.598 s (printed to 1 ms); how much longer it takes is the machine's
    assert played >= 0.299 / 0.5 - 0.0005, played


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_recorder_stopped_by_a_signal_keeps_every_acknowledged_message(tmp_path, ros_env, sig):
    """The recorder alone, recording a servo stream, gets SIGINT / SIGTERM mid-recording: it takes what its
    reader still holds, finalises the bag (metadata.yaml, status aborted, the signal as reason), and every
    message it had acknowledged before the signal is in the bag, readable by rosbags, in order, with no gap;
    so are the params it was started with."""
    import rclpy
    from rclpy.duration import Duration
    from std_msgs.msg import String

    from pdtm_ros.interfaces import T_DAQ, T_READY

    from pdtm_ros.ros.publishing import JointState, joint_state

    from pdtm_ros.ros.qos import LATCHED_QOS, servo_qos

    cfg = load_config(CONFIG)
    bag = tmp_path / "bag"
    cfg = cfg.replace(recorder={"topics": [T_DAQ], "output": str(bag)})
    params = tmp_path / "params.yaml"
    params.write_text(cfg.to_params_yaml())
    rec = subprocess.Popen([sys.executable, "-m", "pdtm_ros.nodes.recorder", "--ros-args", "--params-file",
                            str(params)], cwd=ROOT, env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           text=True)
    before, around = 1000, 3000
    rclpy.init(args=[])
    try:
        node = rclpy.create_node("signal_probe")
        pub = node.create_publisher(JointState, T_DAQ, servo_qos(True))
        ready = []
        node.create_subscription(String, T_READY, lambda m: ready.append(m.data), LATCHED_QOS)
        deadline = time.monotonic() + 60
        while "recorder" not in ready:
            assert time.monotonic() < deadline and rec.poll() is None, "the recorder did not get ready"
            rclpy.spin_once(node, timeout_sec=0.05)
        names = ["floor_1", "floor_2"]

        def send(i):
            pub.publish(joint_state(names, node.get_clock().now().to_msg(), (i * 1e-6, -i * 1e-6), (), (i, 2 * i)))

        for i in range(before):
            send(i)
        assert pub.wait_for_all_acked(Duration(seconds=30))  # these are acknowledged for sure
        for i in range(before, before + around // 2):
            send(i)
        # acknowledged: each is in the recorder's reader (its queue, not yet taken, or taken)
        assert pub.wait_for_all_acked(Duration(seconds=30))
        acked = before + around // 2
        rec.send_signal(sig)  # mid-stream: more are on their way
        for i in range(acked, before + around):
            send(i)
        log, _ = rec.communicate(timeout=60)
        node.destroy_node()
    finally:
        rclpy.shutdown()
        if rec.poll() is None:
            rec.kill()
    assert rec.returncode == 0, log
    meta = bag_metadata(bag)  # metadata.yaml is there
    data = custom_data(bag)
    assert data["pdtm.status"] == "aborted" and f"signal {sig.name}" in data["pdtm.reason"]
    got = [deserialize(raw, "sensor_msgs/msg/JointState").effort[0]
           for _t, _ts, raw in read_messages(bag, [T_DAQ])]
    assert got == [float(i) for i in range(len(got))]  # in order, no gap
    assert acked <= len(got) <= before + around  # every acknowledged one (and those it took after the signal)
    assert json.loads(data["pdtm.recorded_counts"])[T_DAQ] == len(got)
    assert meta["message_count"] == len(got) + 1  # and the params file
    text = [deserialize(raw, "std_msgs/msg/String").data for _t, _ts, raw in read_messages(bag, ["/pdtm/params_file"])]
    assert text == [params.read_text()]
