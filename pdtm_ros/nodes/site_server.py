"""`site_server` node: the lab as an experimental site that OpenSees's ``genericClient`` drives.

It takes the PDTC's place in the rig (``pdtm site``) and is the PDTC in everything but the integrator:
a subclass of the PDTC's adapter :class:`~pdtm_ros.nodes.pdtc.PdtcNode` under the same ROS node name
(``pdtc``: the AC, the building, the recorder and the operator commands see the PDTC they know), around
the same step protocol, :class:`~pdtm_ros.core.step_protocol.PdtcStepper`, made with ``client=True`` and
:class:`~pdtm_ros.hil.generic_client_site.ClientIntegrator` in the integrator's place.  So each step's
command (ramp + hold, ``/pdtc/command`` stamped with the DAQ sample it follows), the interlock handshake
with the AC, abandoning a step at a trip, pause / resume / e-stop, ``/pdtc/state`` and ``/pdtc/status``
are the PDTC's own rules and code.  What differs is where the next displacement comes from and where the
measured force goes: the client, over the protocol of :mod:`pdtm_ros.hil.generic_client_site` (read
there), instead of eq. (2) integrated here.  This node only moves the client's messages in and out: a new
trial displacement is the stepper's :meth:`~PdtcStepper.command` (once it :meth:`~PdtcStepper.awaits_command`:
the step in progress is complete), a force request is answered once the step it follows is complete, the
client's end is the stepper's :meth:`~PdtcStepper.end`; ``/pdtc/state`` of a step is held until the
client's corrected v, a are in.

The force the client gets is the load-cell reading at the end of the hold: the DAQ sample the PDTC
code integrates — in a sim-clock rig with the realistic AC the sample as the AC verified it (its verdict
on ``/pdtm/interlock``).  A client's EOF or code 99 ends the test cleanly after the step in progress;
a refused client (see the protocol module) ends it with the reason on ``/pdtc/status`` (aborted) and
the log, exit code 1.

The listening socket: an inherited descriptor ``PDTM_SITE_FD`` (``pdtm site`` binds it, so the port is
known before the node starts), else 127.0.0.1 port ``PDTM_SITE_PORT`` (0: any; the port goes on the
log).  The AC's displacement limit comes from the params file the node was started with.
"""
from __future__ import annotations

import os
import socket
import sys
import time
from collections import deque

import numpy as np

from pdtm_ros.core.step_protocol import Done, PdtcStepper
from pdtm_ros.hil.generic_client_site import (COMMIT, DIE, GET_FORCE, SET_TRIAL, SITE_READY, ClientIntegrator,
                                              GenericClientProtocol, Refused, SiteConnection)
from pdtm_ros.interfaces import STATUS_RUNNING
from pdtm_ros.ros.runner import run_node
from pdtm_ros.nodes.pdtc import PdtcNode
from pdtm_ros.params import assembly
from pdtm_ros.params.config import ConfigError, load_config

ENV_FD, ENV_PORT = "PDTM_SITE_FD", "PDTM_SITE_PORT"
POLL_S = 0.001  # s the executor waits for ROS events before the socket is read again (connected)


def _params_file(argv) -> str:
    for i, arg in enumerate(argv[:-1]):
        if arg == "--params-file":
            return argv[i + 1]
    raise ConfigError("site_server: no --params-file given (start it as: site_server --ros-args --params-file "
                      "FILE, or with pdtm site)")


def _listener() -> socket.socket:
    if os.environ.get(ENV_FD):
        return socket.socket(fileno=int(os.environ[ENV_FD]))
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", int(os.environ.get(ENV_PORT, "0"))))
    sock.listen(1)
    return sock


class _Record:
    """The configured record's ground acceleration by step (NaN past its end): /pdtc/state's ``ag``
    (the protocol does not carry the client's record)."""

    def __init__(self, accel):
        self.accel = accel

    def __len__(self) -> int:
        return len(self.accel)  # (the stepper's nominal steps: the configured record's)

    def __getitem__(self, i: int) -> float:
        return float(self.accel[i]) if 0 <= i < len(self.accel) else float("nan")


class _SocketPoll:
    """The node's loop hook (run_node reads the socket after each executor spin of at most POLL_S)."""

    running = True
    deadlines = True  # (a loop on the wall clock: PDTM_RT applies to its process, as to a real-clock servo loop's)

    def __init__(self, node: "SiteServerNode"):
        self.node = node

    def time_to_next(self) -> float:
        return POLL_S if self.node.conn.connected else 0.02

    def poll(self) -> None:
        self.node.poll_client()


class SiteServerNode(PdtcNode):
    def configure(self) -> None:
        super().configure()
        full = load_config(_params_file(sys.argv))
        m, _c, k = assembly.pdtc_matrices(self.cfg)
        self.restart.path = None  # the client holds the test's state: no restart from a checkpoint
        # the PDTC's step protocol with the client in the integrator's place (in place of PdtcNode's own)
        self.stepper = PdtcStepper(ClientIntegrator(self.n, self.cfg.shared["time_step"]), _Record(self.motion.accel),
                                   self.n, self._end_of_step_ns, self.interlocked, self.sim, client=True)
        self.integrator = self.stepper.integrator
        self.protocol = GenericClientProtocol(self.n, k, full.sections["actuator_controller"]["limits.displacement"])
        self.conn = SiteConnection(_listener(), self.protocol.handshake)
        host, port = self.conn.listener.getsockname()[:2]
        self.get_logger().info(f"genericClient site on {host}:{port}")
        self.inbox: deque = deque()  # the client's requests (and its end), served in order
        self.ended: str | None = None  # how the test ended (the client's end, or the refusal)
        self.refused: str | None = None
        self._unpublished = None  # the completed step's Integrated, until the client's corrected v, a are in
        self._ready_told = False
        self._pumping = False
        self._t_request = None  # monotonic s of the step's code 3
        self.round_trips: list[float] = []  # s from a step's code 3 to its force reply
        self.loop = _SocketPoll(self)

    # -- the stepper's actions (PdtcNode.act), and the client's answers they allow ---------------------
    def act(self, actions) -> None:
        for a in actions:
            if isinstance(a, Done):  # the client ended the test (PdtcNode.act: status done, stop)
                self._flush_state()
                self.ended = a.why
                self.conn.close()
                self.get_logger().info(f"client ended the test: {self.ended}")
            super().act([a])
        if self.stepper.awaits_command() and self.stop_reason is None:
            if not self._ready_told:
                self._ready_told = True
                self.publish_status(STATUS_RUNNING, SITE_READY)
            self.pump()  # the force the client asks for is in

    def publish_state(self, a) -> None:
        self._unpublished = a
        if a.step == 0:
            self._flush_state()

    def _flush_state(self) -> None:
        if self._unpublished is not None:
            a, self._unpublished = self._unpublished, None
            self.integrator.update_rates(a.state)
            super().publish_state(a)

    # -- the client -------------------------------------------------------------------------------
    def poll_client(self) -> None:
        if self.stop_reason is not None:
            return
        try:
            for kind, what in self.conn.poll():
                if kind == "msg":
                    self.inbox.append(self.protocol.decode(what))
                else:
                    self.inbox.append(what)  # the end of the connection: a reason
        except Refused as exc:
            self.refuse(str(exc))
            return
        self.pump()

    def pump(self) -> None:
        """Serve the client's requests in order, as far as the lab allows: a new step waits for the step
        in progress, a force for the step it follows (both: until the stepper awaits the next command)."""
        if self._pumping:
            return  # (the stepper's actions of a request served below: this loop goes on with the next)
        self._pumping = True
        try:
            while self.inbox and self.stop_reason is None:
                req = self.inbox[0]
                if isinstance(req, str) or req.code == DIE:
                    self.inbox.popleft()  # (the stepper ends the test after the step in progress)
                    self.act(self.stepper.end(req if isinstance(req, str) else "the client sent code 99 (die)"))
                    return
                if req.code in (SET_TRIAL, GET_FORCE) and (req.code == GET_FORCE or req.step) \
                        and not self.stepper.awaits_command():
                    return
                self.inbox.popleft()
                if req.code == SET_TRIAL:
                    if req.step:
                        self._flush_state()
                        self._t_request = time.monotonic()
                    self.integrator.trial(req.d, req.v, req.a)
                    if req.step:
                        self.act(self.stepper.command(req.d))
                elif req.code == GET_FORCE:
                    self.conn.send(self.protocol.force_reply(self.integrator.r))
                    if self._t_request is not None:
                        self.round_trips.append(time.monotonic() - self._t_request)
                        self._t_request = None
                elif req.code == COMMIT:
                    self._flush_state()
                else:  # 12-15: matrices
                    self.conn.send(self.protocol.matrix_reply(req.code))
        finally:
            self._pumping = False

    def refuse(self, reason: str) -> None:
        """Close the connection; the test ends, aborted, with the reason (one line: the log, /pdtc/status)."""
        self.refused = self.ended = reason
        self.aborted = f"refused the client: {reason}"
        self.conn.close()
        self.abort(self.aborted)

    def figures(self) -> dict:
        rep = super().figures()
        rep.update({f"client {name}": n for name, n in self.protocol.counts.items()})
        rep["client end"] = self.ended or ""
        if self.round_trips:
            rt = np.asarray(self.round_trips)
            rep.update({"step round trip p50 s": float(np.percentile(rt, 50)),
                        "step round trip p99 s": float(np.percentile(rt, 99)), "step round trips": len(rt)})
        return rep

    def release(self) -> str | None:
        """Cleanup is refused: configure took the genericClient's listening socket (the one ``pdtm site``
        handed the node, or the port it bound), and a configure after a cleanup could not take it again."""
        return ("the site server's listening socket for the genericClient was taken by its configure and cannot "
                "be taken again; shut the node down (pdtm lifecycle RUN pdtc shutdown) and start pdtm site again")

    def shutdown(self) -> None:
        self.conn.close()
        super().shutdown()


def main(args=None) -> int:
    return run_node(SiteServerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
