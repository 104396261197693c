"""The launcher's drive of the lab's managed nodes (docs/lifecycle-design.md): the bring-up in the lab's order
and the tear-down in the reverse order, by each node's standard lifecycle services.

The node processes run with ``PDTM_LIFECYCLE=external``: each node waits unconfigured.  The launcher (one
:class:`~pdtm_ros.launch.operator.Operator` in its process, with the rig's operator token) then

1. configures every node (the requests sent at once, so the processes configure themselves side by side; the
   answers read in the rig's order: the recorder, the plant, the AC, the PDTC): parameters, the AC's eq. (5),
   buffers, endpoints; a refusal ends the bring-up with the node's reason (:class:`Refused`);
2. activates the recorder (it must hear everything), then the plant (building and hydraulic_actuators, or the
   hardware bridge), then the AC, then the PDTC (or the site server).

After each request it asks the node's ``~/get_state`` until the node is in the goal state (no sleeps); a node
that does not answer within the hang guard (the rig's ``peer_timeout``), or whose process ends meanwhile, ends
the bring-up with one line naming it and its state (:class:`BringUpError`).  An activation starts the node's
start-up checks, which its own spin loop runs (peers matched, the ready handshake: the clock master starts tick
0 once every peer announced itself ready), so activating the plant first never waits for the PDTC.

At the end of a completed test (:func:`tear_down`) every node still there is shut down by its
``~/shutdown`` transition in the reverse order, the recorder last (it closes the bag); whatever is left after
that (the lab device, a node that did not answer) gets the launcher's signals
(:meth:`~pdtm_ros.launch.processes.RigRun.stop_all`), as every run that did not complete does.
"""
from __future__ import annotations

import subprocess

from pdtm_ros.interfaces import LAB_NODES, ros_node_name
from pdtm_ros.launch.operator import NodeMissing, Operator, OperatorError, operator_token
from pdtm_ros.launch.topology import rig_nodes

ACTIVATION_ORDER = ("recorder", "building", "hardware_bridge", "hydraulic_actuators", "actuator_controller",
                    "pdtc", "site_server")  # the lab's: the recorder before any servo loop, the plant, the AC, the PDTC


class Refused(Exception):
    """A node refused a transition of the bring-up (its reason: a user error, exit 2)."""


class BringUpError(RuntimeError):
    """A node did not answer its transition, or its process ended, during the bring-up."""


class LabDrive:
    """The launcher's lifecycle client of the rig ``run`` (a started :class:`~.processes.RigRun`)."""

    def __init__(self, run, timeout: float, interrupted=lambda: False, meanwhile=None):
        self.run, self.interrupted = run, interrupted
        self.nodes = sorted((n for n in rig_nodes(run.ac, run.plant, run.controller) if n in LAB_NODES),
                            key=ACTIVATION_ORDER.index)
        self.token = operator_token(str(run.out))
        self.log = run.lifecycle  # [node, transition, the state it is in after it] in the order they were taken
        self.op = Operator(run.env["ROS_DOMAIN_ID"], timeout)
        self.op.meanwhile = meanwhile  # (the launcher's watcher keeps up while the launcher waits for answers)

    def gone(self, node: str):
        """() -> ``node``'s process ended, or the launcher was told to stop."""
        return lambda: not self.run.process_of(node).alive() or self.interrupted()

    def transition(self, node: str, transition: str, goal: str) -> None:
        """``node`` takes ``transition`` and is in state ``goal`` (its get_state); Refused, BringUpError."""
        self.transitions([node], transition, goal)

    def transitions(self, nodes: list[str], transition: str, goal: str) -> None:
        """Every node of ``nodes`` takes ``transition`` (the requests sent at once: their processes work side
        by side) and is in state ``goal`` (its get_state); the answers are checked in the order of ``nodes``,
        the first refusal raising Refused, a node that did not answer or whose process ended BringUpError."""
        gone = {node: self.gone(node) for node in nodes}
        try:
            answers = self.op.lifecycle_all([(ros_node_name(n), gone[n]) for n in nodes], transition, self.token)
        except (NodeMissing, OperatorError) as exc:
            raise BringUpError(f"{transition} {', '.join(nodes)}: {exc}" + "".join(map(self._ended, nodes))) from None
        for node, (ok, line, state) in zip(nodes, answers):
            self.log.append([node, transition, state if ok else "refused"])
            if not ok:
                raise Refused(line)
            if state == "finalized" and transition == "activate" and self.run.process_of(node).popen.poll() == 0:
                continue  # (a short test that was over before the answer to get_state: the PDTC is done)
            if gone[node]():
                raise BringUpError(f"{transition} {node}: " + ("the launcher was told to stop" if self.interrupted()
                                                               else "its process ended" + self._ended(node)))
            if state != goal:
                raise BringUpError(f"{transition} {node}: {node} is {state}, not {goal}")

    def _ended(self, node: str) -> str:
        p = self.run.process_of(node)
        return "" if p.alive() else f" ({p.describe()} exited with code {p.popen.returncode}; last lines of " \
                                    f"{p.log_path}:\n{p.tail(6)})"

    def bring_up(self) -> None:
        """Configure every node (all at once: each process configures itself), then activate them one by
        one in the lab's order (module doc)."""
        self.transitions(self.nodes, "configure", "inactive")
        for node in self.nodes:
            self.transition(node, "activate", "active")

    def tear_down(self) -> None:
        """Shut every node still there down, in the reverse order (the recorder last), each process's end
        awaited (the launcher's signals then take what is left)."""
        for node in reversed(self.nodes):
            p = self.run.process_of(node)
            if not p.alive():
                continue  # (the PDTC when its test is done; a container that stopped with a sibling)
            try:
                self.op.lifecycle(ros_node_name(node), "shutdown", self.token, self.gone(node))
            except OperatorError:
                continue  # (the launcher's signals stop it)
            self.log.append([node, "shutdown", "finalized"])
            try:
                p.popen.wait(timeout=self.op.timeout)
            except subprocess.TimeoutExpired:
                continue  # (the launcher's signals stop it)

    def close(self) -> None:
        self.op.close()
