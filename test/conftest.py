"""Shared fixtures: every test process that touches ROS stays on this machine, in its own DDS domain."""
import atexit
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
SHIPPED_CONFIG = ROOT / "config" / "two_story_qhyst.yaml"

from pdtm_ros.platform.dds import localhost_profile_env
from pdtm_ros.launch.rig import free_domain, release_domain

# Nothing started by the tests may multicast off the machine.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.update(localhost_profile_env(dict(os.environ)))


# --------------------------------------------------------------------------- the machine's stalls
# This VM stalls now and then (50 ms to 1.2 s seen): every process stands still, or one does while the others
# run on. A real-clock test that is not about a watchdog rides out a stall of up to STALL_S s: it runs its rig
# on stall_tolerant(config), whose watchdogs wait longer than that, and (unless it rehearses lost or late DAQ
# samples) whose emulated plant waits that long for the AC's next current instead of running on a stale one
# (its lab time runs slower meanwhile, as always when it waits: hydraulic_actuators.current_wait_max). Nothing
# of the physics changes.
STALL_S = 2.0
SUITE_HEARTBEAT_S = 2.5 * STALL_S  # the heartbeat limit of every rig the suite runs (CONFIG, stall_tolerant)


def _suite_config() -> Path:
    """The shipped test as the suite runs it (``CONFIG``): the shipped file, byte for byte, but for its
    heartbeat limit (``/**.heartbeat_timeout``), widened from the shipped 2 s to SUITE_HEARTBEAT_S.  Every
    sim-clock rig of the suite (the batch runs 3 at a time on 2 cores) watches its peers' heartbeats on the
    wall clock, so one process stalled for about 2 s while the others run on would trip the AC or pause the
    PDTC, and the rig would hold until its hang guard: with this limit it rides out a stall of STALL_S s.
    Nothing else changes (the heartbeat is no part of the physics: `pdtm simulate` does not read it), so a
    rig on CONFIG still equals `pdtm simulate CONFIG` bit for bit.  The tests of the heartbeat watchdog
    itself read the limit from CONFIG.  The shipped file is SHIPPED_CONFIG (the demo and the walk-through
    run it as a user does)."""
    return config_with_line(SHIPPED_CONFIG, r"^( +heartbeat_timeout: )2\.0( .*)?$",
                            lambda m: f"{m.group(1)}{SUITE_HEARTBEAT_S}{m.group(2) or ''}")


def config_with_line(source: Path, pattern: str, rewrite) -> Path:
    """``source`` byte for byte but for its one line matching ``pattern`` (a multiline regex), which
    ``rewrite(match)`` replaces; written into a folder of its own under the same name, removed at exit."""
    text = source.read_text()
    line = re.search(pattern, text, re.M)
    assert line is not None, f"{source}: no line matching {pattern!r} to rewrite"
    folder = Path(tempfile.mkdtemp(prefix="pdtm-suite-config-"))
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    out = folder / source.name
    out.write_text(text[:line.start()] + rewrite(line) + text[line.end():])
    return out


CONFIG = _suite_config()


def stall_tolerant(tmp_path: Path, config: Path = CONFIG, plant_waits: bool = True, **shared) -> Path:
    """A copy of ``config`` (``shared``: /** parameters to set too) whose watchdogs outlast a stall of
    STALL_S s: the next step's command may be 1.5 STALL_S s late, the DAQ silent 2 STALL_S s, heartbeats 2.5 STALL_S s
    (the shipped order: a dead PDTC is a late command, a dead building a stale DAQ, before either is a missing
    heartbeat).  ``plant_waits``: the emulated plant and the lab device wait STALL_S s at most for a fresher
    valve current.  Not for a fault plan that delays or drops DAQ samples: a sample the AC never got is never
    answered, and a plant that waited that long for the answer would fall behind the AC's command ramp, which
    runs on the wall clock (its shipped 20 ms bound keeps them together)."""
    doc = yaml.safe_load(Path(config).read_text())
    top = doc["/**"]["ros__parameters"]
    top.update(shared)
    top["heartbeat_timeout"] = SUITE_HEARTBEAT_S
    rate = float(top.get("servo_rate_hz", 1024.0))
    ac = doc["actuator_controller"]["ros__parameters"].setdefault("watchdog", {})
    ac["daq_periods"], ac["command_timeout"] = int(2.0 * STALL_S * rate), 1.5 * STALL_S
    for section in ("hydraulic_actuators", "hardware_bridge") if plant_waits else ():
        doc.setdefault(section, {}).setdefault("ros__parameters", {})["current_wait_max"] = STALL_S
    out = tmp_path / f"stall-tolerant-{Path(config).name}"
    out.write_text(yaml.safe_dump(doc))
    return out


def assert_same_servo_messages(python_bag: Path, compiled_bag: Path) -> list[str]:
    """The compiled servo path's bag records the Python path's: every servo message byte for byte, at the same
    bag time (its tick) and in order, and every PsD state byte for byte in order, on each of those topics the
    Python path's bag holds (returned).  A PsD state's bag time is not compared: it arrives by callback and
    gets the newest tick the recorder had taken then (io/bag.py TickTime), which depends on how the
    recorder's executor was scheduled; two runs of one path differ there by a tick."""
    from pdtm_ros.interfaces import SERVO_TOPICS, T_PSD_STATE
    from pdtm_ros.io.bag import bag_metadata, read_messages

    recorded = {t["topic_metadata"]["name"] for t in bag_metadata(python_bag)["topics_with_message_count"]}
    topics = [topic for topic in (*SERVO_TOPICS, T_PSD_STATE) if topic in recorded]
    for topic in topics:
        timed = topic != T_PSD_STATE
        python, compiled = ([(time if timed else None, raw) for _t, time, raw in read_messages(bag, [topic])]
                            for bag in (python_bag, compiled_bag))
        assert len(python) > 29, topic  # (at least one message a PsD step on each)
        assert len(compiled) == len(python), topic
        assert compiled == python, topic
    return topics


def assert_integrates_measured_forces(out: Path, config: Path, steps: int | None = None) -> None:
    """What a rig guarantees on any clock and any load: its bag holds every PsD step (``steps`` of them, for
    a run that may have ended early; else the whole test's, from result.json), and the PDTC's displacements
    are eq. (2) integrated step by step from the *measured* forces of the bag (the integrator replayed on
    them gives the same floats), and the DAQ's displacements are the specimen's within the transducer's error
    (6 sigma and a quantum: pdtm_ros.core.instruments)."""
    from pdtm_ros.records.history import history_from_bag
    from pdtm_ros.params import assembly
    from pdtm_ros.params.config import load_config

    cfg = load_config(config)
    h = history_from_bag(out / "bag", cfg.n_floors, cfg.shared["servo_rate_hz"])
    if steps is None:
        steps = json.loads((out / "result.json").read_text())["steps"]
    assert len(h.t) == steps + 1, (len(h.t), steps)
    integ = assembly.make_integrator_from(cfg)
    integ.start(h.f_meas[0], h.ag[0])
    for n in range(len(h.t) - 1):
        np.testing.assert_array_equal(integ.predict(h.ag[n + 1]), h.d[n + 1], err_msg=f"step {n + 1}")
        integ.correct(h.f_meas[n + 1])
    b = cfg.sections["building"]
    bound = 6 * np.asarray(b["displacement.sigma"]) + 2 * np.asarray(b["displacement.range"]) / 2 ** b["displacement.bits"]
    assert not np.isnan(h.x_true).any()
    assert np.all(np.abs(h.x_meas - h.x_true) <= bound + np.abs(b["displacement.bias"])), np.abs(h.x_meas - h.x_true).max()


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
    """`pdtm simulate` of the suite's test (or of ``config``), run once per (duration, ac, config) for the whole
    session: ``reference(duration, ac)`` -> (history arrays, result.json, output dir); read-only for the tests."""
    base = tmp_path_factory.mktemp("reference")
    cache = {}

    def get(duration=SHORT, ac="realistic", config=CONFIG):
        key = (str(duration), ac, str(config))
        if key not in cache:
            out = base / f"{ac}-{duration}-{len(cache)}"
            pdtm("simulate", config, "--duration", duration, "--ac", ac, "--out", out, "--quiet", check=True)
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


def per_servo_path(name: str) -> tuple[str, str]:
    """The batch jobs of :func:`batch_scenario_per_servo_path` ``name``: (the Python servo path's, the compiled one's)."""
    return name, f"{name}-compiled"


def batch_scenario_per_servo_path(name: str, cost: float = 1.0):
    """Register ``scenario(dir, env, servo)`` as two batch jobs (:func:`per_servo_path`): ``servo`` python and
    compiled (``pdtm rig --servo``)."""
    def register(scenario):
        for job, servo in zip(per_servo_path(name), ("python", "compiled")):
            batch_scenario(job, cost)(lambda d, env, servo=servo: scenario(d, env, servo))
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
        unknown = sorted(n for n in set(names) if n not in _BATCH)
        if unknown:  # e.g. the OpenSees site's jobs on a machine without openseespy (its tests skip, saying why)
            self.done.update({n: LookupError(f"batch job {n!r} is not registered on this machine") for n in unknown})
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

        before = set(_processes())
        try:
            with ThreadPoolExecutor(max_workers=BATCH_JOBS) as pool:
                self.done.update(zip(todo, pool.map(job, todo)))
        finally:
            for _env, domain in envs.values():
                release_domain(domain)
        self._no_process_left(before, todo)

    def _no_process_left(self, before: set[int], names: list[str]) -> None:
        """No project process the jobs ``names`` started outlives them (as no_process_left checks a test): a
        process left running is killed, and fails the job whose directory its command line names (every job
        of the batch if it names none), as the scenario's own failure would."""
        left = _kill_leftovers(before)
        named = {n: {pid: cmd for pid, cmd in left.items() if re.search(re.escape(str(self.base / n)) + r"(/|\s|$)", cmd)}
                 for n in names}
        unnamed = {pid: cmd for pid, cmd in left.items() if not any(pid in own for own in named.values())}
        for n in names:
            mine = {**named[n], **unnamed}
            if mine and not isinstance(self.done.get(n), BaseException):
                self.done[n] = AssertionError(f"batch job {n} left processes running (killed now): {_described(mine)}")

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


def start_rig(out, env, duration, config=CONFIG, clock="sim", timeout=None, servo="python") -> subprocess.Popen:
    """`pdtm rig` in the background (output to ``out``), its servo ticks on the ``servo`` path."""
    extra = ["--timeout", str(timeout)] if timeout is not None else []
    extra += ["--servo", servo]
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


def checkpoint_step(out) -> int:
    """The PsD step of the checkpoint the rig's PDTC last wrote into ``out`` (it rewrites it after every
    completed step: launch/resume.py), -1 before its first."""
    from pdtm_ros.launch.resume import CHECKPOINT_FILE

    try:
        return json.loads((Path(out) / CHECKPOINT_FILE).read_text())["step"]
    except (OSError, ValueError):
        return -1


def wait_for_step(out, proc, step: int, timeout: float = 300.0) -> None:
    """Block until the rig ``proc`` writing into ``out`` has completed PsD step ``step`` (its PDTC's
    checkpoint says so); ``timeout`` is a hang guard."""
    wait_for_tick0(out, proc, timeout)
    deadline = time.monotonic() + timeout
    while checkpoint_step(out) < step:
        if proc.poll() is not None:
            pytest.fail(f"rig ended before step {step}: {proc.communicate()}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"the rig did not reach step {step} in {timeout:g} s (at {checkpoint_step(out)})")
        time.sleep(0.05)


def operate(env, *where, check=False) -> tuple[str, str | None]:
    """What the operator of a real-clock rig does on one look at ``pdtm status``: reset a tripped interlock,
    resume a PDTC a watchdog paused.  ``check``: a `pdtm status` that fails (it does while no PDTC is there)
    fails the test.  (the status, what the command answered or None)"""
    res = pdtm("status", *where, env=env, timeout=60)
    assert not check or res.returncode == 0, res.stderr
    text = res.stdout
    if "TRIPPED" in text:
        return text, pdtm("reset", *where, env=env, timeout=60).stdout.strip()
    if "pdtc: paused" in text:
        return text, pdtm("resume", *where, env=env, timeout=60).stdout.strip()
    return text, None


HOLD_RAMP_GUARD_S = 120.0  # a hang guard: a sim rig's 128-tick hold ramp ends in well under 1 s of its lab time


def reset_after_the_hold_ramp(*where, env) -> subprocess.CompletedProcess:
    """`pdtm reset WHERE` as an operator gives it after an e-stop or a trip: a reset refused because the
    interlock's hold ramp is still in progress ("hold ramp in progress") is given again, until it is answered
    otherwise (HOLD_RAMP_GUARD_S s at most: a hang guard, not a time the test relies on).  The last answer."""
    deadline = time.monotonic() + HOLD_RAMP_GUARD_S
    res = pdtm("reset", *where, env=env, timeout=60)
    while res.returncode != 0 and "hold ramp in progress" in res.stderr and time.monotonic() < deadline:
        time.sleep(0.5)
        res = pdtm("reset", *where, env=env, timeout=60)
    return res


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
    """The Fast DDS shared-memory lock files (/dev/shm/fastrtps_*_el, platform/dds.py) process ``pid`` holds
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


# --------------------------------------------------------------------------- what a test leaves behind
# A process of the project's (a node, a rig, a site, the console, Chromium, a Dask scheduler or worker) that a
# test started and that outlives it fails that test, and is killed. Processes that were there before the test
# (a module's browser, say) and their children are not the test's; nor is a process of another test session
# (another checkout's suite on the same machine): each session marks the environment its processes inherit.
SESSION_MARK = f"PDTM_TEST_SESSION={os.getpid()}"
os.environ["PDTM_TEST_SESSION"] = str(os.getpid())
LEFTOVER_MARKERS = ("pdtm_ros", "pdtm ", "lab_container", "lab_device", "opensees_hybrid", "chromium", "chromedriver",
                    "dask", "distributed", "multiprocessing.spawn", "multiprocessing-fork")
LEFTOVER_GRACE_S = 20.0  # a process told to stop may take this long (a bag to finalise, DDS to leave)


def _processes() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, command line) of every process of this test session but this one."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            if SESSION_MARK.encode() not in (d / "environ").read_bytes().split(b"\0"):
                continue
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        out[int(d.name)] = (ppid, cmd)
    return out


def _leftovers(before: set[int]) -> dict[int, str]:
    procs = _processes()

    def inherited(pid):  # the pid or an ancestor of it was there before the test
        seen = set()
        while pid > 1 and pid not in seen:
            if pid in before:
                return True
            seen.add(pid)
            pid = procs.get(pid, (0, ""))[0]
        return False

    return {pid: cmd for pid, (_pp, cmd) in procs.items()
            if not inherited(pid) and any(m in cmd for m in LEFTOVER_MARKERS)
            and "resource_tracker" not in cmd and "pytest" not in cmd}


def _kill_leftovers(before: set[int]) -> dict[int, str]:
    """The project processes started since ``before`` (pids) that still run LEFTOVER_GRACE_S s on: killed now."""
    deadline = time.monotonic() + LEFTOVER_GRACE_S
    left = _leftovers(before)
    while left and time.monotonic() < deadline:
        time.sleep(0.25)
        left = _leftovers(before)
    for pid in left:
        try:
            os.kill(pid, 9)
        except OSError:
            pass
    return left


def _described(left: dict[int, str]) -> str:
    return "; ".join(f"{pid}: {cmd[:200]}" for pid, cmd in sorted(left.items()))


@pytest.fixture(autouse=True)
def no_process_left(request):
    """After each test: no project process it started still runs (waits LEFTOVER_GRACE_S for them to end).
    (The session's batch jobs run before any test's look: BatchRuns.run makes the same check of its own.)"""
    before = set(_processes())
    yield
    left = _kill_leftovers(before)
    assert not left, f"{request.node.nodeid} left processes running (killed now): {_described(left)}"


def pytest_sessionfinish(session, exitstatus):
    """Under CI (CI=true: everything the tests need was installed by scripts/bootstrap) a skipped test fails
    the run: it would hide a missing install step."""
    if os.environ.get("CI", "").lower() not in ("true", "1"):
        return
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    skipped = reporter.stats.get("skipped", []) if reporter else []
    if skipped:
        reporter.write_line(f"CI: {len(skipped)} test(s) skipped; under CI nothing may be: "
                            + ", ".join(r.nodeid for r in skipped), red=True)
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
