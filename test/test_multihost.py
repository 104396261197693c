"""Multi-host rig: the PDTC in one network namespace, the lab (AC, actuators, building, recorder) in
another, DDS between them over the veth pair that joins them, nothing else.

The namespaces are made by the test (``ip netns``, root only; skipped with the reason otherwise) and
removed in the fixture's finalizer.  They have no route out (only their /24 link), so nothing can
leave them; the test also sniffs the veth and checks that every datagram on it is UDP unicast between
the two addresses (no multicast, no broadcast but ARP), that the servo data did go over it (no shared
memory between the namespaces), and that no socket of the rig is bound to another address.
"""
import json
import os
import random
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import pytest

from conftest import CONFIG, ROOT, SHORT, pdtm, project_processes
from pdtm_ros.io.bag import bag_metadata, custom_data, read_messages
from pdtm_ros.params.config import ConfigError
from pdtm_ros.records.history import history_from_bag
from pdtm_ros.launch.multihost import (create_host_pair, delete_hosts, enter_netns, netns_pids, parse_hosts,
                                profile_summary, profile_xml)
from pdtm_ros.launch.rig import rig_nodes

ADDR = ("10.231.0.1", "10.231.0.2")


# -- no root needed ---------------------------------------------------------------------------------

def test_profile_is_unicast_only_on_the_own_address():
    prof = profile_summary(profile_xml("10.231.0.1", ["10.231.0.2"]))
    assert prof["builtin_transports"] is False  # no default UDP on every interface, no SHM
    assert [t["type"] for t in prof["transports"].values()] == ["UDPv4"]
    assert [t["whitelist"] for t in prof["transports"].values()] == [["10.231.0.1"]]
    assert prof["user_transports"] == list(prof["transports"])
    assert prof["metatraffic_multicast"] == [] and prof["default_multicast"] == []
    # an explicit unicast locator: Fast DDS adds its default multicast locator only when both are empty
    assert prof["metatraffic_unicast"] == ["10.231.0.1"] and prof["default_unicast"] == ["10.231.0.1"]
    assert prof["initial_peers"] == ["10.231.0.2", "10.231.0.1"]
    shm = profile_summary(profile_xml("10.0.0.1", ["10.0.0.2"], shm=True))
    assert sorted(t["type"] for t in shm["transports"].values()) == ["SHM", "UDPv4"]


def test_cli_writes_the_profile_and_rejects_a_bad_address(tmp_path):
    out = tmp_path / "host.xml"
    pdtm("dds-profile", "--address", "192.168.7.10", "--peer", "192.168.7.11", "--out", out, check=True)
    assert profile_summary(out.read_text())["initial_peers"] == ["192.168.7.11", "192.168.7.10"]
    proc = pdtm("dds-profile", "--address", "192.168.7.10", "--peer", "lab-pc")
    assert proc.returncode == 2 and proc.stderr.startswith("pdtm: error: peer address 'lab-pc'"), proc.stderr


@pytest.mark.parametrize("specs,needle", [
    (["pdtc=a"], "have no host"),
    (["pdtc=a", "lab=b", "building=c"], "placed twice"),
    (["pdtc=a", "lab=b", "plotter=c"], "not a node of this rig"),
    (["pdtc", "lab=b"], "write NODE=NETNS"),
])
def test_bad_placements_are_refused(specs, needle):
    with pytest.raises(ConfigError, match=needle):
        parse_hosts(specs, rig_nodes("realistic"))


def test_rig_with_a_missing_namespace_never_starts(tmp_path, ros_env):
    out = tmp_path / "never"
    proc = pdtm("rig", CONFIG, "--duration", SHORT, "--out", out, "--quiet", "--host", "pdtc=pdtm_no_such_ns_a",
                "--host", "lab=pdtm_no_such_ns_b", env=ros_env, timeout=60)
    assert proc.returncode == 2 and proc.stderr.startswith("pdtm: error: --host"), proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_lab_group_places_the_ideal_rig_too():
    assert parse_hosts(["pdtc=a", "lab=b"], rig_nodes("ideal")) == {"pdtc": "a", "recorder": "b", "building": "b"}


# -- two namespaces ---------------------------------------------------------------------------------

@dataclass
class Hosts:
    pdtc: str
    lab: str
    addresses: tuple = ADDR


@pytest.fixture
def two_hosts():
    """Two fresh network namespaces joined by a veth pair (10.231.0.1/24, 10.231.0.2/24)."""
    if os.geteuid() != 0:
        pytest.skip("multi-host test needs root: it creates network namespaces (ip netns) and a veth pair")
    if shutil.which("ip") is None:
        pytest.skip("multi-host test needs iproute2's `ip` to create network namespaces")
    tag = f"{os.getpid() % 100000}{random.randrange(16 ** 3):03x}"
    names = (f"pdtm{tag}a", f"pdtm{tag}b")
    try:
        create_host_pair(names, ADDR)
    except (OSError, subprocess.TimeoutExpired) as exc:
        pytest.skip(f"cannot create network namespaces here: {exc}")
    try:
        yield Hosts(*names)
    finally:
        for ns in names:  # whatever still runs in them was started by this test
            for pid in netns_pids(ns):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        delete_hosts(names)


@dataclass
class Sniffer:
    """Every frame on the veth, seen from inside one namespace (AF_PACKET socket of a thread that
    entered it): UDP datagrams and their payload bytes by (src, dst, dst port), the rest by kind."""

    netns: str
    ifname: str = "veth0"
    udp: Counter = field(default_factory=Counter)
    udp_bytes: Counter = field(default_factory=Counter)
    other: Counter = field(default_factory=Counter)

    def __post_init__(self):
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        assert self._ready.wait(10), "sniffer did not start"

    def _run(self):
        enter_netns(self.netns)
        sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.ntohs(0x0003))
        sock.bind((self.ifname, 0))
        sock.settimeout(0.1)
        self._ready.set()
        while not self._stop.is_set():
            try:
                frame = sock.recv(65535)
            except socket.timeout:
                continue
            ethertype = frame[12:14]
            if ethertype != b"\x08\x00":
                self.other[("ethertype", ethertype.hex())] += 1
                continue
            ip = frame[14:]
            src, dst = socket.inet_ntoa(ip[12:16]), socket.inet_ntoa(ip[16:20])
            ihl = (ip[0] & 15) * 4
            if ip[9] != 17:
                icmp_type = ip[ihl] if ip[9] == 1 else None
                self.other[("ip proto", ip[9], icmp_type, src, dst)] += 1
                continue
            if struct.unpack("!H", ip[6:8])[0] & 0x1FFF:  # a later fragment of a large datagram: no UDP header
                self.udp[(src, dst, "fragment")] += 1
                self.udp_bytes[(src, dst, "fragment")] += len(ip) - ihl
                continue
            dport = struct.unpack("!H", ip[ihl + 2:ihl + 4])[0]
            self.udp[(src, dst, dport)] += 1
            self.udp_bytes[(src, dst, dport)] += len(ip) - ihl - 8
        sock.close()

    def stop(self):
        self._stop.set()
        self._thread.join(10)


def _bound_sockets(netns: str) -> set[str]:
    """local address:port of every UDP socket open in the namespace."""
    out = subprocess.run(["ip", "netns", "exec", netns, "ss", "-uanH"], capture_output=True, text=True, timeout=20)
    return {line.split()[3] for line in out.stdout.splitlines() if line.strip()}


def _start_rig(tmp_path, env, hosts, name, duration=SHORT, clock="sim", host_shm=False):
    out = tmp_path / name
    cmd = [sys.executable, "-m", "pdtm_ros.cli", "rig", str(CONFIG), "--duration", duration, "--clock", clock,
           "--out", str(out), "--quiet", "--timeout", "400",
           "--host", f"pdtc={hosts.pdtc}", "--host", f"lab={hosts.lab}"] + (["--host-shm"] if host_shm else [])
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True), out


@pytest.mark.parametrize("host_shm", [False, True], ids=["udp-only", "shm-within-each-host"])
def test_two_host_sim_rig_equals_single_host(tmp_path, ros_env, two_hosts, reference, host_shm):
    """With --host-shm the nodes of one host share memory; Fast DDS must still not use it across the
    namespaces (its host id differs), so the data checks on the veth are the same."""
    # nothing can leave the namespaces: lo and the veth only, one link route, no default route
    for ns, addr in zip((two_hosts.pdtc, two_hosts.lab), ADDR):
        links = subprocess.run(["ip", "-n", ns, "-o", "link"], capture_output=True, text=True).stdout
        assert sorted(line.split(":")[1].strip().split("@")[0] for line in links.splitlines()) == ["lo", "veth0"]
        routes = subprocess.run(["ip", "-n", ns, "-4", "route"], capture_output=True, text=True).stdout.split("\n")
        assert [r.split()[0] for r in routes if r.strip()] == ["10.231.0.0/24"], routes

    sniffer = Sniffer(two_hosts.pdtc)
    sockets: dict[str, set[str]] = {two_hosts.pdtc: set(), two_hosts.lab: set()}
    proc, out = _start_rig(tmp_path, ros_env, two_hosts, "two-host", host_shm=host_shm)
    try:
        while proc.poll() is None:
            for ns in sockets:
                sockets[ns] |= _bound_sockets(ns)
            time.sleep(0.5)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        sniffer.stop()
    assert proc.returncode == 0, stdout + stderr

    # the result: equal, per step, to the single-host rig, which is bit-identical to `pdtm simulate`
    # (test_rig.py checks that); the reference run stands in for it here
    ref, ref_result, _ = reference(SHORT, "realistic")
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "completed" and result["bag_status"] == "completed"
    assert json.loads(result["dropped_messages"]) == {}
    hist = history_from_bag(out / "bag", 2, 1024.0)
    assert len(hist.d) == ref_result["steps"] + 1
    for key in ("d", "v", "a", "d_cmd", "x_meas", "f_meas", "x_true", "r_true", "t", "ag"):
        scale = max(np.abs(ref[key]).max(), 1e-300)
        assert np.abs(getattr(hist, key) - ref[key]).max() <= 1e-9 * scale, key
    assert result["peak_displacement"] == pytest.approx(ref_result["peak_displacement"], rel=1e-9)

    # placement as asked; the lab's recorder has every PDTC topic
    hosts = result["hosts"]
    assert hosts[two_hosts.pdtc]["nodes"] == ["pdtc"] and hosts[two_hosts.pdtc]["address"] == ADDR[0]
    assert sorted(hosts[two_hosts.lab]["nodes"]) == sorted(set(rig_nodes("realistic")) - {"pdtc"})
    counts = {t["topic_metadata"]["name"]: t["message_count"]
              for t in bag_metadata(out / "bag")["topics_with_message_count"]}
    steps = ref_result["steps"]
    assert counts["/pdtc/state"] == steps + 1 and counts["/pdtc/command"] == steps
    assert counts["/pdtc/status"] >= 2 and counts["/pdtm/test_parameters"] == 1
    for ns, addr in zip((two_hosts.pdtc, two_hosts.lab), ADDR):
        prof = profile_summary((out / "dds" / f"{ns}.xml").read_text())
        assert prof["metatraffic_multicast"] == [] and not prof["builtin_transports"]
        kinds = {t["type"]: t["whitelist"] for t in prof["transports"].values()}
        assert kinds == ({"UDPv4": [addr], "SHM": []} if host_shm else {"UDPv4": [addr]})

    # on the wire: UDP unicast between the two addresses only; besides, ARP, and the ICMP "port
    # unreachable" answers to discovery probes of participant ports nobody holds
    assert sniffer.udp, "no datagram crossed the veth"
    assert {(s, d) for s, d, _ in sniffer.udp} <= {ADDR, ADDR[::-1]}, sniffer.udp.keys()
    allowed = {("ethertype", "0806")} | {("ip proto", 1, 3, *pair) for pair in (ADDR, ADDR[::-1])}
    assert set(sniffer.other) <= allowed, sniffer.other
    # the PDTC read every verdict of the AC over UDP (sim clock: each step's end sample, the PDTC reads no
    # DAQ): at least that many bytes went from the lab to the PDTC participant's user-data port (RTPS:
    # 7400 + 250 domain + 11 + 2 id; the PDTC is participant 0 of its host), not counting discovery
    # traffic (which goes to the even, metatraffic ports)
    pdtc_data_port = 7400 + 250 * int(ros_env["ROS_DOMAIN_ID"]) + 11
    verdicts = [raw for _t, _ts, raw in read_messages(out / "bag", ["/pdtm/interlock"])]
    assert len(verdicts) >= 2 * steps  # (a verdict per step end, a note per accepted command)
    assert sniffer.udp_bytes[(*ADDR[::-1], pdtc_data_port)] >= sum(map(len, verdicts))
    assert sniffer.udp[(*ADDR[::-1], pdtc_data_port)] >= len(verdicts) / 2  # a few per datagram at most
    # ... and its states to the lab's user-data ports (the recorder's among them)
    lab_data_ports = {pdtc_data_port + 2 * i for i in range(32)}
    state = next(raw for _t, _ts, raw in read_messages(out / "bag", ["/pdtc/state"]))
    to_lab = sum(n for (src, _dst, port), n in sniffer.udp_bytes.items() if src == ADDR[0] and port in lab_data_ports)
    assert to_lab >= counts["/pdtc/state"] * len(state)
    # every socket of the rig is bound to its host's own address: none on 0.0.0.0, 127.0.0.1 or multicast
    for ns, addr in zip((two_hosts.pdtc, two_hosts.lab), ADDR):
        assert sockets[ns] and {s.rsplit(":", 1)[0] for s in sockets[ns]} == {addr}, sockets[ns]

    # every node ended with the launcher; nothing is left in the namespaces
    assert project_processes(str(out)) == []
    assert netns_pids(two_hosts.pdtc) == [] and netns_pids(two_hosts.lab) == []


def test_killed_launcher_takes_the_namespaced_nodes_with_it(tmp_path, ros_env, two_hosts):
    """PR_SET_PDEATHSIG is set before ``ip netns exec``, which execs the node (same process)."""
    proc, out = _start_rig(tmp_path, ros_env, two_hosts, "killed", duration="20")
    try:
        log = out / "logs" / "building.log"
        deadline = time.monotonic() + 240
        while not (log.exists() and "tick 0" in log.read_text(errors="replace")):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the rig did not start its test in time"
            time.sleep(0.2)
        assert sorted(netns_pids(two_hosts.pdtc) + netns_pids(two_hosts.lab)) != []
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 30
        while netns_pids(two_hosts.pdtc) + netns_pids(two_hosts.lab) and time.monotonic() < deadline:
            time.sleep(0.2)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert netns_pids(two_hosts.pdtc) == [] and netns_pids(two_hosts.lab) == []
    assert project_processes(str(out)) == []
    # the recorder got SIGTERM from the kernel and closed its bag as what it is
    assert custom_data(out / "bag")["pdtm.status"] == "aborted"
