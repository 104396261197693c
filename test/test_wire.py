"""The servo messages' fast CDR path (ros/servo_cdr.py) against rclpy's own serializer (no DDS needed)."""
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from pdtm_ros.ros import servo_cdr as wire
from pdtm_ros.ros.servo_cdr import ClockWire, JointStateWire

NAMES = ["floor_1", "floor_2"]


def _msg(stamp_ns, names=NAMES, frame_id="", **fields) -> JointState:
    msg = JointState(name=list(names), **{k: list(map(float, v)) for k, v in fields.items()})
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    msg.header.frame_id = frame_id
    return msg


@pytest.mark.parametrize("names", [NAMES, ["a", "bb", "ccc"], ["only"]])
@pytest.mark.parametrize("fields", [("position", "effort"), ("effort",), ("position", "velocity", "effort")])
def test_encoded_bytes_are_what_rclpy_reads(names, fields):
    codec = JointStateWire(names, fields)
    rng = np.random.default_rng(1)
    values = {f: rng.normal(size=len(names)) for f in fields}
    stamp = 1_234_567_890_123
    msg = deserialize_message(codec.encode(stamp, **values), JointState)
    assert list(msg.name) == names and msg.header.frame_id == ""
    assert msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec == stamp
    for f in ("position", "velocity", "effort"):
        assert np.array_equal(getattr(msg, f), values.get(f, np.zeros(0)))


def test_rclpy_bytes_decode_on_the_fast_path(monkeypatch):
    codec = JointStateWire(NAMES, ("position", "effort"))
    data = bytes(serialize_message(_msg(977, position=[1e-3, -2e-3], effort=[3e4, -4e4])))
    monkeypatch.setattr(wire, "deserialize_message", lambda *a: pytest.fail("slow path taken"))
    s = codec.decode(data)
    assert s.stamp_ns == 977 and s.names == NAMES
    assert s.position.tolist() == [1e-3, -2e-3] and s.effort.tolist() == [3e4, -4e4] and s.velocity.size == 0
    s.position[0] = 5.0  # decoded arrays are the receiver's own, writable
    assert codec.decode(data).position[0] == 1e-3


@pytest.mark.parametrize("other", [
    _msg(5, names=["floor_2", "floor_1"], position=[1, 2], effort=[3, 4]),  # other joint order
    _msg(5, frame_id="daq", position=[1, 2], effort=[3, 4]),  # a frame id
    _msg(5, position=[1, 2], velocity=[7, 8], effort=[3, 4]),  # an extra field
    _msg(5, position=[1, 2, 9], effort=[3, 4]),  # wrong length
    _msg(5, effort=[3, 4]),  # a missing field
])
def test_any_other_layout_is_decoded_by_rclpy(other):
    s = JointStateWire(NAMES, ("position", "effort")).decode(bytes(serialize_message(other)))
    assert s.names == list(other.name)
    assert s.position.tolist() == list(other.position) and s.velocity.tolist() == list(other.velocity)
    assert s.effort.tolist() == list(other.effort) and s.stamp_ns == 5


def test_clock_bytes():
    for ns in (0, 976_562, 3 * 1_000_000_000 + 1):
        msg = deserialize_message(ClockWire().encode(ns), Clock)
        assert msg.clock.sec * 1_000_000_000 + msg.clock.nanosec == ns
