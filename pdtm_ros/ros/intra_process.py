"""Direct hand-off between the nodes of one process (``lab_container``, ROS 2 composition).

A container's nodes keep every publisher and subscription they have alone (the ROS graph does not change),
but a message one of them publishes reaches its siblings' subscriptions by a call in this process, not by
DDS: its participant ignores its own endpoints (Fast DDS's ``fastdds.ignore_local_endpoints``, set in the
process's profile by :func:`container_profile`), so DDS carries the message only to the other processes
(the recorder, the AC box, tools), and :class:`LocalDelivery` queues it for the local subscriptions and
runs their callbacks from the spin loop, in publication order, before the next DDS event.  A sibling gets
the bytes that went on the wire (or a fresh copy of the message object), as its DDS subscription would:
the same callbacks with the same data, so the numbers are those of one process per node.  The queue
(not a nested call) keeps a sim-clock lockstep (building -> actuators -> building -> ...) flat.

What it saves per servo tick of a composed plant (``bench/bench_rig.py``): the two local DDS deliveries,
their executor events and takes.  ``PDTM_CONTAINER_DELIVERY=dds`` keeps Fast DDS's intra-process delivery
instead (for comparison).
"""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from collections import deque
from pathlib import Path

from rclpy.serialization import deserialize_message, serialize_message

from pdtm_ros.platform.dds import FASTDDS_NS, profile_text, qualifier, use_derived_profile

DELIVERY_ENV = "PDTM_CONTAINER_DELIVERY"  # "handoff" (default) or "dds" (Fast DDS intra-process delivery)
IGNORE_LOCAL = "fastdds.ignore_local_endpoints"


def handoff_wanted() -> bool:
    value = os.environ.get(DELIVERY_ENV, "handoff")
    if value not in ("handoff", "dds"):
        raise ValueError(f"{DELIVERY_ENV}={value!r}: use handoff (the default) or dds")
    return value == "handoff"


def container_profile(profile: str | None) -> str:
    """The Fast DDS XML profile ``profile`` (a file's text, or None for none) with the default participant
    profile's ``fastdds.ignore_local_endpoints`` set: this process's writers do not match its own readers."""
    root = ET.fromstring(profile) if profile else ET.Element(f"{{{FASTDDS_NS}}}dds")
    tag = qualifier(root)

    def child(parent: ET.Element, name: str) -> ET.Element:
        """``parent``'s element ``name``, made if it has none."""
        found = parent.find(tag(name))
        return found if found is not None else ET.SubElement(parent, tag(name))

    profiles = child(root, "profiles")
    part = next((p for p in profiles.findall(tag("participant")) if p.get("is_default_profile") == "true"), None)
    if part is None:
        part = ET.SubElement(profiles, tag("participant"), profile_name="pdtm_container", is_default_profile="true")
    props = child(child(child(part, "rtps"), "propertiesPolicy"), "properties")
    prop = ET.SubElement(props, tag("property"))
    ET.SubElement(prop, tag("name")).text = IGNORE_LOCAL
    ET.SubElement(prop, tag("value")).text = "true"
    return profile_text(root)


def container_profile_prefix(pid: int) -> str:
    """File name prefix of the profile a container with process id ``pid`` writes to the temporary directory
    (and removes once its participant has read it)."""
    return f"pdtm-container-{pid}-"


def use_container_profile(env: dict, pid: int) -> Path:
    """Point ``env``'s profile variables at the container's profile (the one ``env`` names, if any, with local
    endpoints ignored), a temporary file for the container with process id ``pid`` (the caller removes it)."""
    return use_derived_profile(env, container_profile, container_profile_prefix(pid))


class LocalDelivery:
    """The executor of a container, with the direct hand-off: ``spin_once`` first runs the callbacks of
    the messages the nodes handed each other, then one DDS event (none to wait for if it ran any)."""

    def __init__(self, executor):
        self.executor = executor
        self.queue: deque = deque()
        self.gone: set[int] = set()  # ids of the subscriptions of nodes removed
        self.handed = 0

    def add_node(self, node) -> None:
        self.executor.add_node(node)

    @staticmethod
    def readers(node) -> list:
        """``node``'s subscriptions and its polled readers (publishing.PolledReader, which the executor never sees)."""
        return [*node.subscriptions, *getattr(node, "polled_readers", ())]

    def remove_node(self, node) -> None:
        self.gone.update(id(sub) for sub in self.readers(node))
        self.executor.remove_node(node)

    def link(self, nodes) -> None:
        """Every publisher of ``nodes`` with subscriptions of ``nodes`` on its topic hands its messages to
        them; its ``local_readers`` lists them (DDS's matched count no longer includes them)."""
        readers: dict[str, list] = {}
        for node in nodes:
            for sub in self.readers(node):
                readers.setdefault(sub.topic_name, []).append(sub)
        for node in nodes:
            for pub in node.publishers:
                local = readers.get(pub.topic_name)
                if local:
                    pub.local_readers = list(local)
                    pub.publish = self._handing(pub, pub.local_readers)

    def _handing(self, pub, subs):
        """``pub``'s publish, handing each message to ``subs`` too; a lifecycle publisher (the plant's servo
        streams) that is not enabled hands nothing, as it publishes nothing."""
        queue, publish = self.queue, pub.publish

        def publish_and_hand(msg) -> None:
            if not getattr(pub, "is_activated", True):  # (rclpy's own publishers have no lifecycle)
                return
            publish(msg)
            for sub in subs:
                queue.append((sub, msg))
        return publish_and_hand

    def deliver(self) -> bool:
        """Run the callbacks of every message handed off (and of those they hand off); True if any ran."""
        ran = False
        queue = self.queue
        while queue:
            sub, msg = queue.popleft()
            if id(sub) in self.gone:
                continue
            if sub.raw:
                data = msg if isinstance(msg, (bytes, bytearray)) else serialize_message(msg)
            else:
                data = deserialize_message(msg if isinstance(msg, (bytes, bytearray)) else serialize_message(msg),
                                           sub.msg_type)
            self.handed += 1
            ran = True
            sub.callback(data)
        return ran

    def spin_once(self, timeout_sec: float) -> None:
        if self.deliver():
            timeout_sec = 0.0
        self.executor.spin_once(timeout_sec=timeout_sec)
        self.deliver()
