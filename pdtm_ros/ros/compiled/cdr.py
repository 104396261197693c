"""CDR bytes of the servo messages, written and read in compiled code (numba nopython).

The layouts are :class:`pdtm_ros.ros.servo_cdr.JointStateWire`'s and :class:`~pdtm_ros.ros.servo_cdr.ClockWire`'s:
a template of the constant bytes (encapsulation header, frame id, joint names, sequence lengths) with the
stamp at byte 4 (``builtin_interfaces/Time``: int32 s, uint32 ns, little endian) and each float64 field's
values at a fixed offset.  :func:`wire_layout` turns a wire into the arrays these kernels take; a received
message is of the layout when its length is at least the template's and its constant bytes are the
template's (the check :meth:`JointStateWire.decode` makes, here as a mask over the template).

Values are copied byte by byte through an 8-byte scratch (the float64 offsets are 4 bytes off the
buffer's 8-byte alignment: the encapsulation header); the bytes are those ``struct.pack('<d')`` writes.
"""
from __future__ import annotations

import numpy as np

from pdtm_ros.core.jit_cache import njit

FIELDS = ("position", "velocity", "effort")
NS = 1_000_000_000


class WireLayout:
    """A wire's template (uint8), constant-byte mask (uint8, 1 where a received message must equal the
    template), size (bytes) and the offsets of position / velocity / effort (int64, -1: the field is empty)."""

    def __init__(self, template: np.ndarray, mask: np.ndarray, offsets: np.ndarray):
        self.template, self.mask, self.offsets = template, mask, offsets
        self.size = template.shape[0]


def wire_layout(wire) -> WireLayout:
    """The arrays of a :class:`~pdtm_ros.ros.servo_cdr.JointStateWire` for the kernels here."""
    template = np.frombuffer(bytes(wire._template), dtype=np.uint8).copy()
    mask = np.zeros(template.shape[0], dtype=np.uint8)
    for a, b, _same in wire._skeleton:
        mask[a:b] = 1
    offsets = np.array([-1 if at is None else at for at in wire._offsets], dtype=np.int64)
    return WireLayout(template, mask, offsets)


def clock_layout() -> WireLayout:
    """``rosgraph_msgs/Clock``: the header and the stamp, no fields."""
    template = np.zeros(12, dtype=np.uint8)
    template[1] = 1  # plain CDR, little endian
    mask = np.zeros(12, dtype=np.uint8)
    mask[:4] = 1
    return WireLayout(template, mask, np.full(3, -1, dtype=np.int64))


@njit(cache=True, nogil=True)
def put_u32(buf, at, value):
    """Write ``value`` (0 <= value < 2**32) little endian at byte ``at``."""
    for b in range(4):
        buf[at + b] = (value >> (8 * b)) & 0xFF


@njit(cache=True, nogil=True)
def get_u32(buf, at):
    value = 0
    for b in range(4):
        value |= np.int64(buf[at + b]) << (8 * b)
    return value


@njit(cache=True, nogil=True)
def put_stamp(buf, stamp_ns):
    """``header.stamp`` (or Clock's time) of ``stamp_ns`` >= 0 (ns): int32 s, uint32 ns at byte 4."""
    put_u32(buf, 4, stamp_ns // NS)
    put_u32(buf, 8, stamp_ns % NS)


@njit(cache=True, nogil=True)
def get_stamp(buf):
    """The stamp (ns) at byte 4 (seconds as int32)."""
    sec = get_u32(buf, 4)
    if sec >= 2 ** 31:
        sec -= 2 ** 32
    return sec * NS + get_u32(buf, 8)


@njit(cache=True, nogil=True)
def put_f64s(buf, at, values, scratch):
    """``values`` (float64) at byte ``at``, 8 bytes each (``scratch``: float64[1])."""
    raw = scratch.view(np.uint8)
    for i in range(values.shape[0]):
        scratch[0] = values[i]
        for b in range(8):
            buf[at + 8 * i + b] = raw[b]


@njit(cache=True, nogil=True)
def get_f64s(buf, at, out, scratch):
    raw = scratch.view(np.uint8)
    for i in range(out.shape[0]):
        for b in range(8):
            raw[b] = buf[at + 8 * i + b]
        out[i] = scratch[0]


@njit(cache=True, nogil=True)
def add_f64s(buf, at, delta, scratch):
    """Add ``delta`` to the float64 at byte ``at`` (in place; ``scratch``: float64[1])."""
    raw = scratch.view(np.uint8)
    for b in range(8):
        raw[b] = buf[at + b]
    scratch[0] += delta
    for b in range(8):
        buf[at + b] = raw[b]


@njit(cache=True, nogil=True)
def encode(buf, template, stamp_ns, offsets, position, velocity, effort, scratch):
    """The message of the layout (``template``, ``offsets``) stamped ``stamp_ns`` with the fields the
    layout has (position m / velocity m/s / effort N or A; the others are not read) into ``buf``
    (at least the template's size)."""
    for b in range(template.shape[0]):
        buf[b] = template[b]
    put_stamp(buf, stamp_ns)
    if offsets[0] >= 0:
        put_f64s(buf, offsets[0], position, scratch)
    if offsets[1] >= 0:
        put_f64s(buf, offsets[1], velocity, scratch)
    if offsets[2] >= 0:
        put_f64s(buf, offsets[2], effort, scratch)


@njit(cache=True, nogil=True)
def matches(buf, length, template, mask):
    """Is the received message (``length`` bytes of ``buf``) of the layout: long enough, the constant
    bytes the template's?"""
    if length < template.shape[0]:
        return False
    for b in range(template.shape[0]):
        if mask[b] and buf[b] != template[b]:
            return False
    return True


@njit(cache=True, nogil=True)
def decode_field(buf, offsets, field, out, scratch):
    """Field ``field`` (0 position, 1 velocity, 2 effort) of a message of the layout into ``out``."""
    get_f64s(buf, offsets[field], out, scratch)
