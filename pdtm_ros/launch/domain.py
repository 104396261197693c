"""The rig's DDS domain: a ROS_DOMAIN_ID no other participant of this machine uses, leased for the launcher's
life (an flock), and the environment of the rig's processes (DDS on localhost)."""
from __future__ import annotations

import fcntl
import os
import random
import socket
import tempfile
from pathlib import Path

from pdtm_ros.io.files import write_text_atomic
from pdtm_ros.params.config import ConfigError


def domain_in_use(domain: int) -> bool:
    """True if some DDS participant of this machine already holds ``domain``'s first discovery port."""
    port = 7400 + 250 * domain + 10  # RTPS well-known unicast metatraffic port of participant 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return True
    return False


_DOMAIN_LOCKS: dict[int, object] = {}


def free_domain(rng: random.Random | None = None) -> int:
    """A ROS_DOMAIN_ID (1..100) that no running participant of this machine uses, reserved for this
    process (an flock on /tmp/pdtm_ros-domain-N.lock, held until it exits) so that two rigs started
    at the same moment never share a domain."""
    rng = rng or random.Random()
    candidates = list(range(1, 101))
    rng.shuffle(candidates)
    for d in candidates:
        if d in _DOMAIN_LOCKS or domain_in_use(d):
            continue
        fh = open(Path(tempfile.gettempdir()) / f"pdtm_ros-domain-{d}.lock", "a")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            continue
        _DOMAIN_LOCKS[d] = fh
        return d
    raise ConfigError("every ROS_DOMAIN_ID from 1 to 100 is in use on this machine: set ROS_DOMAIN_ID yourself")


def release_domain(domain: int) -> None:
    """Give back a domain reserved by :func:`free_domain`."""
    fh = _DOMAIN_LOCKS.pop(domain, None)
    if fh is not None:
        fh.close()


def ros_environment(base: dict | None = None) -> dict:
    """Environment for rig processes: DDS on localhost and a fresh domain unless the user chose."""
    from pdtm_ros.platform.dds import localhost_profile_env

    env = dict(os.environ if base is None else base)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if "ROS_DOMAIN_ID" not in env:
        env["ROS_DOMAIN_ID"] = str(free_domain())
    env.update(localhost_profile_env(env))
    env.setdefault("PYTHONUNBUFFERED", "1")
    env.setdefault("RCUTILS_COLORIZED_OUTPUT", "0")
    return env



def write_domain(out: Path, domain: str) -> None:
    """OUT/ros_domain_id: the rig's DDS domain, for the operator commands (pdtm pause OUT, ...)."""
    from pdtm_ros.launch.operator import DOMAIN_FILE

    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / DOMAIN_FILE, f"{domain}\n")

