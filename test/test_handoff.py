"""The direct hand-off between the nodes of a container (nodes/handoff.py): its Fast DDS profile, and real rclpy
nodes in two processes — a sibling gets each message once, by the hand-off, another process by DDS."""
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET

from pdtm_ros.launch.multihost import profile_xml
from pdtm_ros.nodes.dds import LOCALHOST_PROFILE
from pdtm_ros.nodes.handoff import FASTDDS_NS, IGNORE_LOCAL, container_profile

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


LISTENER = textwrap.dedent("""
    import sys, time, rclpy
    from rclpy.experimental import EventsExecutor
    from std_msgs.msg import String
    rclpy.init()
    node = rclpy.create_node("listener")
    got = []
    node.create_subscription(String, "/handoff_test", lambda m: got.append(m.data), 10)
    ex = EventsExecutor(); ex.add_node(node)
    print("ready", flush=True)
    end = time.monotonic() + 30
    while time.monotonic() < end and len(got) < 5:
        ex.spin_once(timeout_sec=0.05)
    print("remote", got, flush=True)
""")

CONTAINER = textwrap.dedent("""
    import os, sys, time, tempfile
    from pathlib import Path
    from pdtm_ros.nodes.dds import PROFILE_VARS, keep_dds_local
    from pdtm_ros.nodes.handoff import LocalDelivery, use_container_profile
    keep_dds_local()
    use_container_profile(os.environ, Path(tempfile.mkdtemp()) / "container.xml", PROFILE_VARS)
    import rclpy
    from rclpy.experimental import EventsExecutor
    from std_msgs.msg import String
    rclpy.init()
    a, b = rclpy.create_node("talker"), rclpy.create_node("sibling")
    pub = a.create_publisher(String, "/handoff_test", 10)
    got = []
    b.create_subscription(String, "/handoff_test", lambda m: got.append(m.data), 10)
    ex = LocalDelivery(EventsExecutor())
    ex.link([a, b])
    ex.add_node(a); ex.add_node(b)
    end = time.monotonic() + 30
    while pub.get_subscription_count() < 1 and time.monotonic() < end:  # the other process's reader
        ex.spin_once(timeout_sec=0.05)
    print("matched", pub.get_subscription_count(), len(pub.local_readers), flush=True)
    for i in range(5):
        pub.publish(String(data=str(i)))
    end = time.monotonic() + 2
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    print("sibling", got, ex.handed, flush=True)
""")


def test_siblings_get_each_message_once_by_hand_off_and_others_by_dds(ros_env):
    listener = subprocess.Popen([sys.executable, "-c", LISTENER], env=ros_env, stdout=subprocess.PIPE, text=True)
    try:
        assert listener.stdout.readline().strip() == "ready"
        container = subprocess.run([sys.executable, "-c", CONTAINER], env=ros_env, capture_output=True, text=True,
                                   timeout=90)
        assert container.returncode == 0, container.stderr
        lines = container.stdout.splitlines()
        # DDS matched the other process's reader only (the sibling's is ignored), the hand-off has the sibling
        assert "matched 1 1" in lines, container.stdout
        assert "sibling ['0', '1', '2', '3', '4'] 5" in lines, container.stdout  # once each, in order
        out, _ = listener.communicate(timeout=60)
        assert "remote ['0', '1', '2', '3', '4']" in out, out
    finally:
        listener.kill()
