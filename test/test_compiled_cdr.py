"""The compiled path's CDR kernels write and read the bytes of the rig's Python wire (servo_cdr), exactly."""
import numpy as np
import pytest

from pdtm_ros.ros.compiled import cdr
from pdtm_ros.ros.servo_cdr import ClockWire, JointStateWire

NAMES = ["floor_1", "floor_2"]
FIELDS = [("position",), ("effort",), ("position", "effort"), ("position", "velocity", "effort")]


@pytest.mark.parametrize("fields", FIELDS)
def test_encode_writes_the_python_wire_bytes(fields):
    wire = JointStateWire(NAMES, fields)
    lay = cdr.wire_layout(wire)
    rng = np.random.default_rng(7)
    scratch = np.zeros(1)
    for stamp in (0, 488_281, 1_000_000_000, 12_345_678_901_234):
        p, v, e = (rng.standard_normal(2) * 10.0 ** rng.integers(-9, 7, 2) for _ in range(3))
        buf = np.zeros(lay.size + 16, dtype=np.uint8)
        cdr.encode(buf, lay.template, stamp, lay.offsets, p, v, e, scratch)
        want = wire.encode(stamp, **{f: a for f, a in zip(("position", "velocity", "effort"), (p, v, e)) if f in fields})
        assert bytes(buf[:lay.size]) == want


@pytest.mark.parametrize("fields", FIELDS)
def test_decode_reads_what_the_python_wire_reads(fields):
    wire = JointStateWire(NAMES, fields)
    lay = cdr.wire_layout(wire)
    scratch = np.zeros(1)
    values = {f: np.array([1.5e-3, -2.25e5]) * (i + 1) for i, f in enumerate(fields)}
    data = np.frombuffer(wire.encode(3_000_000_007, **values), dtype=np.uint8)
    assert cdr.matches(data, data.shape[0], lay.template, lay.mask)
    assert cdr.get_stamp(data) == 3_000_000_007
    for i, f in enumerate(cdr.FIELDS):
        if f in fields:
            out = np.zeros(2)
            cdr.decode_field(data, lay.offsets, i, out, scratch)
            assert out.tobytes() == values[f].tobytes()


def test_another_layout_is_not_taken_for_this_one():
    lay = cdr.wire_layout(JointStateWire(NAMES, ("effort",)))
    other = np.frombuffer(JointStateWire(["joint_a", "joint_b"], ("effort",)).encode(1, effort=[1.0, 2.0]), np.uint8)
    short = np.frombuffer(JointStateWire(NAMES, ("effort",)).encode(1, effort=[1.0, 2.0]), np.uint8)[:-1]
    assert not cdr.matches(other, other.shape[0], lay.template, lay.mask)
    assert not cdr.matches(short, short.shape[0], lay.template, lay.mask)


def test_clock_bytes():
    lay = cdr.clock_layout()
    buf = np.zeros(12, dtype=np.uint8)
    cdr.encode(buf, lay.template, 7_500_000_001, lay.offsets, np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(1))
    assert bytes(buf) == ClockWire().encode(7_500_000_001)
