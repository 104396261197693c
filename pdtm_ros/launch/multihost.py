"""Multi-host rigs: the PDTC on one host, the lab (AC, actuators, building, recorder) on another.

A *host* is a machine or, on one machine, a Linux network namespace (``ip netns``).  Between hosts
DDS runs over UDPv4 unicast only, to a fixed list of peer addresses: the Fast DDS profile written by
:func:`profile_xml` binds UDP to the host's own address (interface white list), lists the peers and
the host itself as initial peers, opens no multicast locator (an explicit metatraffic unicast
locator keeps Fast DDS from adding its default 239.255.0.1 one) and turns the builtin transports
off, so no shared memory either: within one kernel SHM would silently join namespaces that the
network keeps apart.

rmw_fastrtps (Jazzy) must be told to leave such a profile alone: ``ROS_AUTOMATIC_DISCOVERY_RANGE=
SYSTEM_DEFAULT``.  The other settings change it: ``SUBNET`` appends 239.255.0.1 to the initial
peers as soon as there are any (multicast announcements), ``LOCALHOST`` adds a shared-memory and an
unrestricted UDPv4 transport, ``OFF`` allows one participant only (no discovery at all); and
``ROS_STATIC_PEERS`` is read only with ``SUBNET`` or ``LOCALHOST``, so the peers live in the profile.
docs/multihost.md has the measurements.

``pdtm rig --host pdtc=NS_A --host lab=NS_B`` starts each node under ``ip netns exec NS`` with the
profile of its namespace (written into the run's ``dds/`` directory); ``pdtm dds-profile`` writes
the same profile for two real machines.
"""
from __future__ import annotations

import ctypes
import ipaddress
import os
import subprocess
import threading
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

from pdtm_ros.platform.dds import FASTDDS_NS, PROFILE_VARS
from pdtm_ros.params.config import ConfigError

# Node groups a --host option may name besides single nodes.
GROUPS = {"lab": ("actuator_controller", "hydraulic_actuators", "building", "recorder")}
# participant ids probed on each initial peer (ports 7410 + 250 d + 2 i): a host runs up to ~6
MAX_PEERS = 32
# UDP socket buffers (bytes; the kernel caps them at net.core.rmem_max / wmem_max): a reader that
# stalls (the recorder, niced, on a busy machine) must not overflow its socket at servo rate.
SOCKET_BUFFER = 4 * 1024 * 1024
# Reliable writers' heartbeat period (s): a datagram lost on the wire (socket overflow) is repaired
# one heartbeat later; Fast DDS's default of 3 s would stall the lockstep, or lose the last steps of
# a writer that exits (the PDTC), for that long.
HEARTBEAT_PERIOD = 0.05
# Reliable writers ignore a reader's NACK of a sample sent less than this long ago (s; Fast DDS's default 0):
# with 0, every sample sent to a reliable reader wakes the participant's event thread (see
# pdtm_ros/fastdds_localhost.xml, which sets the same).
NACK_SUPPRESSION = 0.01
# Period (s) of each participant's announcement of itself (Fast DDS's default 3 s): a participant that joins
# learns of the others only from theirs (see pdtm_ros/fastdds_localhost.xml, which sets the same).
LEASE_ANNOUNCEMENT = 0.25


def _ipv4(text: str, what: str) -> str:
    try:
        return str(ipaddress.IPv4Address(text))
    except ValueError:
        raise ConfigError(f"{what} {text!r} is not an IPv4 address; give one such as 10.0.0.2") from None


def profile_xml(address: str, peers: list[str], shm: bool = False, max_peers: int = MAX_PEERS) -> str:
    """Fast DDS XML profile (default participant profile) of a host with IPv4 ``address`` whose
    participants discover those at ``peers`` (the other hosts; ``address`` itself is added, for the
    host's own processes) by unicast only.  ``shm`` adds shared memory between this host's own
    processes (Fast DDS offers it only to participants with its own host id, see :func:`plan_hosts`)."""
    address = _ipv4(address, "own address")
    peer_list = list(dict.fromkeys([_ipv4(p, "peer address") for p in peers] + [address]))
    root = ET.Element("dds", {"xmlns": FASTDDS_NS})
    profiles = ET.SubElement(root, "profiles")
    descs = ET.SubElement(profiles, "transport_descriptors")
    udp = ET.SubElement(descs, "transport_descriptor")
    ET.SubElement(udp, "transport_id").text = "pdtm_udp_host"
    ET.SubElement(udp, "type").text = "UDPv4"
    ET.SubElement(udp, "maxInitialPeersRange").text = str(max_peers)
    ET.SubElement(udp, "sendBufferSize").text = str(SOCKET_BUFFER)
    ET.SubElement(udp, "receiveBufferSize").text = str(SOCKET_BUFFER)
    ET.SubElement(ET.SubElement(udp, "interfaceWhiteList"), "address").text = address
    transports = ["pdtm_udp_host"]
    if shm:
        desc = ET.SubElement(descs, "transport_descriptor")
        ET.SubElement(desc, "transport_id").text = "pdtm_shm_host"
        ET.SubElement(desc, "type").text = "SHM"
        transports.insert(0, "pdtm_shm_host")
    part = ET.SubElement(profiles, "participant", profile_name="pdtm_multihost", is_default_profile="true")
    rtps = ET.SubElement(part, "rtps")
    builtin = ET.SubElement(rtps, "builtin")
    announce = ET.SubElement(ET.SubElement(builtin, "discovery_config"), "leaseAnnouncement")
    ET.SubElement(announce, "sec").text = "0"
    ET.SubElement(announce, "nanosec").text = str(int(round(LEASE_ANNOUNCEMENT * 1e9)))

    def locators(parent: ET.Element, tag: str, addrs: list[str]) -> None:
        lst = ET.SubElement(parent, tag)
        for a in addrs:
            ET.SubElement(ET.SubElement(ET.SubElement(lst, "locator"), "udpv4"), "address").text = a

    # port 0 = the RTPS well-known port of the participant (7410 + 250 d + 2 i, 7411 + ... for user data)
    locators(builtin, "metatrafficUnicastLocatorList", [address])
    locators(builtin, "initialPeersList", peer_list)
    locators(rtps, "defaultUnicastLocatorList", [address])
    user = ET.SubElement(rtps, "userTransports")
    for t in transports:
        ET.SubElement(user, "transport_id").text = t
    ET.SubElement(rtps, "useBuiltinTransports").text = "false"
    writer = ET.SubElement(profiles, "data_writer", profile_name="pdtm_multihost_writer", is_default_profile="true")
    times = ET.SubElement(writer, "times")
    for tag, seconds in (("heartbeatPeriod", HEARTBEAT_PERIOD), ("nackSupressionDuration", NACK_SUPPRESSION)):
        period = ET.SubElement(times, tag)
        ET.SubElement(period, "sec").text = "0"
        ET.SubElement(period, "nanosec").text = str(int(round(seconds * 1e9)))
    ET.indent(root)
    head = ("<?xml version=\"1.0\" encoding=\"UTF-8\" ?>\n"
            f"<!-- pdtm_ros multi-host Fast DDS profile of host {address}: UDPv4 unicast on {address} "
            f"only, initial peers {', '.join(peer_list)}, no multicast, "
            f"{'shared memory within this host' if shm else 'no shared memory'}. -->\n")
    return head + ET.tostring(root, encoding="unicode") + "\n"


def write_profile(path: Path, address: str, peers: list[str], shm: bool = False) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(profile_xml(address, peers, shm=shm))
    return path


def profile_summary(xml_text: str) -> dict:
    """What a Fast DDS profile opens: transports (type, white list), builtin transports on or off,
    and the metatraffic unicast / multicast, default unicast / multicast and initial-peer addresses
    of its default participant profile."""
    root = ET.fromstring(xml_text)
    for el in root.iter():
        el.tag = el.tag.rpartition("}")[2]  # with or without the Fast DDS XML namespace

    def addrs(node, tag):
        lst = node.find(tag) if node is not None else None
        return [] if lst is None else [a.text for a in lst.iter("address")]

    transports = {d.findtext("transport_id"): {"type": d.findtext("type"), "whitelist": addrs(d, "interfaceWhiteList")}
                  for d in root.iter("transport_descriptor")}
    part = next(p for p in root.iter("participant") if p.get("is_default_profile") == "true")
    rtps = part.find("rtps")
    builtin = rtps.find("builtin")
    return {
        "transports": transports,
        "user_transports": [t.text for t in rtps.iter("transport_id")],
        "builtin_transports": rtps.findtext("useBuiltinTransports", "true").strip().lower() != "false",
        "metatraffic_unicast": addrs(builtin, "metatrafficUnicastLocatorList"),
        "metatraffic_multicast": addrs(builtin, "metatrafficMulticastLocatorList"),
        "initial_peers": addrs(builtin, "initialPeersList"),
        "default_unicast": addrs(rtps, "defaultUnicastLocatorList"),
        "default_multicast": addrs(rtps, "defaultMulticastLocatorList"),
    }


# -- network namespaces -----------------------------------------------------------------------------

@dataclass
class Host:
    """One host of a multi-host rig: a network namespace, its IPv4 address, its nodes, its profile."""

    netns: str
    address: str
    nodes: list[str] = field(default_factory=list)
    profile: Path | None = None

    def command(self, cmd: list[str]) -> list[str]:
        """``cmd`` run inside the namespace (``ip netns exec`` execs it: same pid, same parent)."""
        return ["ip", "netns", "exec", self.netns, *cmd]

    def env(self, base: dict) -> dict:
        """Environment of this host's processes: its profile, which rmw_fastrtps must leave as it is."""
        env = dict(base)
        env.update({v: str(self.profile) for v in PROFILE_VARS})
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"
        env.pop("ROS_STATIC_PEERS", None)  # read with SUBNET / LOCALHOST only; the peers are in the profile
        return env


def netns_address(netns: str) -> str:
    """The (first) global IPv4 address of network namespace ``netns``."""
    try:
        out = subprocess.run(["ip", "-n", netns, "-4", "-o", "addr", "show", "scope", "global"],
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise ConfigError(f"--host: cannot run `ip` ({exc}); multi-host rigs need iproute2 and root") from None
    if out.returncode != 0:
        msg = (out.stderr.strip().splitlines() or ["failed"])[-1]
        raise ConfigError(f"--host: network namespace {netns!r}: {msg}; create it first (ip netns add, as root)")
    for line in out.stdout.splitlines():
        parts = line.split()
        if "inet" in parts:
            return parts[parts.index("inet") + 1].split("/")[0]
    raise ConfigError(f"--host: network namespace {netns!r} has no IPv4 address; give it one (ip -n {netns} addr add)")


def parse_hosts(specs: list[str], nodes: list[str]) -> dict[str, str]:
    """``["pdtc=NS_A", "lab=NS_B"]`` -> {node: netns} for every node of the rig (error if one is left out,
    named twice or unknown)."""
    place: dict[str, str] = {}
    for spec in specs:
        name, sep, ns = spec.partition("=")
        if not sep or not name or not ns:
            raise ConfigError(f"--host {spec!r}: write NODE=NETNS (e.g. pdtc=lab_a, lab=lab_b)")
        members = GROUPS.get(name, (name,))
        for node in members:
            if node not in nodes:
                if name in GROUPS:
                    continue  # a group member this rig does not run (ideal AC)
                raise ConfigError(f"--host {spec!r}: {name!r} is not a node of this rig "
                                  f"(nodes: {', '.join(nodes)}; group: lab)")
            if node in place:
                raise ConfigError(f"--host: node {node!r} placed twice ({place[node]} and {ns})")
            place[node] = ns
    missing = [n for n in nodes if n not in place]
    if missing:
        raise ConfigError(f"--host: nodes {', '.join(missing)} have no host; place every node "
                          "(e.g. --host pdtc=NS_A --host lab=NS_B)")
    return place


def plan_hosts(specs: list[str], nodes: list[str], profile_dir: Path, shm: bool = False) -> dict[str, Host]:
    """{netns: Host} for a rig placed by ``specs``; writes each host's profile into ``profile_dir``.
    ``shm``: shared memory between the nodes of one host as well (Fast DDS offers it only to
    participants with its own host id, a hash of the host name and IPv4 addresses: the namespaces'
    differ, and test_multihost checks that the servo data still crosses the veth)."""
    place = parse_hosts(specs, nodes)
    if os.geteuid() != 0:
        raise ConfigError("--host: nodes in network namespaces are started with `ip netns exec`, which needs "
                          "root; run pdtm rig as root, or start each host's nodes there (docs/multihost.md)")
    hosts: dict[str, Host] = {}
    for node, ns in place.items():
        if ns not in hosts:
            hosts[ns] = Host(ns, netns_address(ns))
        hosts[ns].nodes.append(node)
    addresses = [h.address for h in hosts.values()]
    if len(set(addresses)) != len(addresses):
        raise ConfigError(f"--host: two namespaces share an address ({', '.join(addresses)}); give each its own")
    for h in hosts.values():
        h.profile = write_profile(profile_dir / f"{h.netns}.xml", h.address, addresses, shm=shm)
    return hosts


CLONE_NEWNET = 0x40000000


def enter_netns(netns: str) -> None:
    """Move the *calling thread* into network namespace ``netns`` (setns(2)): sockets it opens from
    now on, and threads it starts, belong to that namespace; the rest of the process stays where it is."""
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    fd = os.open(f"/var/run/netns/{netns}", os.O_RDONLY)
    try:
        if libc.setns(fd, CLONE_NEWNET) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"setns into network namespace {netns}: {os.strerror(err)}")
    finally:
        os.close(fd)


class NetnsWatcher:
    """The launcher's watcher (a ROS node) made by ``make()`` inside network namespace ``netns``: it
    lives in a thread of its own that entered the namespace, so its DDS sockets are there, while the
    launcher itself (and the ``ip netns exec`` children it forks) stays where it is.  The thread spins
    the watcher; its attributes (status, step, steps, reports, ...) read through."""

    def __init__(self, make, netns: str):
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._inner = None
        self._thread = threading.Thread(target=self._run, args=(make, netns), name=f"watcher@{netns}",
                                        daemon=True)
        self._thread.start()
        self._ready.wait()
        if self._error is not None:
            raise self._error

    def _run(self, make, netns: str) -> None:
        try:
            enter_netns(netns)
            self._inner = make()
        except BaseException as exc:  # handed to the launcher's thread
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        while not self._stop.is_set():
            self._inner.spin(0.05)
        self._inner.close()

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def spin(self, seconds: float) -> None:
        time.sleep(seconds)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10.0)


# -- two hosts on one machine (tests, benchmarks, rehearsals) -------------------------------------

def _ip(*args: str) -> None:
    out = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)
    if out.returncode != 0:
        raise OSError(f"ip {' '.join(args)}: {out.stderr.strip() or 'failed'}")


def create_host_pair(names: tuple[str, str], addresses: tuple[str, str] = ("10.231.0.1", "10.231.0.2"),
                     prefix: int = 24, ifname: str = "veth0") -> None:
    """Two network namespaces joined by a veth pair, nothing else: each has ``lo`` and ``ifname`` with its
    address, and the one route of that /``prefix`` link, so no datagram can leave them.  IPv6 is off
    (no link-local multicast of the kernel's own).  Needs root; raises OSError (after removing what it
    made) if a step fails.  Remove them with :func:`delete_hosts`."""
    made: list[str] = []
    try:
        for ns in names:
            _ip("netns", "add", ns)
            made.append(ns)
            for conf in ("all", "default"):
                _ip("netns", "exec", ns, "sh", "-c", f"echo 1 > /proc/sys/net/ipv6/conf/{conf}/disable_ipv6")
        _ip("link", "add", ifname, "netns", names[0], "type", "veth", "peer", "name", ifname, "netns", names[1])
        for ns, addr in zip(names, addresses):
            _ip("-n", ns, "addr", "add", f"{addr}/{prefix}", "dev", ifname)
            _ip("-n", ns, "link", "set", ifname, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        for ns in names:
            _wait_until_up(ns, ifname)
    except (OSError, subprocess.TimeoutExpired):
        delete_hosts(made)
        raise


def _wait_until_up(netns: str, ifname: str, timeout: float = 10.0) -> None:
    """Block until ``ifname`` in ``netns`` is operationally up.  The kernel brings a veth's carrier up
    after ``ip link set up`` returns, at its next link-watch event (up to a second later on a busy
    machine); a Fast DDS participant started before that filters the interface out of its whitelist and
    has no locator on it.  OSError if it is not up in ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        out = subprocess.run(["ip", "-n", netns, "-o", "link", "show", ifname], capture_output=True, text=True,
                             timeout=20)
        if " state UP " in out.stdout:
            return
        if time.monotonic() > deadline:
            raise OSError(f"{ifname} in network namespace {netns} is not up after {timeout:g} s: {out.stdout.strip()}")
        time.sleep(0.02)


def netns_pids(netns: str) -> list[int]:
    out = subprocess.run(["ip", "netns", "pids", netns], capture_output=True, text=True, timeout=20)
    return [int(p) for p in out.stdout.split()]


def delete_hosts(names) -> None:
    """Delete network namespaces made by :func:`create_host_pair` (their veth ends go with them)."""
    for ns in names:
        subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=20)
