"""The direct hand-off between the nodes of a container (ros/intra_process.py): its Fast DDS profile, and real rclpy
nodes in two processes — a sibling gets each message once, by the hand-off (a subscription, or a polled reader
that takes them in batches), another process by DDS, whether a lab node's publisher (publishing.BytesPublisher) was
given ready CDR bytes or a message."""
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET

from pdtm_ros.launch.multihost import profile_xml
from pdtm_ros.platform.dds import FASTDDS_NS, LOCALHOST_PROFILE
from pdtm_ros.ros.intra_process import IGNORE_LOCAL, container_profile

NS = {"d": FASTDDS_NS}


def _ignore_props(text: str) -> list:
    root = ET.fromstring(text)
    parts = [p for p in root.findall("d:profiles/d:participant", NS) if p.get("is_default_profile") == "true"]
    assert len(parts) == 1
    return [p for p in parts[0].findall("d:rtps/d:propertiesPolicy/d:properties/d:property", NS)
            if p.findtext("d:name", namespaces=NS) == IGNORE_LOCAL]


def test_container_profile_adds_the_property_and_keeps_the_rest():
    for text in (LOCALHOST_PROFILE.read_text(), profile_xml("10.0.0.2", ["10.0.0.3"], shm=True)):
        out = container_profile(text)
        props = _ignore_props(out)
        assert len(props) == 1 and props[0].findtext("d:value", namespaces=NS) == "true"
        before, after = ET.fromstring(text), ET.fromstring(out)
        for path in ("d:profiles/d:transport_descriptors/d:transport_descriptor", "d:profiles/d:data_writer",
                     "d:profiles/d:participant/d:rtps/d:userTransports/d:transport_id"):
            assert len(before.findall(path, NS)) == len(after.findall(path, NS)) > 0, path
    assert len(_ignore_props(container_profile(None))) == 1  # no profile of the user's: one of its own


# Hang guards of the scripts below (s), nested: the listener outlasts the talker's waits for its reader, for its
# own deliveries and for the reader's acknowledgements, one after another.
HANG_S = 120
LISTENER_HANG_S = 4 * HANG_S

# A process that takes ``{count}`` Strings on ``{topic}`` (QoS ``{qos}``) and prints them.
LISTENER_SCRIPT = textwrap.dedent("""
    import sys, time, rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String
    rclpy.init()
    node = rclpy.create_node("listener")
    got = []
    node.create_subscription(String, "{topic}", lambda m: got.append(m.data), {qos})
    ex = EventsExecutor(); ex.add_node(node)
    print("ready", flush=True)
    end = time.monotonic() + {hang}
    while time.monotonic() < end and len(got) < {count}:
        ex.spin_once(timeout_sec=0.05)
    print("remote", got, flush=True)
""")
LISTENER = LISTENER_SCRIPT.format(topic="/handoff_test", qos="10", count=5, hang=LISTENER_HANG_S)

CONTAINER = textwrap.dedent("""
    import os, sys, time
    from pdtm_ros.platform.dds import keep_dds_local
    from pdtm_ros.ros.intra_process import LocalDelivery, use_container_profile
    keep_dds_local()
    profile = use_container_profile(os.environ, os.getpid())
    import rclpy
    from rclpy.duration import Duration
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import QoSProfile
    from rclpy.node import Node
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import String
    from pdtm_ros.ros.publishing import BytesPublisher, PolledReader, Publishing

    class Talker(Publishing, Node):  # (a lab node's publishers)
        pass

    rclpy.init()
    a, b, c = Talker("talker"), rclpy.create_node("sibling"), rclpy.create_node("poller")
    profile.unlink()  # (read by the participant)
    pub = a.create_publisher(String, "/handoff_test", 10)
    assert isinstance(pub, BytesPublisher)
    got = []
    b.create_subscription(String, "/handoff_test", lambda m: got.append(m.data), 10)
    polled = PolledReader(c, String, "/handoff_test", QoSProfile(depth=10))  # (the real-clock PDTC's DAQ reader)
    ex = LocalDelivery(EventsExecutor())
    ex.link([a, b, c])
    ex.add_node(a); ex.add_node(b); ex.add_node(c)
    end = time.monotonic() + {hang}
    while pub.get_subscription_count() < 1 and time.monotonic() < end:  # the other process's reader
        ex.spin_once(timeout_sec=0.05)
    print("matched", pub.get_subscription_count(), len(pub.local_readers), flush=True)
    for i in range(5):  # ready CDR bytes (a servo message) and message objects, alternately
        pub.publish(serialize_message(String(data=str(i))) if i % 2 else String(data=str(i)))
    end = time.monotonic() + {hang}  # until both siblings have had the 5 (one hand-off each), or a hang
    while (len(got) < 5 or ex.handed < 10) and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    print("acked", pub.wait_for_all_acked(Duration(seconds={hang})), flush=True)  # the other process's reader
    print("sibling", got, ex.handed, flush=True)
    print("polled", [deserialize_message(d, String).data for d, _info in polled.take_all()], polled.take_all(),
          flush=True)
""").format(hang=HANG_S)


def _talk(env: dict, listener_script: str, talker_script: str) -> tuple[str, str]:
    """Start the listener process, run the talker process once the listener is ready: (talker's output,
    listener's output)."""
    listener = subprocess.Popen([sys.executable, "-c", listener_script], env=env, stdout=subprocess.PIPE, text=True)
    try:
        assert listener.stdout.readline().strip() == "ready"
        talker = subprocess.run([sys.executable, "-c", talker_script], env=env, capture_output=True, text=True,
                                timeout=LISTENER_HANG_S + 60)
        assert talker.returncode == 0, talker.stderr
        out, _ = listener.communicate(timeout=LISTENER_HANG_S + 60)
        return talker.stdout, out
    finally:
        listener.kill()


def test_siblings_get_each_message_once_by_hand_off_and_others_by_dds(ros_env):
    container, out = _talk(ros_env, LISTENER, CONTAINER)
    lines = container.splitlines()
    # DDS matched the other process's reader only (the siblings' are ignored), the hand-off has the siblings:
    # a subscription, and a polled reader (taken in a batch, as the real-clock PDTC takes the DAQ)
    assert "matched 1 2" in lines, container
    assert "acked True" in lines, container  # the other process's reader acknowledged all 5 before the talker left
    assert "sibling ['0', '1', '2', '3', '4'] 10" in lines, container  # once each, in order
    assert "polled ['0', '1', '2', '3', '4'] []" in lines, container
    assert "remote ['0', '1', '2', '3', '4']" in out, out


# A reliable writer in one process, its reader in another: the writer sends ``count`` samples paced 0.5 ms apart
# (a servo rate). bench/bench_nack.py runs the same pair and counts the writer's event-thread wake-ups.
PACED_WRITER = textwrap.dedent("""
    import time, rclpy
    from rclpy.duration import Duration
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String

    rclpy.init()
    node = rclpy.create_node("paced_writer")
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(String, "/nack_test", qos)
    ex = EventsExecutor(); ex.add_node(node)
    end = time.monotonic() + {hang}
    while pub.get_subscription_count() < 1 and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    for i in range({count}):
        pub.publish(String(data=str(i)))
        time.sleep(0.0005)  # (the pace of the samples, not a wait for anything)
    # the reader has every sample before the writer leaves (a hang guard only)
    print("sent", {count}, "acked", pub.wait_for_all_acked(Duration(seconds={hang})), flush=True)
""")
PACED_READER = LISTENER_SCRIPT.format(
    topic="/nack_test", count=300, hang=LISTENER_HANG_S,
    qos="QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)")

NACK_SUPPRESSION_NS = 10_000_000  # the rig's writers: 10 ms (Fast DDS's default: 0)


def _default_writer_nack_suppression_ns(text: str) -> int:
    writers = [w for w in ET.fromstring(text).findall("d:profiles/d:data_writer", NS)
               if w.get("is_default_profile") == "true"]
    assert len(writers) == 1, text
    el = writers[0].find("d:times/d:nackSupressionDuration", NS)
    assert el is not None, "no nackSupressionDuration in the default data writer profile"
    return int(el.findtext("d:sec", namespaces=NS)) * 1_000_000_000 + int(el.findtext("d:nanosec", namespaces=NS))


def test_every_rig_profile_suppresses_nacks_and_fast_dds_reads_it(ros_env):
    """Fast DDS restarts a reliable reader's NACK-suppression timer on every sample sent to it; with its default
    duration (0) that wakes the participant's event thread at least once per sample per reader.  Every profile a
    rig's process runs on (a node's, a container's, a multi-host rig's, the operator commands') sets 10 ms on its
    writers; Fast DDS reads the rig's profile without an error and a reliable writer on it delivers every paced
    sample in order.  How many wake-ups that saves is the machine's (bench/bench_nack.py, against the default in
    the same run)."""
    from pdtm_ros.platform.dds import PROFILE_VARS, udp_only_profile

    rig = LOCALHOST_PROFILE.read_text()
    profiles = {"rig": rig, "container": container_profile(rig), "operator": udp_only_profile(rig),
                "multi-host": profile_xml("10.0.0.2", ["10.0.0.3"], shm=True),
                "multi-host container": container_profile(profile_xml("10.0.0.2", ["10.0.0.3"]))}
    for name, text in profiles.items():
        assert _default_writer_nack_suppression_ns(text) == NACK_SUPPRESSION_NS, name
    env = {**ros_env, **{v: str(LOCALHOST_PROFILE) for v in PROFILE_VARS}}
    listener = subprocess.Popen([sys.executable, "-c", PACED_READER], env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
    try:
        assert listener.stdout.readline().strip() == "ready"
        writer = subprocess.run([sys.executable, "-c", PACED_WRITER.format(count=300, hang=HANG_S)], env=env,
                                capture_output=True, text=True, timeout=LISTENER_HANG_S + 60)
        out, err = listener.communicate(timeout=LISTENER_HANG_S + 60)
    finally:
        listener.kill()
    assert writer.returncode == 0 and "sent 300 acked True" in writer.stdout, writer.stdout + writer.stderr
    for text in (writer.stderr, err):
        assert "XMLPARSER" not in text and "Error" not in text, text
    assert f"remote {[str(i) for i in range(300)]}" in out, out[-300:]


def test_the_operators_profile_is_the_rigs_without_shared_memory():
    """platform/dds.udp_only_profile (pdtm status | estop | ...): the SHM transport goes, UDP loopback and the rest
    stay; a profile with no SHM transport comes back unchanged."""
    from pdtm_ros.platform.dds import udp_only_profile

    out = ET.fromstring(udp_only_profile(LOCALHOST_PROFILE.read_text()))
    kinds = [d.findtext("d:type", namespaces=NS) for d in
             out.findall("d:profiles/d:transport_descriptors/d:transport_descriptor", NS)]
    used = [t.text for t in out.findall("d:profiles/d:participant/d:rtps/d:userTransports/d:transport_id", NS)]
    assert kinds == ["UDPv4"] and used == ["pdtm_udp_loopback"]
    assert out.findtext("d:profiles/d:participant/d:rtps/d:useBuiltinTransports", namespaces=NS) == "false"
    before = ET.fromstring(LOCALHOST_PROFILE.read_text())
    for path in ("d:profiles/d:data_writer", "d:profiles/d:participant/d:rtps/d:builtin"):
        assert ET.tostring(out.find(path, NS)) == ET.tostring(before.find(path, NS)), path
    udp_only = profile_xml("10.0.0.2", ["10.0.0.3"])  # (no SHM transport)
    assert udp_only_profile(udp_only) == udp_only
