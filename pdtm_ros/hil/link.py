"""The hardware link: framed binary messages between the ``hardware_bridge`` node and a lab device.

ROS-free (plain sockets and :mod:`struct`), so that the device side needs no
ROS at all.  In the spirit of OpenFresco's GenericTCP / ExperimentalSite: the
controllers' side sends valve currents, the lab answers with DAQ samples.

Every frame is a fixed 24-byte header and ``n`` float64 values, little-endian::

    offset  size  field
         0     4  magic    b"PDTM"
         4     1  version  1
         5     1  type     MsgType
         6     2  n        number of float64 values that follow (uint16)
         8     8  tick     int64, the servo tick the frame is about
        16     8  ack      int64, the tick of the newest CURRENT the device has applied (-1: none)
        24   8 n  values   float64

Over TCP frames follow one another on the stream (TCP_NODELAY); over UDP
each datagram is exactly one frame.  A frame whose magic, version, type or
length is wrong is rejected with :class:`FrameError` naming what was wrong.
The payload of each message type is in docs/hardware.md; :data:`REPORT_FIELDS`
names the device's final figures.
"""
from __future__ import annotations

import select
import socket
import struct
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

MAGIC = b"PDTM"
VERSION = 1
HEADER = struct.Struct("<4sBBHqq")
MAX_VALUES = 4096  # a sanity bound on n: 32 kB of payload
LINKS = ("tcp", "udp")

CLOCKS = ("sim", "real")  # clock mode as sent in HELLO / WELCOME: its index
# the device's final figures (REPORT payload, in this order)
REPORT_FIELDS = ("servo ticks", "valve saturated ticks", "stroke exceeded ticks", "late ticks",
                 "waits for a current", "frames rejected", "replies resent", "datagrams dropped")
UDP_BUFFER = 1 << 20  # bytes of socket buffer asked for a UDP end (a burst after a stall must fit)


class MsgType(IntEnum):
    HELLO = 1  # bridge -> device: [servo_rate_hz, clock, floors (0 = any)]
    WELCOME = 2  # device -> bridge: [servo_rate_hz, clock, floors, truth (1: DAQ carries the true state)]
    START = 3  # bridge -> device: sample tick 0 (sim: answered by DAQ 0; real: the device's loop starts)
    DAQ = 4  # device -> bridge: tick k, [x_meas (n, m), f_meas (n, N)] (+ [x (n, m), v (n, m/s), F(x) (n, N)])
    CURRENT = 5  # bridge -> device: tick = DAQ sample answered, [u (n, A)]
    STOP = 6  # bridge -> device: end of the session (answered by REPORT)
    REPORT = 7  # device -> bridge: REPORT_FIELDS


class FrameError(ValueError):
    """A frame that breaks the protocol (bad magic, version, type or length)."""


class LinkError(ConnectionError):
    """The link failed: the peer closed it, went silent, or broke the protocol's sequence."""


@dataclass(slots=True)
class Frame:
    type: MsgType
    tick: int
    ack: int
    values: np.ndarray  # float64, read-only view of the received bytes


def encode(kind: MsgType, tick: int = 0, ack: int = -1, values=()) -> bytes:
    """One frame's bytes."""
    payload = np.asarray(values, dtype="<f8")
    return HEADER.pack(MAGIC, VERSION, kind, payload.size, tick, ack) + payload.tobytes()


def check_header(buf) -> tuple[MsgType, int, int, int]:
    """(type, n, tick, ack) of a frame header (the first 24 bytes of ``buf``); FrameError if it is bad."""
    if len(buf) < HEADER.size:
        raise FrameError(f"short frame: {len(buf)} bytes, a header alone is {HEADER.size}")
    magic, version, kind, n, tick, ack = HEADER.unpack_from(buf)
    if magic != MAGIC:
        raise FrameError(f"bad magic {bytes(magic)!r} (expected {MAGIC!r}): not a pdtm_ros link frame; "
                         "check that both ends speak this protocol and the port is the device's")
    if version != VERSION:
        raise FrameError(f"link protocol version {version}, this end speaks {VERSION}: "
                         "use the same pdtm_ros version on both ends")
    try:
        kind = MsgType(kind)
    except ValueError:
        raise FrameError(f"unknown message type {kind} (known: "
                         f"{', '.join(f'{t.value} {t.name}' for t in MsgType)})") from None
    if n > MAX_VALUES:
        raise FrameError(f"{kind.name} frame announces {n} values, more than {MAX_VALUES}")
    return kind, n, tick, ack


def decode(buf) -> Frame:
    """A whole frame from ``buf`` (exactly one frame's bytes); FrameError if it is malformed."""
    kind, n, tick, ack = check_header(buf)
    want = HEADER.size + 8 * n
    if len(buf) != want:
        raise FrameError(f"wrong length: {kind.name} frame of {len(buf)} bytes, its header announces "
                         f"{n} float64 values ({want} bytes)")
    return Frame(kind, tick, ack, np.frombuffer(buf, dtype="<f8", count=n, offset=HEADER.size))


def expect_values(frame: Frame, n: int, what: str) -> np.ndarray:
    """The frame's values, FrameError unless there are exactly ``n`` (``what`` names them)."""
    if frame.values.size != n:
        raise FrameError(f"{frame.type.name} frame (tick {frame.tick}) with {frame.values.size} values, "
                         f"expected {n} ({what})")
    return frame.values


class Link:
    """One end of a link over a socket: ``send`` frames, ``recv`` them with a timeout.

    TCP: a connected stream socket.  UDP: a datagram socket with a fixed
    ``peer`` (the bridge) or none yet (the device learns the bridge's address
    from its first valid frame and then ignores other senders).
    ``drop_every`` (UDP only, fault injection for rehearsals): every Nth
    datagram this end would send is dropped instead (counted).
    """

    def __init__(self, sock: socket.socket, kind: str, peer=None, drop_every: int = 0):
        if kind not in LINKS:
            raise ValueError(f"link {kind!r}: use one of {LINKS}")
        self.sock, self.kind, self.peer = sock, kind, peer
        self.stream = kind == "tcp"
        self.drop_every = drop_every if not self.stream else 0
        self.sent = 0
        self.dropped = 0
        self.last_sent = b""  # the bytes of the last frame sent (for resends)
        self.strangers = 0  # UDP datagrams from an address other than the peer's
        self._buf = bytearray()
        if self.stream:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        else:  # the kernel caps these at net.core.rmem_max / wmem_max
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_BUFFER)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, UDP_BUFFER)

    def send(self, kind: MsgType, tick: int = 0, ack: int = -1, values=()) -> None:
        self.send_bytes(encode(kind, tick, ack, values))

    def send_bytes(self, data: bytes) -> None:
        self.sent += 1
        self.last_sent = data
        if self.stream:
            self.sock.sendall(data)
            return
        if self.drop_every and self.sent % self.drop_every == 0:
            self.dropped += 1
            return
        if self.peer is None:
            raise LinkError("no peer to send to yet (a UDP device answers only after the bridge's first frame)")
        self.sock.sendto(data, self.peer)

    def recv(self, timeout: float | None) -> Frame | None:
        """The next frame, or None if none came within ``timeout`` s (None: wait for ever).

        LinkError if the peer closed a TCP link; FrameError for a malformed frame (over TCP the
        stream cannot be resynchronised after one: close the link)."""
        if self.stream:
            return self._recv_stream(timeout)
        if not self._readable(timeout):
            return None
        data, addr = self.sock.recvfrom(65536)
        if self.peer is not None and addr != self.peer:
            self.strangers += 1
            return None
        frame = decode(data)
        if self.peer is None:
            self.peer = addr
        return frame

    def _readable(self, timeout: float | None) -> bool:
        if timeout is not None and timeout <= 0:
            timeout = 0.0
        return bool(select.select([self.sock], [], [], timeout)[0])

    def _recv_stream(self, timeout: float | None) -> Frame | None:
        buf = self._buf
        while True:
            if len(buf) >= HEADER.size:
                kind, n, _tick, _ack = check_header(buf)
                size = HEADER.size + 8 * n
                if len(buf) >= size:
                    frame = decode(bytes(buf[:size]))
                    del buf[:size]
                    return frame
            if not self._readable(timeout):
                return None
            chunk = self.sock.recv(65536)
            if not chunk:
                raise LinkError("the peer closed the link" + (f" in the middle of a frame ({len(buf)} bytes "
                                                                "received)" if buf else ""))
            buf += chunk

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


def listener(kind: str, host: str = "127.0.0.1", port: int = 0) -> socket.socket:
    """The device's socket, bound to (host, port) (port 0: any free port; see ``getsockname()``)."""
    if kind not in LINKS:
        raise ValueError(f"link {kind!r}: use one of {LINKS}")
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM if kind == "tcp" else socket.SOCK_DGRAM)
    if kind == "tcp":
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    if kind == "tcp":
        sock.listen(1)
    return sock


def accept(sock: socket.socket, kind: str, timeout: float | None, drop_every: int = 0) -> Link | None:
    """Device side: the link to the bridge (TCP: accept its connection; UDP: the bound socket, whose
    peer is the first sender of a valid frame). None if no bridge connected within ``timeout`` s."""
    if kind == "udp":
        return Link(sock, "udp", drop_every=drop_every)
    if not select.select([sock], [], [], timeout)[0]:
        return None
    conn, _addr = sock.accept()
    return Link(conn, "tcp")


def connect(kind: str, host: str, port: int, timeout: float, drop_every: int = 0) -> Link:
    """Bridge side: a link to the device at (host, port); LinkError if a TCP device refuses for
    ``timeout`` s (a UDP link has no connection: the handshake shows whether the device is there)."""
    import time

    if kind == "udp":
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1" if host.startswith("127.") else "0.0.0.0", 0))
        return Link(sock, "udp", peer=(host, port), drop_every=drop_every)
    deadline = time.monotonic() + timeout
    while True:
        try:
            conn = socket.create_connection((host, port), timeout=max(0.1, deadline - time.monotonic()))
        except OSError as exc:
            if time.monotonic() > deadline:
                raise LinkError(f"no device at tcp://{host}:{port} after {timeout:.0f} s ({exc.strerror or exc})"
                                ) from None
            time.sleep(0.1)
            continue
        conn.settimeout(None)
        return Link(conn, "tcp")


def percentiles(samples, qs=(50, 99)) -> list[float]:
    """Percentiles of a list of figures (zeros if it is empty)."""
    if not samples:
        return [0.0 for _ in qs]
    return [float(v) for v in np.percentile(np.asarray(samples), qs)]
