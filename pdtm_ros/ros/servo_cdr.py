"""Fast path for the servo-rate messages: CDR bytes of a fixed-layout JointState or Clock (the codecs of
every other message, and these from one place: :mod:`pdtm_ros.ros.codecs`).

At 1–2 kHz the rig's cost is rclpy's conversion between Python message
objects and CDR, not physics (bench/bench_dds.py).  The rig's servo messages
always have the same layout — the same joint names, the same number of values
per field — so each is a template with its stamp and values written at fixed
offsets, published as bytes (rclpy's ``publish`` takes serialized messages)
and read back from raw subscriptions with numpy views.  Received bytes of any other layout
(another publisher, a real DAQ driver with other names or a frame id) go
through rclpy's deserializer: nothing is refused here, it is only slower.
A published message is exactly what ``ros2 bag record`` stores for it.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState

FIELDS = ("position", "velocity", "effort")
_STAMP = struct.Struct("<iI")  # builtin_interfaces/Time: int32 sec, uint32 nanosec
_U32 = struct.Struct("<I")
_CDR_LE = b"\x00\x01\x00\x00"  # encapsulation header: plain CDR, little endian


@dataclass
class Sample:
    """A decoded servo message: stamp (ns), joint names and the three arrays (SI units of the topic)."""
    stamp_ns: int
    names: list[str]
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


def stamp_ns_of(sec: int, nanosec: int) -> int:
    return sec * 1_000_000_000 + nanosec


class JointStateWire:
    """Encode/decode ``sensor_msgs/JointState`` with fixed ``names``, an empty frame id and ``len(names)``
    values in each of ``fields`` (the other fields empty), as CDR bytes (XCDR1, little endian).

    The layout follows the CDR rules (each primitive aligned to its size, counted from the end of the
    4-byte encapsulation header; strings as uint32 length incl. the NUL, then the bytes); padding is
    written as zeros and ignored when decoding (rclpy leaves whatever was in its buffer there)."""

    def __init__(self, names: list[str], fields: tuple[str, ...]):
        self.names = list(names)
        self.n = len(names)
        self.fields = tuple(f for f in FIELDS if f in fields)
        constant: list[tuple[int, bytes]] = [(0, _CDR_LE)]
        self._at: dict[str, int] = {}
        at = 4 + 8  # header.stamp right after the encapsulation header

        def aligned(offset: int, size: int) -> int:
            return offset + (-(offset - 4)) % size

        def put(offset: int, data: bytes) -> int:
            constant.append((offset, data))
            return offset + len(data)

        at = put(at, _U32.pack(1) + b"\0")  # header.frame_id = ""
        at = put(aligned(at, 4), _U32.pack(self.n))
        for name in self.names:
            raw = name.encode() + b"\0"
            at = put(aligned(at, 4), _U32.pack(len(raw)) + raw)
        for field in FIELDS:
            count = self.n if field in self.fields else 0
            at = put(aligned(at, 4), _U32.pack(count))
            if count:
                at = aligned(at, 8)
                self._at[field] = at
                at += 8 * count
        self.size = at
        self._template = bytearray(at)
        for offset, data in constant:
            self._template[offset:offset + len(data)] = data
        self._skeleton = _merged(constant)  # what a message of this layout has in common with the template
        self._vec = struct.Struct(f"<{self.n}d")
        self._empty = np.zeros(0)
        self._offsets = tuple(self._at.get(f) for f in FIELDS)  # of position, velocity, effort (None: empty)
        check = deserialize_message(bytes(self._template), JointState)  # rclpy must read the layout as meant
        if list(check.name) != self.names or any(len(getattr(check, f)) != (self.n if f in self.fields else 0)
                                                  for f in FIELDS):
            raise RuntimeError(f"JointState CDR layout for {self.names} {self.fields} is not what rclpy reads")

    def encode(self, stamp_ns: int, position=None, velocity=None, effort=None) -> bytes:
        """CDR bytes of the message stamped ``stamp_ns`` (ns) with the given arrays (length n each)."""
        buf = self._template[:]
        _STAMP.pack_into(buf, 4, *divmod(stamp_ns, 1_000_000_000))
        for field, values in (("position", position), ("velocity", velocity), ("effort", effort)):
            if values is not None:  # (struct packs Python floats faster than numpy scalars)
                self._vec.pack_into(buf, self._at[field], *(values.tolist() if isinstance(values, np.ndarray)
                                                            else values))
        return bytes(buf)

    def decode(self, data: bytes) -> Sample:
        """A received message (CDR bytes); any layout is accepted, this one is the fast one."""
        if len(data) >= self.size and all(data[a:b] == same for a, b, same in self._skeleton):
            sec, nsec = _STAMP.unpack_from(data, 4)
            unpack, empty = self._vec.unpack_from, self._empty
            p, v, e = (empty if at is None else np.array(unpack(data, at)) for at in self._offsets)  # float64 copies
            return Sample(stamp_ns_of(sec, nsec), self.names, p, v, e)
        msg = deserialize_message(data, JointState)
        return Sample(stamp_ns_of(msg.header.stamp.sec, msg.header.stamp.nanosec), list(msg.name),
                      np.asarray(msg.position, dtype=float), np.asarray(msg.velocity, dtype=float),
                      np.asarray(msg.effort, dtype=float))


def _merged(parts: list[tuple[int, bytes]]) -> list[tuple[int, int, bytes]]:
    """Adjacent (offset, bytes) pieces joined: a few slice comparisons per decoded message."""
    out: list[list] = []
    for offset, data in sorted(parts):
        if out and out[-1][1] == offset:
            out[-1][1] += len(data)
            out[-1][2] += data
        else:
            out.append([offset, offset + len(data), data])
    return [(a, b, bytes(d)) for a, b, d in out]


class ClockWire:
    """CDR bytes of ``rosgraph_msgs/Clock`` (a lone builtin_interfaces/Time)."""

    def __init__(self):
        self._template = bytearray(_CDR_LE + bytes(8))

    def encode(self, stamp_ns: int) -> bytes:
        buf = self._template[:]
        _STAMP.pack_into(buf, 4, *divmod(stamp_ns, 1_000_000_000))
        return bytes(buf)
