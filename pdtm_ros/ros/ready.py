"""The ready handshake, the clock master's side: tick 0 only once every peer has said it is ready.

Every node announces itself on ``/pdtm/ready`` (latched) when its own readers and writers are matched
(:meth:`~pdtm_ros.ros.lab_node.LabNode.announce_ready`); the node that starts the lab's clock (the
building, or the hardware bridge in its place) waits for the names it needs.
"""
from __future__ import annotations

from std_msgs.msg import String

from pdtm_ros.interfaces import T_READY

from pdtm_ros.ros.qos import LATCHED_QOS


class ReadyPeers:
    """The names heard on /pdtm/ready by ``node`` (a LabNode)."""

    def __init__(self, node):
        self.node = node
        self.seen: set[str] = set()
        node.create_subscription(String, T_READY, lambda m: self.seen.add(m.data), LATCHED_QOS)

    def wait(self, peers: set[str], timeout: float):
        """Steps of the clock master's activation until every node in ``peers`` is ready (PeerError after
        ``timeout`` s, naming those missing)."""
        yield from self.node.wait_until(lambda: peers <= self.seen, timeout,
                             lambda: f"nodes not ready: {', '.join(sorted(peers - self.seen))}")
