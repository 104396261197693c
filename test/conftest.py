"""Shared fixtures: every test process that touches ROS stays on this machine, in its own DDS domain."""
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "two_story_qhyst.yaml"

from pdtm_ros.nodes.dds import localhost_profile_env
from pdtm_ros.rig import free_domain, release_domain

# Nothing started by the tests may multicast off the machine.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.update(localhost_profile_env(dict(os.environ)))


@pytest.fixture
def ros_env(monkeypatch):
    """Environment for a process that uses ROS: localhost discovery and a domain id nobody uses."""
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    domain = free_domain()
    env["ROS_DOMAIN_ID"] = str(domain)
    env["PYTHONUNBUFFERED"] = "1"
    monkeypatch.setenv("ROS_DOMAIN_ID", env["ROS_DOMAIN_ID"])
    yield env
    release_domain(domain)


def pdtm(*args, env=None, timeout=300, check=False) -> subprocess.CompletedProcess:
    """Run the real `pdtm` command."""
    proc = subprocess.run([sys.executable, "-m", "pdtm_ros.cli", *map(str, args)], env=env, cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"pdtm {' '.join(map(str, args))} failed ({proc.returncode}):\n"
                             f"{proc.stdout}\n{proc.stderr}")
    return proc


def start_rig(out, env, duration, config=CONFIG, clock="sim", timeout=None) -> subprocess.Popen:
    """`pdtm rig` in the background (output to ``out``)."""
    extra = ["--timeout", str(timeout)] if timeout is not None else []
    return subprocess.Popen([sys.executable, "-m", "pdtm_ros.cli", "rig", str(config), "--duration", duration,
                             "--clock", clock, "--out", str(out), "--quiet", *extra], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for_tick0(out, proc, timeout=150.0) -> None:
    """Block until the rig's building has started tick 0 (the test is under way)."""
    deadline = time.monotonic() + timeout
    log = out / "logs" / "building.log"
    while time.monotonic() < deadline:
        if log.exists() and "tick 0" in log.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            pytest.fail(f"rig ended early: {proc.communicate()}")
        time.sleep(0.2)
    proc.kill()
    pytest.fail("rig did not start its test in time")


def project_processes(marker: str) -> list[str]:
    """Command lines of running processes that mention ``marker`` (e.g. a test's output dir)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if marker in cmd:
            out.append(f"{d.name}: {cmd}")
    return out
