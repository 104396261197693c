"""The hardware bridge: the rig through a framed TCP / UDP link to a lab device process (docs/hardware.md).

Sim-clock runs through the link must equal the reference run (and so the all-ROS rig, test_rig.py) to 1e-9;
a device that dies stops the rig and is named; malformed frames are rejected with a clear message on both
ends; the bridge keeps the lab's side of the contract table.
"""
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import (CONFIG, ROOT, SHORT, STALL_S, assert_integrates_measured_forces, assert_same_servo_messages,
                      batch_run, batch_scenario, pdtm, project_processes, stall_tolerant)
from pdtm_ros.hil import link as L
from pdtm_ros.interfaces import T_CURRENT, T_DAQ, T_PSD_STATE
from pdtm_ros.io.bag import custom_data
from pdtm_ros.ros.lab_node import SERVO_LOOP
from pdtm_ros.records.history import history_from_bag
from test_contract import _graph, _params, _stop_nodes, check_node_against_table, doc_table

pytestmark = pytest.mark.filterwarnings("ignore:module 'sre_:DeprecationWarning")

KEYS = ("d", "v", "a", "d_cmd", "x_meas", "f_meas", "x_true", "r_true", "t", "ag")


def _config(tmp_path, **bridge) -> str:
    """The shipped test through the link (``bridge``: hardware_bridge parameters).  Its heartbeat watchdog is
    widened to outlast a stall (conftest.STALL_S): in sim clock the bridge waits for the device's answer to
    each current inside its executor (UDP resends included), so on a loaded machine its heartbeat came 2.04 s
    late; these tests are about the link's exactness, the watchdog's own tests are test_safety's."""
    doc = yaml.safe_load(CONFIG.read_text())
    doc["/**"]["ros__parameters"]["heartbeat_timeout"] = 2.5 * STALL_S
    doc["hardware_bridge"] = {"ros__parameters": bridge}
    path = tmp_path / "bridge.yaml"
    path.write_text(yaml.safe_dump(doc))
    return str(path)


def _bridge_rig_args(out, link, cfg=CONFIG, clock="sim", duration=SHORT, servo="python"):
    return ("rig", cfg, "--duration", duration, "--clock", clock, "--plant", "bridge", "--link", link, "--out", out,
            "--quiet", "--timeout", 200, "--servo", servo)


def _bridge_rig(tmp_path, env, link, cfg=CONFIG, clock="sim", duration=SHORT):
    out = tmp_path / f"rig-{link}-{clock}"
    return pdtm(*_bridge_rig_args(out, link, cfg, clock, duration), env=env, timeout=240), out


# the module's sim-clock rigs, run with the session's other batch runs (conftest.batch_run)
batch_run("bridge-tcp")(lambda d: _bridge_rig_args(d / "out", "tcp", _config(d, link="tcp")))
# the AC's compiled loop against the bridge (the AC alone in its process; the bridge and the device as always)
batch_run("bridge-tcp-compiled")(lambda d: _bridge_rig_args(d / "out", "tcp", _config(d, link="tcp"),
                                                            servo="compiled"))
# UDP with every 40th datagram of each end dropped: the resends must keep the lockstep exact
batch_run("bridge-udp", cost=1.4)(lambda d: _bridge_rig_args(d / "out", "udp",
                                                            _config(d, link="udp", drop_every=40)))


def _faulty_config(d: Path) -> Path:
    """The shipped test with sensor and actuator faults."""
    plan = d / "faults.yaml"
    plan.write_text(yaml.safe_dump({"seed": 3, "faults": [
        {"kind": "sensor", "channel": "displacement", "floor": 1, "mode": "bias", "value": 2e-5},
        {"kind": "sensor", "channel": "force", "floor": 2, "mode": "noise", "value": 500.0, "start": 0.02},
        {"kind": "actuator", "floor": 1, "mode": "saturation", "value": 1e-4, "start": 0.05}]}))
    doc = yaml.safe_load(CONFIG.read_text())
    doc["/**"]["ros__parameters"]["fault_plan"] = str(plan)
    cfg = d / "faulty.yaml"
    cfg.write_text(yaml.safe_dump(doc))
    return cfg


for _plant in ("ros", "bridge"):
    batch_run(f"faults-{_plant}")(lambda d, plant=_plant: ("rig", _faulty_config(d), "--duration", "0.1", "--plant",
                                                           plant, "--out", d / "out", "--quiet", "--timeout", 200))


@pytest.mark.batch_runs("bridge-tcp", "bridge-udp", "bridge-tcp-compiled")
@pytest.mark.parametrize("job", ["bridge-tcp", "bridge-udp", "bridge-tcp-compiled"])
def test_sim_rig_through_the_link_equals_the_reference(batch_runs, reference, job):
    link = job.split("-")[1]
    proc, out = batch_runs[job]
    assert proc.returncode == 0, proc.stdout + proc.stderr
    ref, ref_result, _ = reference(SHORT, "realistic")
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "completed" and result["bag_status"] == "completed"
    assert json.loads(result["dropped_messages"]) == {}
    hist = history_from_bag(out / "bag", 2, 1024.0)
    assert len(hist.d) == ref_result["steps"] + 1
    for key in KEYS:
        scale = max(np.abs(ref[key]).max(), 1e-300)
        assert np.abs(getattr(hist, key) - ref[key]).max() <= 1e-9 * scale, key
    ticks = ref_result["steps"] * (ref_result["ramp_ticks"] + ref_result["hold_ticks"])
    bridge = result["bridge"]
    assert bridge["link"] == link and bridge["round_trips"] == ticks + 1  # CURRENT -1 .. ticks-1
    # the link's latency figures are reported (their values are the machine's: bench/bench_bridge.py)
    assert all(isinstance(bridge.get(k), float) for k in ("round_trip_p50_s", "round_trip_p99_s")), bridge
    rep = result["node_reports"]["hardware_bridge"]
    assert int(rep["device servo ticks"]) == ticks + 1
    if link == "udp":
        assert int(rep["datagrams dropped"]) > 0 and int(rep["device datagrams dropped"]) > 0
        assert bridge["resends"] >= int(rep["datagrams dropped"]) + int(rep["device datagrams dropped"])
    assert "building" not in result["node_reports"] and "hydraulic_actuators" not in result["node_reports"]
    assert "round trip per tick" in proc.stdout, proc.stdout
    assert project_processes(str(out)) == []
    assert rep.get(SERVO_LOOP) is None  # (the bridge ticks at the device's pace on its Python path)
    assert result["node_reports"]["actuator_controller"].get(SERVO_LOOP) == (
        "compiled AC loop" if job.endswith("-compiled") else None)


@pytest.mark.batch_runs("bridge-tcp", "bridge-tcp-compiled")
def test_the_compiled_ac_through_the_link_records_the_python_paths_bytes(batch_runs):
    """Through the TCP link too, the AC's compiled loop gives the Python path's servo messages and PsD states
    (conftest.assert_same_servo_messages)."""
    topics = assert_same_servo_messages(*(batch_runs[job][1] / "bag" for job in ("bridge-tcp", "bridge-tcp-compiled")))
    assert {T_DAQ, T_CURRENT, T_PSD_STATE} <= set(topics), topics


@pytest.mark.batch_runs("faults-ros", "faults-bridge")
def test_device_applies_the_fault_plan_as_the_ros_plant_does(batch_runs):
    """Sensor and actuator faults: through the bridge the same numbers as through the emulated plant's nodes."""
    runs = {}
    for plant in ("ros", "bridge"):
        proc, out = batch_runs[f"faults-{plant}"]
        assert proc.returncode == 0, proc.stdout + proc.stderr
        runs[plant] = (history_from_bag(out / "bag", 2, 1024.0), json.loads((out / "result.json").read_text()))
    (ros, ros_result), (bridge, bridge_result) = runs["ros"], runs["bridge"]
    for key in KEYS:
        np.testing.assert_array_equal(getattr(bridge, key), getattr(ros, key), err_msg=key)
    assert bridge_result["valve_saturated_ticks"] == ros_result["valve_saturated_ticks"] > 0


def test_real_clock_rig_through_tcp_completes_and_integrates_the_measured_forces(tmp_path, ros_env):
    """Real clock through the TCP link: the test completes, every device sample became a DAQ message, and the
    PDTC integrated the measured forces (conftest).  Watchdogs and the device's wait for a fresher current ride
    out this machine's stalls (conftest.stall_tolerant); the link's round trip is a bench figure
    (bench/bench_bridge.py)."""
    cfg = stall_tolerant(tmp_path)
    proc, out = _bridge_rig(tmp_path, ros_env, "tcp", cfg=cfg, clock="real", duration="0.2")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "completed" and result["steps"] == 19
    rep = result["node_reports"]["hardware_bridge"]
    assert int(rep["published /daq/measurement"]) == int(rep["device servo ticks"]) + 1
    assert_integrates_measured_forces(out, cfg)
    assert project_processes(str(out)) == []


@batch_scenario("bridge-dead-device", cost=0.9)
def _dead_device_stops_the_rig(tmp_path, ros_env):
    out = tmp_path / "dead"
    proc = subprocess.Popen([sys.executable, "-m", "pdtm_ros.cli", "rig", str(CONFIG), "--duration", "3",
                             "--plant", "bridge", "--out", str(out), "--quiet"], cwd=ROOT, env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        log = out / "logs" / "hardware_bridge.log"
        deadline = time.monotonic() + 120
        while not (log.exists() and "tick 0" in log.read_text(errors="replace")):
            assert proc.poll() is None, f"rig ended early: {proc.communicate()}"
            assert time.monotonic() < deadline, "the bridge never started its test"
            time.sleep(0.2)
        # the test is under way (the bridge's tick 0 of a 300-step motion): the device dies now
        device = [int(line.split(":", 1)[0]) for line in project_processes(str(out)) if "pdtm_ros.hil.device" in line]
        assert len(device) == 1
        os.kill(device[0], signal.SIGKILL)
        _stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0
    assert "'lab_device' died" in stderr, stderr
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "aborted" and "lab_device" in result["reason"]
    assert custom_data(out / "bag")["pdtm.status"] == "aborted"
    assert project_processes(str(out)) == []


@pytest.mark.batch_runs("bridge-dead-device")
def test_dead_device_stops_the_rig(batch_runs):
    batch_runs["bridge-dead-device"]  # the scenario above, in the session's batch


# --------------------------------------------------------------------------- malformed frames

def test_frame_round_trip_and_rejections():
    frame = L.decode(L.encode(L.MsgType.DAQ, 7, 5, [1.5, -2.0, 3.0, 4.0]))
    assert (frame.type, frame.tick, frame.ack, frame.values.tolist()) == (L.MsgType.DAQ, 7, 5, [1.5, -2.0, 3.0, 4.0])
    good = L.encode(L.MsgType.CURRENT, 3, -1, [0.1, 0.2])
    assert len(good) == 24 + 16 and good[:4] == b"PDTM"
    cases = {
        b"XXXX" + good[4:]: "bad magic b'XXXX' (expected b'PDTM')",
        good[:4] + bytes([9]) + good[5:]: "link protocol version 9",
        good[:5] + bytes([99]) + good[6:]: "unknown message type 99",
        good[:-3]: "wrong length: CURRENT frame of 37 bytes, its header announces 2 float64 values (40 bytes)",
        good + b"\0" * 8: "wrong length: CURRENT frame of 48 bytes",
        good[:10]: "short frame: 10 bytes",
    }
    for data, needle in cases.items():
        with pytest.raises(L.FrameError) as err:
            L.decode(data)
        assert needle in str(err.value), str(err.value)
    with pytest.raises(L.FrameError, match="expected 3"):
        L.expect_values(L.decode(good), 3, "one valve current per floor")


@contextlib.contextmanager
def _device(tmp_path, kind):
    """A lab_device process serving a socket bound here (as pdtm rig does): (process, port); killed at exit."""
    sock = L.listener(kind)
    params = tmp_path / "device.yaml"
    params.write_text(open(_config(tmp_path, link=kind)).read())
    log = open(tmp_path / f"device-{kind}.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "pdtm_ros.hil.device", "--params-file", str(params), "--listen-fd",
                             str(sock.fileno())], pass_fds=(sock.fileno(),), cwd=ROOT, stdout=log,
                            stderr=subprocess.STDOUT)
    log.close()
    port = sock.getsockname()[1]
    sock.close()
    try:
        yield proc, port
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_device_rejects_a_malformed_frame_over_tcp(tmp_path):
    with _device(tmp_path, "tcp") as (proc, port), socket.create_connection(("127.0.0.1", port), timeout=30) as s:
        s.sendall(b"XXXX" + L.encode(L.MsgType.HELLO, values=(1024.0, 0, 0))[4:])
        code = proc.wait(timeout=60)
    log = (tmp_path / "device-tcp.log").read_text()
    assert code == 1, log
    assert "lab_device: error: frame from the bridge rejected: bad magic b'XXXX'" in log, log


def test_device_drops_a_malformed_datagram_and_goes_on(tmp_path):
    with _device(tmp_path, "udp") as (proc, port), socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        s.settimeout(60)
        peer = ("127.0.0.1", port)
        s.sendto(L.encode(L.MsgType.HELLO, values=(1024.0, 0, 0))[:-8], peer)  # one value short
        s.sendto(L.encode(L.MsgType.HELLO, values=(1024.0, 0, 0)), peer)
        welcome = L.decode(s.recv(65536))
        assert welcome.type == L.MsgType.WELCOME and welcome.values.tolist() == [1024.0, 0.0, 2.0, 1.0]
        s.sendto(L.encode(L.MsgType.STOP), peer)
        report = dict(zip(L.REPORT_FIELDS, L.decode(s.recv(65536)).values))
        code = proc.wait(timeout=30)
    log = (tmp_path / "device-udp.log").read_text()
    assert code == 0, log
    assert report["frames rejected"] == 1, report
    assert "rejected a datagram: wrong length: HELLO frame of 40 bytes, its header announces 3 float64 values" \
        in log, log


def test_a_udp_device_answers_a_repeated_stop_with_its_report(tmp_path):
    """Over UDP the REPORT may be lost (a CI run lost it to drop_every): the bridge sends STOP again, and
    the device, lingering after its STOP, answers that with the same REPORT, then exits once quiet."""
    with _device(tmp_path, "udp") as (proc, port), socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        s.settimeout(60)
        peer = ("127.0.0.1", port)
        s.sendto(L.encode(L.MsgType.HELLO, values=(1024.0, 0, 0)), peer)
        assert L.decode(s.recv(65536)).type == L.MsgType.WELCOME
        s.sendto(L.encode(L.MsgType.STOP), peer)
        first = s.recv(65536)  # taken as lost
        s.sendto(L.encode(L.MsgType.STOP), peer)
        again = s.recv(65536)
        code = proc.wait(timeout=30)
    assert code == 0 and again == first and L.decode(again).type == L.MsgType.REPORT


@pytest.mark.parametrize("answer, needle", [
    (b"XXXX" + L.encode(L.MsgType.WELCOME, values=(1024.0, 0, 2, 1))[4:], "bad magic b'XXXX'"),
    (L.encode(L.MsgType.WELCOME, values=(1024.0, 0, 2)), "WELCOME frame (tick 0) with 3 values, expected 4"),
])
def test_bridge_rejects_a_malformed_frame_from_the_device(tmp_path, ros_env, answer, needle):
    """A broken device (this test) answers the bridge's HELLO with a bad frame: the bridge exits, saying why."""
    server = L.listener("tcp")
    params = tmp_path / "bridge-params.yaml"
    from pdtm_ros.params.config import load_config

    cfg = load_config(_config(tmp_path, link="tcp", port=server.getsockname()[1])).with_overrides(record=False)
    params.write_text(cfg.to_params_yaml())
    proc = subprocess.Popen([sys.executable, "-m", "pdtm_ros.nodes.hardware_bridge", "--ros-args", "--params-file",
                             str(params)], cwd=ROOT, env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        server.settimeout(60)
        conn, _ = server.accept()
        with conn:
            hello = conn.recv(65536)
            assert L.decode(hello).type == L.MsgType.HELLO
            conn.sendall(answer)
            output, _ = proc.communicate(timeout=60)
    finally:
        server.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 3, output
    assert needle in output and "link to the device at tcp://127.0.0.1" in output, output


def test_link_types_table_is_the_code():
    rows = doc_table("link:types")
    assert [(int(r["code"]), r["type"]) for r in rows] == [(t.value, t.name) for t in L.MsgType]
    report = next(r for r in rows if r["type"] == "REPORT")["values"]
    assert [f.strip() for f in report.split(",")] == list(L.REPORT_FIELDS)
    assert L.HEADER.size == 24 and L.HEADER.format == "<4sBBHqq"


def test_bridge_keeps_the_lab_side_of_the_contract(tmp_path, ros_env):
    """The bridge, linked to a device and waiting for the controllers, has the lab's topics of the table."""
    from pdtm_ros.params.config import load_config

    cfg = load_config(str(_params(tmp_path, "sim")))
    with _device(tmp_path, "tcp") as (dev, port):
        cfg = cfg.replace(hardware_bridge=dict(port=port, floors=2))
        params = tmp_path / "bridge-params.yaml"
        params.write_text(cfg.to_params_yaml())
        log = open(tmp_path / "hardware_bridge.log", "wb")
        bridge = subprocess.Popen([sys.executable, "-m", "pdtm_ros.nodes.hardware_bridge", "--ros-args",
                                   "--params-file", str(params)], cwd=ROOT, env=ros_env, stdout=log,
                                  stderr=subprocess.STDOUT)
        log.close()
        try:
            graph = _graph(ros_env, {"hardware_bridge": "lab"}, "sim")
            deadline = time.monotonic() + 60  # and the link's handshake is done: it waits for the controllers
            while "2 floors" not in (tmp_path / "hardware_bridge.log").read_text() and time.monotonic() < deadline:
                assert bridge.poll() is None, (tmp_path / "hardware_bridge.log").read_text()
                time.sleep(0.2)
        finally:
            _stop_nodes({"hardware_bridge": bridge, "lab_device": dev})
    check_node_against_table("hardware_bridge", "lab", graph["hardware_bridge"], "sim", optional_ok=True)
    assert "2 floors" in (tmp_path / "hardware_bridge.log").read_text()
