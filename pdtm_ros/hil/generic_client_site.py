"""The lab as an experimental site for OpenSees's ``genericClient`` element (ROS-free).

OpenSees integrates the equation of motion of the numerical model; the ``genericClient`` element
(``SRC/element/generic/GenericClient.cpp``, over ``SRC/actor/channel/TCP_Socket.cpp``) stands for the
physical substructure and asks a remote site for its restoring force.  This module is that site's
protocol, sans ROS: the node ``nodes/site_server.py`` turns each new trial displacement into one PsD
step of the lab (ramp + hold through the AC) and answers with the load-cell force at the end of the
hold.

The wire (what the client does, as read in OpenSees's sources and checked against openseespy 3.7.1.2):

* the client connects over TCP and sends an ID of 11 int32 (native byte order):
  ``[n, n, n, 0, 1, 0, 0, 0, n, 0, dataSize]`` — sizes of the trial displacement, velocity,
  acceleration, (force), time it sends and of the (disp, vel, accel,) force, (time) it wants back;
  ``dataSize >= max(1 + 3 n + 1, n * n)`` (larger with ``-dataSize``);
* after that every message, both ways, is exactly ``dataSize`` float64, native order, no header;
* what the client sends: slot 0 is a code, then ``d`` (n, m), ``v`` (n, m/s), ``a`` (n, m/s^2) and the
  time (s) of its domain; codes: 3 setTrialResponse, 5 commitState, 10 getForce, 12 getInitialStiff,
  13 getTangentStiff, 14 getDamp, 15 getMass, 99 die (sent by the element's destructor, e.g. ``wipe``);
* the site answers 10 with the force (n, N) in slots 0..n-1 and 12-15 with an n x n matrix,
  column-major; 3, 5 and 99 get no answer.

Per analysis step the client sends code 3 twice with the same displacement (the integrator's
predictor, then its update with the corrected velocity and acceleration), asks for the force (10) in
between and commits (5).  Before the first step it sends code 3 once at time 0 with zero
displacement (the domain's initial update).  So a PsD step runs for a code 3 whose (time,
displacement) differ from the last one's — one step per new displacement or new analysis step (a step
of an implicit client's Newton iteration is a new displacement too), never per message.

Refused (:class:`Refused`, a one-line reason; the site closes the connection): an ID that is not a
genericClient's, a DOF count that is not the config's number of floors, a code the site does not serve,
NaN/inf anywhere in what the client sends, and a trial displacement beyond the AC's displacement limit
(``actuator_controller.limits.displacement``, per actuator) — refused before any command goes out.
"""
from __future__ import annotations

import socket
from dataclasses import dataclass, field

import numpy as np

from pdtm_ros.core.integrators import PsDState

ID_INTS = 11  # int32 in the client's ID
ID_BYTES = 4 * ID_INTS
SET_TRIAL, COMMIT, GET_FORCE, GET_INITIAL_STIFF, GET_TANGENT_STIFF, GET_DAMP, GET_MASS, DIE = 3, 5, 10, 12, 13, 14, 15, 99
CODE_NAMES = {SET_TRIAL: "setTrialResponse", COMMIT: "commitState", GET_FORCE: "getForce",
              GET_INITIAL_STIFF: "getInitialStiff", GET_TANGENT_STIFF: "getTangentStiff", GET_DAMP: "getDamp",
              GET_MASS: "getMass", DIE: "die"}
SITE_READY = "site ready: waiting for the client"  # the site_server's /pdtc/status detail once the lab can step
MAX_DATA_SIZE = 1 << 20  # float64 per message: beyond this an ID is garbage, not a client


class Refused(Exception):
    """The site refuses the client: the reason, one line."""


@dataclass
class Request:
    """One message of the client.  ``step``: a code 3 that starts a new PsD step (see the module doc)."""

    code: int
    d: np.ndarray
    v: np.ndarray
    a: np.ndarray
    t: float
    step: bool = False

    @property
    def name(self) -> str:
        return CODE_NAMES.get(self.code, str(self.code))


def expected_id(n: int, data_size: int) -> np.ndarray:
    """The ID a genericClient of ``n`` basic DOFs sends (module doc)."""
    ids = np.zeros(ID_INTS, dtype=np.int32)
    ids[[0, 1, 2, 8]] = n
    ids[4] = 1
    ids[10] = data_size
    return ids


def min_data_size(n: int) -> int:
    return max(1 + 3 * n + 1, n * n)


@dataclass
class GenericClientProtocol:
    """The site's side of the genericClient protocol, without I/O: :meth:`handshake` on the ID's bytes,
    :meth:`decode` on each message's bytes, :meth:`force_reply` / :meth:`matrix_reply` for the answers.

    ``n``: floors (the client's DOFs must be the same); ``initial_stiffness`` (n x n, N/m): what
    getInitialStiff / getTangentStiff answer (the config's estimate, for ``algorithm Linear -initial``);
    ``limit`` (n, m): |d| beyond it is refused.  Mass and damping are answered with zeros: they live in
    the OpenSees model."""

    n: int
    initial_stiffness: np.ndarray
    limit: np.ndarray
    data_size: int = 0  # known after the handshake
    last_t: float = 0.0  # (time, displacement) of the last code 3: the start is (0, 0)
    last_d: np.ndarray = field(default=None)  # type: ignore[assignment]
    counts: dict = field(default_factory=dict)  # messages per code name

    def __post_init__(self):
        self.initial_stiffness = np.asarray(self.initial_stiffness, float).reshape(self.n, self.n)
        self.limit = np.broadcast_to(np.asarray(self.limit, float), (self.n,)).copy()
        if self.last_d is None:
            self.last_d = np.zeros(self.n)

    @property
    def message_bytes(self) -> int:
        return 8 * self.data_size

    def handshake(self, raw: bytes) -> int:
        """Check the client's ID (ID_BYTES bytes); returns dataSize."""
        if len(raw) != ID_BYTES:
            raise Refused(f"malformed ID: {len(raw)} bytes, a genericClient sends {ID_BYTES} (11 int32)")
        ids = np.frombuffer(raw, dtype=np.int32)
        dofs, size = int(ids[0]), int(ids[10])
        if dofs != self.n and 0 < dofs <= 1000 and (ids == expected_id(dofs, size)).all():
            raise Refused(f"the client has {dofs} DOF(s), this site's building has {self.n} floor(s): give the "
                          f"genericClient element one DOF per floor ({self.n})")
        if not (ids == expected_id(self.n, size)).all() or not min_data_size(self.n) <= size <= MAX_DATA_SIZE:
            raise Refused(f"malformed ID {ids.tolist()}: a genericClient of {self.n} DOFs sends "
                          f"{expected_id(self.n, min_data_size(self.n)).tolist()} (the last value, dataSize, "
                          f"from {min_data_size(self.n)} to {MAX_DATA_SIZE})")
        self.data_size = size
        return size

    def decode(self, raw: bytes) -> Request:
        """One message (``message_bytes`` bytes) of the client, checked (module doc)."""
        if len(raw) != self.message_bytes:
            raise Refused(f"short message: {len(raw)} of {self.message_bytes} bytes")
        vals = np.frombuffer(raw, dtype=np.float64)
        n = self.n
        code = int(vals[0]) if np.isfinite(vals[0]) else -1
        if code != vals[0] or code not in CODE_NAMES:
            raise Refused(f"message code {float(vals[0])!r} is not one this site serves "
                          f"({', '.join(f'{c} {name}' for c, name in CODE_NAMES.items())})")
        used = vals[1:2 + 3 * n]
        if not np.isfinite(used).all():
            bad = int(np.flatnonzero(~np.isfinite(used))[0]) + 1
            raise Refused(f"{CODE_NAMES[code]} (code {code}): slot {bad} is {float(vals[bad])!r}: NaN/inf refused")
        req = Request(code, vals[1:1 + n].copy(), vals[1 + n:1 + 2 * n].copy(), vals[1 + 2 * n:1 + 3 * n].copy(),
                      float(vals[1 + 3 * n]))
        self.counts[req.name] = self.counts.get(req.name, 0) + 1
        if code == SET_TRIAL:
            over = np.flatnonzero(np.abs(req.d) > self.limit)
            if len(over):
                i = int(over[0])
                raise Refused(f"trial displacement {req.d[i]:.6g} m on floor {i + 1} is beyond the interlock limit "
                              f"{self.limit[i]:.6g} m (actuator_controller.limits.displacement): not commanded")
            req.step = req.t != self.last_t or not np.array_equal(req.d, self.last_d)
            self.last_t, self.last_d = req.t, req.d
        return req

    def force_reply(self, force) -> bytes:
        out = np.zeros(self.data_size)
        out[:self.n] = force
        return out.tobytes()

    def matrix_reply(self, code: int) -> bytes:
        """The answer to 12-15: the stiffness estimate (12, 13) or zeros (14 damping, 15 mass), column-major."""
        out = np.zeros(self.data_size)
        if code in (GET_INITIAL_STIFF, GET_TANGENT_STIFF):
            out[:self.n * self.n] = self.initial_stiffness.ravel(order="F")
        return out.tobytes()


class ClientIntegrator:
    """Where the PDTC has its integrator, the site has the client: the PsD state of step n is what the
    client sent for it (d, and its newest v, a for that d: the corrected ones once it has updated), the
    force the one measured.  Quacks like :class:`~pdtm_ros.core.integrators.PsDIntegrator` for the PDTC
    code's start / correct; it never predicts (the client does)."""

    name = "opensees_generic_client"

    def __init__(self, n: int, dt: float):
        self.dt = dt  # s, T_e: /pdtc/state's t = n T_e (the client's own dt should be the same)
        self.n = 0
        self.d = self.v = self.a = np.zeros(n)
        self.r = np.zeros(n)

    def trial(self, d, v, a) -> None:
        self.d, self.v, self.a = np.asarray(d, float), np.asarray(v, float), np.asarray(a, float)

    def start(self, r0, ag0: float) -> PsDState:
        self.r = np.asarray(r0, float)
        z = np.zeros_like(self.r)
        return PsDState(0, z, z.copy(), z.copy(), self.r)

    def correct(self, r_meas) -> PsDState:
        self.n += 1
        self.r = np.asarray(r_meas, float)
        return PsDState(self.n, self.d.copy(), self.v.copy(), self.a.copy(), self.r)

    def update_rates(self, state: PsDState) -> None:
        """The client's newest v, a into ``state`` if they are for its displacement (the update message)."""
        if np.array_equal(self.d, state.d):
            state.v, state.a = self.v.copy(), self.a.copy()


class SiteConnection:
    """The TCP side: a listening socket on 127.0.0.1, at most one client, read without blocking.

    ``on_id(raw) -> dataSize`` checks the client's ID (it may raise :class:`Refused`, which :meth:`poll`
    lets through); :meth:`poll` returns what has arrived since, in order: ``("msg", bytes)`` per whole
    message, then ``("eof", reason)`` once the client has gone (closed, reset, killed)."""

    def __init__(self, listener: socket.socket, on_id):
        self.listener = listener
        listener.setblocking(False)
        self.on_id = on_id
        self.sock: socket.socket | None = None
        self.buf = bytearray()
        self.size = 0  # bytes per message; 0 until the ID is in
        self.closed = False

    @property
    def connected(self) -> bool:
        return self.sock is not None

    def poll(self) -> list[tuple[str, object]]:
        if self.closed:
            return []
        if self.sock is None:
            try:
                self.sock, _peer = self.listener.accept()
            except BlockingIOError:
                return []
            self.sock.setblocking(True)
            self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        gone = None
        while True:
            try:
                chunk = self.sock.recv(1 << 16, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                gone = f"connection lost ({exc.strerror or exc})"
                break
            if not chunk:
                gone = "the client closed the connection"
                break
            self.buf += chunk
        out: list[tuple[str, object]] = []
        if self.size == 0 and len(self.buf) >= ID_BYTES:
            raw, self.buf = bytes(self.buf[:ID_BYTES]), self.buf[ID_BYTES:]
            self.size = 8 * self.on_id(raw)
        while self.size and len(self.buf) >= self.size:
            out.append(("msg", bytes(self.buf[:self.size])))
            del self.buf[:self.size]
        if gone is not None:
            if self.buf:
                gone += f" in the middle of a message ({len(self.buf)} of {self.size or ID_BYTES} bytes)"
            out.append(("eof", gone))
            self.close()
        return out

    def send(self, data: bytes) -> None:
        if self.sock is not None:
            self.sock.sendall(data)

    def close(self) -> None:
        if self.sock is not None:
            try:
                self.sock.close()
            finally:
                self.sock = None
        try:
            self.listener.close()
        except OSError:
            pass
        self.closed = True
