"""pdtm_ros.ros.rcl_direct: rcl from numba nopython code, on the entities rclpy made (issue 30).

The compiled side runs in this process (a numba nogil thread beside rclpy's EventsExecutor); the other end
is plain rclpy in a process of its own (this file run as a script: ``peer``).  Each test sets its own
ROS_DOMAIN_ID (150-200, one no participant of this machine holds)."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
CMD, ECHO = "/rcl_direct_test/cmd", "/rcl_direct_test/echo"
LOOP_NODE = "rcl_direct_loop"
NAMES = ["joint_a", "joint_b"]
DELTA = 1000.0  # what the compiled loop adds to position[0] of each message it echoes
N = 200


def sent(i: int) -> dict:
    """Message i of the peer (stamp ns, position, velocity, effort)."""
    return {"stamp_ns": 1_000_000 * i + 7, "position": [0.25 * i, -0.5 * i],
            "velocity": [1.0 + i, 2.0 - i], "effort": [1e3 * i, -3.0]}


def qos():
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)


def pick_domain() -> int:
    from pdtm_ros.launch.domain import domain_in_use

    for d in (*range(150 + os.getpid() % 51, 201), *range(150, 201)):
        if not domain_in_use(d):
            return d
    pytest.fail("every ROS_DOMAIN_ID from 150 to 200 is in use")


@pytest.fixture
def domain(monkeypatch):
    from pdtm_ros.platform.dds import localhost_profile_env

    d = pick_domain()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(d))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    for k, v in localhost_profile_env(dict(os.environ)).items():
        monkeypatch.setenv(k, v)
    return d


@pytest.fixture
def ros(domain):
    """An rclpy context of this test's own (rcl reads ROS_DOMAIN_ID when it is initialised)."""
    import rclpy

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    ctx.try_shutdown()


# ------------------------------------------------------------------------------------ the compiled loop
class Loop:
    """The compiled side: ``LOOP_NODE`` with a loop subscription on CMD (and, ``control``, an ordinary raw
    subscription of the executor's on CMD too) and a publisher on ECHO, spun by an EventsExecutor in this
    thread while the compiled echo runs in a thread of its own."""

    def __init__(self, ctx, control: bool = False, detached: bool = True):
        import rclpy
        from rclpy.experimental import EventsExecutor
        from sensor_msgs.msg import JointState

        from pdtm_ros.ros import rcl_direct as rd
        from pdtm_ros.ros.compiled.echo import echo_loop
        from pdtm_ros.ros.servo_cdr import FIELDS, JointStateWire

        self.rd, self.ctx = rd, ctx
        self.node = rclpy.create_node(LOOP_NODE, context=ctx)
        self.executor = EventsExecutor(context=ctx)
        self.executor.add_node(self.node)  # (first: the executor watches the node while its entities are made)
        self.executor.spin_once(timeout_sec=0.01)
        self.executor_took, self.control_got = [], []
        if detached:
            self.sub = rd.create_loop_subscription(self.node, JointState, CMD, qos(),
                                                   callback=self.executor_took.append)
        else:  # (the question this module answers: an ordinary subscription, served by the executor too)
            self.sub = self.node.create_subscription(JointState, CMD, self.executor_took.append, qos(), raw=True)
        if control:
            self.node.create_subscription(JointState, CMD, self.control_got.append, qos(), raw=True)
        self.pub = self.node.create_publisher(JointState, ECHO, qos())
        self.ws = rd.WaitSet([self.sub], context=ctx)
        self.msg, self.info = rd.SerializedMessage(4096), rd.MessageInfo()
        self.offset = JointStateWire(NAMES, FIELDS)._at["position"]  # byte of position[0] in the layout
        self.stop = np.zeros(1, dtype=np.int64)
        self.sequence = np.zeros(N, dtype=np.uint64)
        self.result: list = []
        self.echo = echo_loop()  # (pdtm_ros/ros/compiled/echo.py)

    def start(self, n: int = N) -> None:
        args = (self.ws.address, self.ws.subscriptions, self.pub.handle.pointer, self.msg.address,
                self.info.address, n, self.offset, DELTA, False, self.stop, self.sequence)
        self.thread = threading.Thread(target=lambda: self.result.append(self.echo(*args)), daemon=True)
        self.thread.start()

    def spin_until(self, done, timeout: float) -> None:
        t0 = time.monotonic()
        while not done() and time.monotonic() - t0 < timeout:
            self.executor.spin_once(timeout_sec=0.02)

    def close(self) -> None:
        self.stop[0] = 1
        self.thread.join(timeout=5)
        self.ws.close()
        self.msg.close()
        if self.sub in self.node.subscriptions:
            self.node.destroy_subscription(self.sub)
        else:
            self.rd.destroy_loop_subscription(self.node, self.sub)
        self.executor.shutdown()
        self.node.destroy_node()


def start_peer(n: int, readers: int, echoes: bool = True) -> subprocess.Popen:
    """The peer (below): ``n`` messages on CMD to ``readers`` readers, and ``echoes`` of them expected on ECHO."""
    return subprocess.Popen([sys.executable, __file__, "peer", str(n), str(readers), str(int(echoes))], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ))


def peer_result(proc: subprocess.Popen, timeout: float = 60) -> dict:
    out, err = proc.communicate(timeout=timeout)
    line = next((ln for ln in out.splitlines() if ln.startswith("RESULT ")), None)
    assert line is not None, f"peer failed ({proc.returncode}):\n{out}\n{err}"
    return json.loads(line[len("RESULT "):])


def run_echo(ctx, control: bool = False, detached: bool = True, n: int = N):
    """The peer sends n messages on CMD and collects the echoes on ECHO; this process echoes them compiled."""
    loop = Loop(ctx, control=control, detached=detached)
    try:
        loop.start(n)
        peer = start_peer(n, readers=2 if control else 1)
        loop.spin_until(lambda: peer.poll() is not None, timeout=60)
        result = peer_result(peer)
        loop.spin_until(lambda: len(loop.control_got) >= n or not control, timeout=5)
        loop.stop[0] = 1
        loop.thread.join(timeout=5)
        return loop, result
    finally:
        loop.close()


# ------------------------------------------------------------------------------------------ the tests
def test_check_passes_on_the_installed_wheels(ros):
    import rclpy

    from pdtm_ros.ros import rcl_direct as rd

    rd.check()
    node = rclpy.create_node("rcl_direct_check", context=ros)
    try:
        rd.check(context=ros, node=node)  # + the wait set's layout and codes, and a loopback take
        assert not list(node.subscriptions) and not [p for p in node.publishers if "_rcl_direct_check" in p.topic]
    finally:
        node.destroy_node()


def test_a_mismatched_version_is_refused(monkeypatch):
    from pdtm_ros.ros import rcl_direct as rd

    installed = metadata.version("ros-rcl")
    other = installed + ".1"
    with pytest.raises(rd.RclMismatch) as err:
        rd.check(expected_versions={**rd.PINNED_VERSIONS, "ros-rcl": other})
    assert f"ros-rcl {installed} is installed, the compiled servo loop was built against {other}" in str(err.value)
    assert "\n" not in str(err.value)

    monkeypatch.setitem(rd.PINNED_VERSIONS, "ros-rclpy", "7.0.0")  # (the module's pins, as a release would move them)
    with pytest.raises(rd.RclMismatch, match=rf"ros-rclpy {metadata.version('ros-rclpy')} is installed, .* 7\.0\.0"):
        rd.check()
    monkeypatch.undo()
    xml = rd.PINNED_PACKAGE_XML["rcl"]  # (what is installed: test_check_passes_on_the_installed_wheels)
    with pytest.raises(rd.RclMismatch, match=rf"^rcl {re.escape(xml)} is installed .* built against 0\.0\.1$"):
        rd.check(expected_package_xml={**rd.PINNED_PACKAGE_XML, "rcl": "0.0.1"})


def test_compiled_code_writes_a_serialized_message():
    """A message built in nopython code: the buffer grown past its capacity (it moves), bytes written through
    the struct's current pointer, the length set; then read back from Python."""
    import numba

    from pdtm_ros.ros import rcl_direct as rd

    @numba.njit(nogil=True)
    def build(msg, n):
        if rd.reserve(msg, n) != 0:
            return -1
        buf = rd.message_buffer(msg)
        for i in range(n):
            buf[i] = (3 * i + 1) & 0xFF
        if rd.set_message_length(msg, buf.size + 1):  # (past the capacity: refused)
            return -2
        rd.set_message_length(msg, n)
        return rd.message_bytes(msg).size

    msg = rd.SerializedMessage(capacity=16)
    try:
        n = 10_000
        assert build(msg.address, n) == n
        assert int(msg.fields[rd.MSG_CAPACITY]) >= n
        assert msg.tobytes() == bytes((3 * i + 1) & 0xFF for i in range(n))
    finally:
        msg.close()


def test_a_compiled_loop_echoes_what_rclpy_sends(ros):
    loop, peer = run_echo(ros)
    assert loop.result == [N]
    assert len(peer["echoes"]) == N
    for i, echo in enumerate(peer["echoes"]):  # in order, each the message sent with position[0] + DELTA
        want = sent(i)
        want["position"][0] += DELTA
        assert echo == {**want, "name": NAMES}, i
    assert loop.sequence.tolist() == list(range(1, N + 1))  # (the message info's publication sequence numbers)
    # the graph, seen from the peer's process: the loop's subscription and publisher are the node's, with the
    # QoS rclpy gave them (history is not in the discovery data: it reads UNKNOWN remotely)
    g = peer["graph"]
    assert [LOOP_NODE, "sensor_msgs/msg/JointState", "RELIABLE", "VOLATILE"] in g["cmd_subscribers"]
    assert [CMD, ["sensor_msgs/msg/JointState"]] in g["subscriber_topics_of_loop_node"]
    assert [ECHO, ["sensor_msgs/msg/JointState"]] in g["publisher_topics_of_loop_node"]


def test_the_executor_never_takes_from_the_loop_subscription(ros):
    loop, peer = run_echo(ros, control=True)
    assert loop.result == [N]  # the compiled loop took every message ...
    assert loop.executor_took == []  # ... and the executor none of its subscription's
    assert len(loop.control_got) == N  # while it served the node's ordinary subscription of the same topic
    assert len(peer["echoes"]) == N
    g = peer["graph"]
    assert g["cmd_subscribers"].count([LOOP_NODE, "sensor_msgs/msg/JointState", "RELIABLE", "VOLATILE"]) == 2


def test_the_recorders_compiled_take_gives_each_reader_what_rclpy_takes_in_order(ros):
    """The recorder's compiled take (ros/compiled/recorder_take.py) on two PolledReaders of CMD, with a ring
    of 7 slots (so that it stops full and goes on where it stopped), beside a third reader that rclpy's
    take_all empties: each reader's messages, oldest first, are the peer's n messages byte for byte (its
    wire's encoding), each with its header stamp and a reception time taken between the peer's start and
    the end of the take (the system clock's, as rclpy's info dict reports it)."""
    import rclpy
    from rclpy.experimental import EventsExecutor
    from sensor_msgs.msg import JointState

    from pdtm_ros.ros.compiled import recorder_take as ring
    from pdtm_ros.ros.publishing import PolledReader
    from pdtm_ros.ros.servo_cdr import FIELDS, JointStateWire

    wire = JointStateWire(NAMES, FIELDS)
    want = [bytes(wire.encode(m["stamp_ns"], m["position"], m["velocity"], m["effort"])) for m in map(sent, range(N))]
    node = rclpy.create_node(LOOP_NODE, context=ros)
    node.create_publisher(JointState, ECHO, qos())  # (what the peer waits for besides the readers)
    executor = EventsExecutor(context=ros)
    executor.add_node(node)
    readers = [PolledReader(node, JointState, CMD, qos()) for _ in range(3)]
    take = ring.RingTake(readers[:2], ros)
    take.slots = take.slots[:7]
    got = {0: [], 1: []}
    control = []
    try:
        t0 = time.time_ns()
        proc = start_peer(N, readers=3, echoes=False)
        deadline = time.monotonic() + 120  # (a hang guard)
        while (len(control) < N or min(len(g) for g in got.values()) < N) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
            control += [data for data, _info in readers[2].take_all()]
            full = True
            while full:
                slots, data, full = take.take()
                for row, raw in zip(slots.tolist(), data):
                    got[row[ring.READER]].append((raw, row[ring.STAMP], row[ring.RECEIVED]))
        t1 = time.time_ns()
        peer_result(proc)
    finally:
        take.close()
        for reader in readers:
            reader.destroy()
        executor.shutdown()
        node.destroy_node()
    assert control == want
    for r, messages in got.items():
        assert [raw for raw, _s, _t in messages] == want, r
        assert [stamp for _r, stamp, _t in messages] == [sent(i)["stamp_ns"] for i in range(N)], r
        received = [t for _r, _s, t in messages]
        assert t0 <= received[0] and received == sorted(received) and received[-1] <= t1, (r, t0, received, t1)
    assert take.taken == 2 * N


# ------------------------------------------------------------------------------------------- the peer
def peer(n: int, readers: int, echoes_expected: bool = True) -> None:
    """Plain rclpy: wait for the loop node's readers and writer, send n messages on CMD, take the n echoes on
    ECHO (raw, rclpy's deserializer; none if not ``echoes_expected``), print them with what the graph shows of
    the loop node."""
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    from pdtm_ros.ros.servo_cdr import FIELDS, JointStateWire

    rclpy.init()
    node = rclpy.create_node("rcl_direct_peer")
    echoes = []
    node.create_subscription(JointState, ECHO, echoes.append, qos(), raw=True)
    pub = node.create_publisher(JointState, CMD, qos())
    executor = EventsExecutor()
    executor.add_node(node)
    t0 = time.monotonic()
    while (pub.get_subscription_count() < readers or node.count_publishers(ECHO) < 1
           or LOOP_NODE not in node.get_node_names()) and time.monotonic() - t0 < 30:
        executor.spin_once(timeout_sec=0.01)
    graph = {
        "cmd_subscribers": [[i.node_name, i.topic_type, i.qos_profile.reliability.name, i.qos_profile.durability.name]
                            for i in node.get_subscriptions_info_by_topic(CMD)],
        "subscriber_topics_of_loop_node": [[t, list(ty)] for t, ty in
                                           node.get_subscriber_names_and_types_by_node(LOOP_NODE, "/")],
        "publisher_topics_of_loop_node": [[t, list(ty)] for t, ty in
                                          node.get_publisher_names_and_types_by_node(LOOP_NODE, "/")],
    }
    wire = JointStateWire(NAMES, FIELDS)
    for i in range(n):
        m = sent(i)
        pub.publish(wire.encode(m["stamp_ns"], m["position"], m["velocity"], m["effort"]))
    t0 = time.monotonic()
    while len(echoes) < n * echoes_expected and time.monotonic() - t0 < 30:
        executor.spin_once(timeout_sec=0.05)
    out = []
    for raw in echoes:
        msg = deserialize_message(raw, JointState)
        out.append({"stamp_ns": msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec,
                    "position": list(msg.position), "velocity": list(msg.velocity), "effort": list(msg.effort),
                    "name": list(msg.name)})
    print("RESULT " + json.dumps({"echoes": out, "graph": graph}), flush=True)
    executor.shutdown()
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    if sys.argv[1] == "peer":
        peer(int(sys.argv[2]), int(sys.argv[3]), bool(int(sys.argv[4])))
