"""DDS settings that keep a rig on this machine, and the shared memory its killed processes leave (no ROS
imports: safe before rclpy.init)."""
from __future__ import annotations

import fcntl
import os
import re
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Callable

LOCALHOST_PROFILE = Path(__file__).resolve().parent.parent / "fastdds_localhost.xml"
PROFILE_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
FASTDDS_NS = "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"


def localhost_profile_env(env: dict) -> dict:
    """With LOCALHOST discovery and no Fast DDS profile of the user's: the loopback-only profile."""
    if env.get("ROS_AUTOMATIC_DISCOVERY_RANGE") != "LOCALHOST" or any(v in env for v in PROFILE_VARS):
        return {}
    return {v: str(LOCALHOST_PROFILE) for v in PROFILE_VARS}


def keep_dds_local() -> None:
    """Default this process to localhost-only DDS unless the user configured otherwise."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.update(localhost_profile_env(dict(os.environ)))


def udp_only_profile(text: str) -> str:
    """The Fast DDS profile ``text`` with its shared-memory transports taken out of every participant profile
    (what is left: its UDP transports).

    For a short-lived tool that joins a running rig (`pdtm status | estop | ...`), so that it needs no shared
    memory at all: Fast DDS numbers its shared-memory ports machine-wide and a new participant takes a number
    that is free, so after a node was killed a newcomer may open the port the dead process left (session 13
    saw a rig of another domain take a killed container's port within seconds), in whatever state it was
    left.  The likely cause of a `pdtm status` that got no PDTC status for its whole 10 s after a killed
    building (session 12's CI; the soak of 2026-12-24: 1 in 18 rounds); not proven.  Over UDP loopback the
    tool's sockets are its own.  A profile without a shared-memory transport is
    returned unchanged."""
    root = ET.fromstring(text)
    q = qualifier(root)
    shm = set()
    for descs in root.iter(q("transport_descriptors")):
        for desc in list(descs):
            if (desc.findtext(q("type")) or "").strip() == "SHM":
                shm.add((desc.findtext(q("transport_id")) or "").strip())
                descs.remove(desc)
    if not shm:
        return text
    for user in root.iter(q("userTransports")):
        for tid in list(user):
            if (tid.text or "").strip() in shm:
                user.remove(tid)
    return profile_text(root)


def qualifier(root: ET.Element) -> Callable[[str], str]:
    """The element names of the profile ``root``: in Fast DDS's namespace if its root element is."""
    return (lambda tag: f"{{{FASTDDS_NS}}}{tag}") if root.tag.startswith("{") else (lambda tag: tag)


def profile_text(root: ET.Element) -> str:
    """The XML text of the profile ``root`` (Fast DDS's namespace as the default one)."""
    ET.register_namespace("", FASTDDS_NS)
    return "<?xml version=\"1.0\" encoding=\"UTF-8\" ?>\n" + ET.tostring(root, encoding="unicode") + "\n"


def use_derived_profile(env: dict, derive: Callable[[str | None], str], prefix: str) -> Path:
    """Point ``env``'s Fast DDS profile variables at a new temporary file (its name starts with ``prefix``)
    holding ``derive(text)`` of the profile they name now (None: none).  The caller removes the file once its
    participant has read it (at the first node it makes), so that a killed process leaves none behind."""
    current = next((env[v] for v in PROFILE_VARS if env.get(v)), None)
    fd, name = tempfile.mkstemp(prefix=prefix, suffix=".xml")
    with os.fdopen(fd, "w") as fh:
        fh.write(derive(Path(current).read_text() if current else None))
    for var in PROFILE_VARS:
        env[var] = name
    return Path(name)


# -- Fast DDS's shared memory of dead processes ----------------------------------------------------------
# A participant keeps its data in a segment /dev/shm/fastrtps_<16 hex>, and listens on shared-memory ports
# /dev/shm/fastrtps_port<N> (with a semaphore sem.fastrtps_port<N>_mutex); beside each is a lock file
# (<name>_el) that the owner process holds (flock) while it lives.  A participant that closes removes its
# files; a process killed (SIGKILL, a crash) leaves them (a segment ~0.5 MB) until someone removes them.
SHM_DIR = Path("/dev/shm")
_LOCK_FILE = re.compile(r"^fastrtps_(port\d{1,5}|[0-9a-z]{16})_el$")
SETTLE_S = 2.0  # a lock file younger than this may belong to a participant still being made: left alone


def _lock(path: Path) -> int | None:
    """An fd of the lock file ``path`` with its flock taken (no process holds it: its owner is gone), or None."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return fd
    except OSError:
        os.close(fd)
        return None


def lock_held(path: Path) -> bool:
    """A live process holds the lock file ``path`` (or it cannot be checked)."""
    fd = _lock(path)
    if fd is None:
        return True
    os.close(fd)
    return False


def _candidates(since: float, shm_dir: Path) -> list[Path]:
    """The lock files made since ``since`` (time.time() s) and at least SETTLE_S ago."""
    try:
        names = sorted(n for n in os.listdir(shm_dir) if _LOCK_FILE.match(n))
    except OSError:
        return []
    now, out = time.time(), []
    for name in names:
        try:
            made = (shm_dir / name).stat().st_mtime
        except OSError:
            continue
        if since <= made <= now - SETTLE_S:
            out.append(shm_dir / name)
    return out


def remove_dead_shm(since: float, shm_dir: Path = SHM_DIR) -> int:
    """Remove what the Fast DDS participants of processes gone since ``since`` left in shared memory: each
    segment or port made since then whose lock file no process holds (its file, the lock file, a port's
    semaphore).  The lock is held while they are removed, so that a participant starting meanwhile cannot
    take a port over while its files go (its port numbers are reused machine-wide).  How many segments and
    ports."""
    removed = 0
    for lock in _candidates(since, shm_dir):
        fd = _lock(lock)
        if fd is None:
            continue  # alive
        try:
            name = lock.name[:-3]
            for path in (shm_dir / name, shm_dir / f"sem.{name}_mutex", lock):
                path.unlink(missing_ok=True)
        finally:
            os.close(fd)
        removed += 1
    return removed
