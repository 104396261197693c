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
from pdtm_ros.launch.rig import free_domain, release_domain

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


# batch jobs at once (below): the machine has 2 cores, and a rig's nodes mostly wait for each other
BATCH_JOBS = int(os.environ.get("PDTM_TEST_JOBS", "3"))
SHORT = "0.3"  # s of El Centro: 29 PsD steps, 4640 servo ticks
# the operator tests' motion (test_safety, test_console): 99 PsD steps, about 5 s of a sim rig's test phase
# on the idle machine (0.5 s of El Centro, 49 steps, took 2.6 s there), so that a `pdtm pause | estop` (0.5-1 s to start
# and join the rig's graph; 1.5-3 s before its announcements came every 0.25 s, fastdds_localhost.xml) acts mid-test
# however fast the rig runs
OPERATOR_RUN = "1.0"


def pdtm_all(*commands, check=False) -> list[subprocess.CompletedProcess]:
    """Independent `pdtm` commands (argument tuples) that use no ROS, e.g. `simulate` and `analyze`, run at
    the same time (BATCH_JOBS at once): their results, in order."""
    with ThreadPoolExecutor(max_workers=BATCH_JOBS) as pool:
        return list(pool.map(lambda args: pdtm(*args, check=check), commands))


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
# Node start-up (imports, DDS discovery) is most of a short rig's wall time, a rig's nodes mostly wait for
# each other, and a sim-clock run's result does not depend on the machine's load. So the sim-clock runs
# that tests read (batch_run: a `pdtm` command) and the sim-clock rig tests that drive their own rig
# (batch_scenario: the test's body, checks included) are registered by name, and the first test that needs
# one starts all those the selected tests name in their `batch_runs` marker, BATCH_JOBS at a time, each in
# a DDS domain of its own; each test then checks the outputs it reads, or re-raises its scenario's failure.
# Nothing else runs meanwhile (the fixture returns when all are done): no real-clock test shares the cores
# with them. What a test did not name is run when it asks for it.

_BATCH: dict[str, tuple] = {}  # name -> (job(dir, env) -> outcome, cost)


def batch_scenario(name: str, cost: float = 1.0):
    """Register ``scenario(dir, env)`` (``env`` as ros_env's) as the batch job ``name``; ``cost`` (about how
    many short rigs it takes) orders the batch, the longest first."""
    def register(scenario):
        _BATCH[name] = (scenario, cost)
        return scenario
    return register


def batch_run(name: str, timeout: float = 240, cost: float = 1.0):
    """Register ``make(dir)`` as the batch run ``name``: it writes what the `pdtm` command needs into ``dir``
    and returns its arguments (``--out`` inside ``dir``); the job's outcome is (CompletedProcess, out)."""
    def register(make):
        def job(d, env):
            args = make(d)
            return pdtm(*args, env=env, timeout=timeout), Path(args[args.index("--out") + 1])
        batch_scenario(name, cost)(job)
        return make
    return register


def pytest_configure(config):
    config.addinivalue_line("markers", "batch_runs(*names): the batch jobs (conftest.batch_run, batch_scenario) "
                                       "the test reads")


class BatchRuns:
    """The batch jobs' outcomes by name, each job run once; a job that raised raises again when asked for."""

    def __init__(self, base: Path):
        self.base, self.done = base, {}
        self.took: dict[str, tuple[float, float]] = {}  # name -> (start, end), s from the first batch's start
        self.t0 = time.monotonic()

    def run(self, names) -> None:
        todo = sorted((n for n in set(names) if n not in self.done), key=lambda n: -_BATCH[n][1])
        envs = {n: _domain_env() for n in todo}

        def job(n):
            (self.base / n).mkdir()
            start = time.monotonic() - self.t0
            try:
                return _BATCH[n][0](self.base / n, envs[n][0])
            except BaseException as exc:  # noqa: BLE001 - pytest.fail too: the test that reads it re-raises it
                return exc
            finally:
                self.took[n] = (start, time.monotonic() - self.t0)

        try:
            with ThreadPoolExecutor(max_workers=BATCH_JOBS) as pool:
                self.done.update(zip(todo, pool.map(job, todo)))
        finally:
            for _env, domain in envs.values():
                release_domain(domain)

    def __getitem__(self, name: str):
        self.run([name])
        outcome = self.done[name]
        if isinstance(outcome, BaseException):
            raise outcome
        return outcome


_RUNS: list[BatchRuns] = []  # (for the terminal summary)


@pytest.fixture(scope="session")
def batch_runs(request, tmp_path_factory) -> BatchRuns:
    runs = BatchRuns(tmp_path_factory.mktemp("batch"))
    _RUNS.append(runs)
    runs.run({n for item in request.session.items for m in item.iter_markers("batch_runs") for n in m.args})
    return runs


def pytest_terminal_summary(terminalreporter, config):
    """With ``--durations``: when each batch job ran (s from the batch's start), longest first."""
    if config.option.durations is None or not _RUNS or not _RUNS[0].took:
        return
    took = _RUNS[0].took
    terminalreporter.section(f"batch jobs ({len(took)}, {BATCH_JOBS} at a time)")
    for name, (start, end) in sorted(took.items(), key=lambda kv: kv[1][0] - kv[1][1]):
        terminalreporter.write_line(f"{end - start:7.1f}s  {name:<40} {start:6.1f} -> {end:6.1f}")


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


def operate(env, *where, only_limits=False, check=False) -> tuple[str, str | None]:
    """What the operator of a real-clock rig does on one look at ``pdtm status``: reset a tripped interlock
    (this machine's stalls hold a node up for 0.3-1 s now and then; the emulated plant then runs on stale
    valve currents and a force or tracking limit trips), resume a PDTC a watchdog paused.  ``only_limits``:
    a trip other than a limit's fails the test; ``check``: so does a `pdtm status` that fails (it does
    while no PDTC is there).  (the status, what the command answered or None)"""
    res = pdtm("status", *where, env=env, timeout=60)
    assert not check or res.returncode == 0, res.stderr
    text = res.stdout
    if "TRIPPED" in text:
        assert not only_limits or " limit on floor " in text, f"a trip with every node alive: {text}"
        return text, pdtm("reset", *where, env=env, timeout=60).stdout.strip()
    if "pdtc: paused" in text:
        return text, pdtm("resume", *where, env=env, timeout=60).stdout.strip()
    return text, None


def node_pid(out, node) -> int:
    """pid of the running process of ``out``'s rig that runs ``node``: its own, or the lab_container that
    hosts it (`pdtm rig --compose`)."""
    for line in project_processes(str(out)):
        pid, cmd = line.split(":", 1)
        hosted = cmd.split("lab_container --nodes ", 1)[1].split()[0].split(",") if "lab_container --nodes " in cmd \
            else []
        if f"pdtm_ros.nodes.{node} " in cmd or node in hosted:
            return int(pid)
    raise AssertionError(f"no running {node} for {out}")


def shm_held_by(pid: int) -> list[Path]:
    """The Fast DDS shared-memory lock files (/dev/shm/fastrtps_*_el, nodes/dds.py) process ``pid`` holds
    now, by /proc/locks: its segments and ports."""
    inodes = {int(f.split()[5].rsplit(":", 1)[1]) for f in Path("/proc/locks").read_text().splitlines()
              if len(f.split()) > 5 and f.split()[4] == str(pid)}
    return [p for p in Path("/dev/shm").glob("fastrtps_*_el") if p.stat().st_ino in inodes]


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
