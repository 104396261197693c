"""The error-growth Monte Carlo (pdtm study error-growth)."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import CONFIG, ROOT, batch_run, pdtm
from pdtm_ros.config import load_config
from pdtm_ros.study import _with, error_growth


def test_study_writes_metrics_plot_and_variances(tmp_path):
    out = tmp_path / "study"
    proc = pdtm("study", "error-growth", CONFIG, "--runs", 4, "--duration", 1, "--ac", "ideal", "--out", out,
                "--quiet", check=True)
    assert "var ~ n^p" in proc.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["buildings"]) == {"qhyst", "elastic"} and metrics["runs"] == 4
    for res in metrics["buildings"].values():
        assert [f["floor"] for f in res["fit"]] == [1, 2]
        assert all(np.isfinite(f["p"]) and f["r2"] <= 1.0 for f in res["fit"])
    var = np.load(out / "variance.npz")["qhyst_variance"]
    assert var.shape == (100, 2)
    assert np.all(var[0] == 0.0) and np.all(var[-1] > 0.0)
    assert (out / "error_growth.png").stat().st_size > 10_000


def test_noise_free_runs_have_no_error_variance():
    """With the noise switched off every run is the noise-free test: the study's error is exactly zero."""
    cfg = _with(load_config(CONFIG), noise=False)
    cfg.sections["pdtc"]["motion.duration"] = 0.5
    study = error_growth(cfg, runs=3, ac="realistic", buildings=("qhyst",), workers=1)
    assert np.all(study["buildings"]["qhyst"]["variance"] == 0.0)


def test_study_needs_two_runs(tmp_path):
    proc = pdtm("study", "error-growth", CONFIG, "--runs", 1, "--out", tmp_path / "x")
    assert proc.returncode == 2 and "at least 2 runs" in proc.stderr
    with pytest.raises(ValueError, match="at least 2"):
        error_growth(load_config(CONFIG), runs=1)


# three rigs one after the other, a short motion (30 PsD steps): run with the session's other batch runs
batch_run("study-rig", timeout=400, cost=4.0)(
    lambda d: ("study", "error-growth", CONFIG, "--rig", "--runs", 2, "--seed", 5, "--duration", 0.3,
               "--building", "qhyst", "--out", d / "rig-study"))


@pytest.mark.batch_runs("study-rig")
def test_rig_study_equals_the_reference_study(batch_runs):
    """--rig: the same Monte Carlo with every run (the noise-free one too) on the sim-clock rig gives the
    reference study's per-step variances (the sim rig reproduces the reference exactly)."""
    proc, out = batch_runs["study-rig"]
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "var ~ n^p" in proc.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["on"] == "rig" and list(metrics["buildings"]) == ["qhyst"]
    assert not (out / "rig-runs").exists()  # each run's bag is removed once read
    var = np.load(out / "variance.npz")["qhyst_variance"]
    cfg = load_config(CONFIG)
    cfg.sections["pdtc"]["motion.duration"] = 0.3
    ref = error_growth(cfg, runs=2, seed=5, buildings=("qhyst",), workers=1)["buildings"]["qhyst"]["variance"]
    assert var.shape == ref.shape == (30, 2) and np.all(ref[-1] > 0)
    np.testing.assert_allclose(var, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


# ----------------------------------------------------------------------------------- on Dask (issue 13)
def _study(out, *extra, runs=4, duration=1.5, timeout=300):
    return pdtm("study", "error-growth", CONFIG, "--runs", runs, "--duration", duration, "--building", "qhyst",
                "--seed", 3, "--out", out, "--quiet", *extra, timeout=timeout)


def test_one_and_two_workers_give_the_same_study(tmp_path):
    """Seeded per task and merged in task order: the variances do not depend on the number of workers."""
    one = _study(tmp_path / "one", "--workers", 1)
    two = _study(tmp_path / "two", "--workers", 2)
    assert one.returncode == 0 and two.returncode == 0, one.stderr + two.stderr
    a = np.load(tmp_path / "one" / "variance.npz")["qhyst_variance"]
    b = np.load(tmp_path / "two" / "variance.npz")["qhyst_variance"]
    assert a.shape == (150, 2) and np.all(a[-1] > 0)
    np.testing.assert_array_equal(a, b)
    # every run's result was written as it came: the noise-free test and the 4 seeds
    assert sorted(p.name for p in (tmp_path / "two" / "tasks").glob("*.pkl")) == sorted(
        ["qhyst-noise-free.pkl"] + [f"qhyst-seed-{s}.pkl" for s in range(3, 7)])


def test_a_worker_killed_mid_study_loses_nothing(tmp_path):
    """SIGKILL one of the two workers once results come in: Dask runs its tasks again, the study
    completes with the variances of an undisturbed one."""
    import psutil

    ref = _study(tmp_path / "ref", "--workers", 1, runs=8)
    assert ref.returncode == 0, ref.stderr
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "pdtm_ros.cli", "study", "error-growth", str(CONFIG), "--runs", "8",
                             "--duration", "1.5", "--building", "qhyst", "--seed", "3", "--out", str(out), "--quiet",
                             "--workers", "2"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        while len(list((out / "tasks").glob("*.pkl"))) < 2:
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.05)
        workers = psutil.Process(proc.pid).children()
        assert len(workers) == 2, workers
        victim = workers[0].pid
        os.kill(victim, signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr
    assert len(list((out / "tasks").glob("*.pkl"))) == 9
    np.testing.assert_array_equal(np.load(out / "variance.npz")["qhyst_variance"],
                                  np.load(tmp_path / "ref" / "variance.npz")["qhyst_variance"])


def test_a_stopped_study_resumes_with_the_runs_it_has(tmp_path):
    """--resume OUT runs only the missing tests (the others' files are not rewritten) and ends with the
    uninterrupted study's result; other options than the stopped study's are refused."""
    out = tmp_path / "s"
    assert _study(out, "--workers", 1).returncode == 0
    full = np.load(out / "variance.npz")["qhyst_variance"]
    tasks = out / "tasks"
    (tasks / "qhyst-seed-4.pkl").unlink()
    (tasks / "qhyst-noise-free.pkl").unlink()
    (out / "variance.npz").unlink()
    kept = {p.name: p.stat().st_mtime_ns for p in tasks.glob("*.pkl")}
    proc = pdtm("study", "error-growth", CONFIG, "--runs", 4, "--duration", 1.5, "--building", "qhyst", "--seed", 3,
                "--resume", out, "--quiet", "--workers", 1)
    assert proc.returncode == 0, proc.stderr
    assert {p.name: p.stat().st_mtime_ns for p in tasks.glob("*.pkl") if p.name in kept} == kept
    assert (tasks / "qhyst-seed-4.pkl").exists() and (tasks / "qhyst-noise-free.pkl").exists()
    np.testing.assert_array_equal(np.load(out / "variance.npz")["qhyst_variance"], full)
    other = pdtm("study", "error-growth", CONFIG, "--runs", 5, "--duration", 1.5, "--building", "qhyst", "--seed", 3,
                 "--resume", out, "--quiet")
    assert other.returncode == 2 and "runs" in other.stderr and len(other.stderr.strip().splitlines()) == 1
    again = _study(out)  # the same --out without --resume: refused, it holds partial results
    assert again.returncode == 2 and "--resume" in again.stderr


def test_study_on_a_separate_scheduler_and_worker(tmp_path):
    """`dask scheduler` and `dask worker` as processes of their own on 127.0.0.1: --scheduler runs the study
    there, with the local study's result; an address where no scheduler answers is a one-line error."""
    dask = Path(sys.executable).with_name("dask")
    sched_file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(sched_file)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 60
        while not sched_file.exists():
            assert time.monotonic() < deadline and procs[0].poll() is None
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        procs.append(subprocess.Popen([str(dask), "worker", address, "--nworkers", "1", "--nthreads", "1", "--host",
                                       "127.0.0.1", "--no-dashboard"], cwd=ROOT, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL))
        remote = _study(tmp_path / "remote", "--scheduler", address)
        assert remote.returncode == 0, remote.stderr
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    local = _study(tmp_path / "local", "--workers", 1)
    assert local.returncode == 0, local.stderr
    np.testing.assert_array_equal(np.load(tmp_path / "remote" / "variance.npz")["qhyst_variance"],
                                  np.load(tmp_path / "local" / "variance.npz")["qhyst_variance"])
    gone = _study(tmp_path / "nowhere", "--scheduler", "tcp://127.0.0.1:9", timeout=60)
    assert gone.returncode == 2 and "no Dask scheduler answers" in gone.stderr
    assert len(gone.stderr.strip().splitlines()) == 1 and not (tmp_path / "nowhere").exists()
