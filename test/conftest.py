"""Shared fixtures: every test process that touches ROS stays on this machine, in its own DDS domain."""
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "two_story_qhyst.yaml"

from pdtm_ros.nodes.dds import localhost_profile_env
from pdtm_ros.rig import free_domain, release_domain

# Nothing started by the tests may multicast off the machine.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.update(localhost_profile_env(dict(os.environ)))


def _domain_env() -> tuple[dict, int]:
    """Environment for a process that uses ROS, and the domain id (nobody else's) it reserves."""
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    domain = free_domain()
    env["ROS_DOMAIN_ID"] = str(domain)
    env["PYTHONUNBUFFERED"] = "1"
    return env, domain


@pytest.fixture
def ros_env(monkeypatch):
    """Environment for a process that uses ROS: localhost discovery and a domain id nobody uses."""
    env, domain = _domain_env()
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


def pdtm_all(*commands, envs=None, timeouts=None, check=False, jobs=None) -> list:
    """Several `pdtm` commands (argument tuples) at the same time, at most ``jobs`` (BATCH_JOBS) at once: only
    for runs whose results do not depend on the machine's load (sim clock, `pdtm simulate`, `pdtm analyze`).
    Per command, in order: its CompletedProcess, or the TimeoutExpired it ended with."""
    n = len(commands)
    with ThreadPoolExecutor(max_workers=jobs or BATCH_JOBS) as pool:
        futures = [pool.submit(pdtm, *args, env=env, timeout=t, check=check)
                   for args, env, t in zip(commands, envs or [None] * n, timeouts or [300] * n)]
        return [f.exception() if isinstance(f.exception(), subprocess.TimeoutExpired) else f.result()
                for f in futures]


# at most this many such runs at once (the machine has 2 cores; a rig's nodes mostly wait for each other)
BATCH_JOBS = int(os.environ.get("PDTM_TEST_JOBS", "3"))
SHORT = "0.3"  # s of El Centro: 29 PsD steps, 4640 servo ticks


@pytest.fixture(scope="session")
def reference(tmp_path_factory):
    """`pdtm simulate` of the shipped test, run once per (duration, ac) for the whole session:
    ``reference(duration, ac)`` -> (history arrays, result.json, output dir); read-only for the tests."""
    base = tmp_path_factory.mktemp("reference")
    cache = {}

    def get(duration=SHORT, ac="realistic"):
        key = (str(duration), ac)
        if key not in cache:
            out = base / f"{ac}-{duration}"
            pdtm("simulate", CONFIG, "--duration", duration, "--ac", ac, "--out", out, "--quiet", check=True)
            with np.load(out / "history.npz") as z:
                hist = {k: z[k] for k in z.files}
            cache[key] = (hist, json.loads((out / "result.json").read_text()), out)
        return cache[key]

    return get


# --------------------------------------------------------------------------- batch runs
# Node start-up (imports, DDS discovery) is most of a short rig's wall time, and a sim-clock run's result
# does not depend on the machine's load. So the non-interactive sim-clock runs that tests read are
# registered by name (batch_run), and the first test that needs one starts every run that the selected
# tests name in their `batch_runs` marker, BATCH_JOBS at a time, each in a DDS domain of its own; each test
# then checks the outputs it reads. Runs a test did not name are run when it asks for them. Nothing else
# runs meanwhile (the fixture returns when all are done), so no real-clock test shares the cores with them.

_BATCH: dict[str, tuple] = {}  # name -> (make, timeout s, cost)


def batch_run(name: str, timeout: float = 240, cost: float = 1.0):
    """Register ``make(dir)`` as the batch run ``name``: it writes what the run needs into ``dir`` and returns
    the `pdtm` arguments (``--out`` inside ``dir``); ``cost`` (about how many short rigs) orders the batch."""
    def register(make):
        _BATCH[name] = (make, timeout, cost)
        return make
    return register


def pytest_configure(config):
    config.addinivalue_line("markers", "batch_runs(*names): the batch runs (conftest.batch_run) the test reads")


class BatchRuns:
    """{name: (CompletedProcess, output dir)} of the batch runs, each run once."""

    def __init__(self, base: Path, jobs: int | None = None):
        self.base, self.jobs, self.done = base, jobs, {}

    def run(self, names) -> None:
        todo = sorted((n for n in set(names) if n not in self.done), key=lambda n: -_BATCH[n][2])  # longest first
        argv = {}
        for n in todo:
            (self.base / n).mkdir()
            argv[n] = _BATCH[n][0](self.base / n)
        envs = [_domain_env() for _ in todo]
        try:
            procs = pdtm_all(*(argv[n] for n in todo), envs=[env for env, _d in envs],
                             timeouts=[_BATCH[n][1] for n in todo], jobs=self.jobs)
        finally:
            for _env, domain in envs:
                release_domain(domain)
        for n, proc in zip(todo, procs):
            self.done[n] = (proc, Path(argv[n][argv[n].index("--out") + 1]))

    def __getitem__(self, name: str):
        self.run([name])
        proc, out = self.done[name]
        if isinstance(proc, subprocess.TimeoutExpired):
            raise AssertionError(f"batch run {name} did not end in time: {proc}")
        return proc, out


@pytest.fixture(scope="session")
def batch_runs(request, tmp_path_factory) -> BatchRuns:
    runs = BatchRuns(tmp_path_factory.mktemp("batch"))
    runs.run({n for item in request.session.items for m in item.iter_markers("batch_runs") for n in m.args})
    return runs


for _ac in ("ideal", "realistic"):  # the shipped test's SHORT sim rig (test_rig.py, test_analysis.py)
    batch_run(f"rig-{_ac}")(lambda d, ac=_ac: ("rig", CONFIG, "--duration", SHORT, "--ac", ac, "--clock", "sim",
                                                "--out", d / "out", "--quiet", "--timeout", 210))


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
