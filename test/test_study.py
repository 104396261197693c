"""The error-growth Monte Carlo (pdtm study error-growth)."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import CONFIG, ROOT, batch_run, batch_scenario, pdtm
from pdtm_ros.params.config import load_config
from pdtm_ros.analysis.study import _with, error_growth


def test_study_writes_metrics_plot_and_variances(tmp_path):
    out = tmp_path / "study"
    proc = pdtm("study", "error-growth", CONFIG, "--runs", 4, "--duration", 1, "--ac", "ideal", "--out", out,
                "--quiet", check=True)
    assert "var ~ n^p" in proc.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["buildings"]) == {"qhyst", "elastic"} and metrics["runs"] == 4
    from scipy.stats import linregress

    variances = np.load(out / "variance.npz")
    for kind, res in metrics["buildings"].items():
        assert [f["floor"] for f in res["fit"]] == [1, 2]
        var = variances[f"{kind}_variance"]
        for i, fit in enumerate(res["fit"]):  # var ~ c n^p over the steps with a variance, fitted here again
            n = np.arange(len(var))
            ok = (n > 0) & (var[:, i] > 0)
            line = linregress(np.log(n[ok]), np.log(var[ok, i]))
            assert fit["p"] == pytest.approx(line.slope, rel=1e-9) and fit["r2"] == pytest.approx(line.rvalue ** 2,
                                                                                                   rel=1e-9), fit
    var = variances["qhyst_variance"]
    assert var.shape == (100, 2)
    assert np.all(var[0] == 0.0) and np.all(var[-1] > 0.0)
    assert (out / "error_growth.png").stat().st_size > 10_000


def test_noise_free_runs_have_no_error_variance():
    """With the noise switched off every run is the noise-free test: the study's error is exactly zero."""
    cfg = _with(load_config(CONFIG), noise=False)
    cfg = cfg.replace(pdtc={"motion.duration": 0.5})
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
    cfg = cfg.replace(pdtc={"motion.duration": 0.3})
    ref = error_growth(cfg, runs=2, seed=5, buildings=("qhyst",), workers=1)["buildings"]["qhyst"]["variance"]
    assert var.shape == ref.shape == (30, 2) and np.all(ref[-1] > 0)
    np.testing.assert_allclose(var, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


# --------------------------------------------------------------------------- #
# the study protocol (pdtm_ros.core.error_growth) against known cases
# --------------------------------------------------------------------------- #

from scipy.stats import chi2  # noqa: E402

from pdtm_ros.params import assembly  # noqa: E402
from pdtm_ros.core import error_growth as eg  # noqa: E402

PAPER = ROOT / "config" / "paper_two_story.yaml"


@pytest.mark.parametrize("p", (0.0, 0.5, 1.0, 1.5, 3.0))
def test_envelope_fit_recovers_the_exponent_of_an_oscillating_curve(p):
    """var = n^p (1 + 0.8 sin^2(pi n / 19)): the oscillation (period 19 steps, the blocks 38) is left out,
    the trend's exponent is found."""
    n = np.arange(2001)
    var = (np.maximum(n, 1) ** p * (1.0 + 0.8 * np.sin(np.pi * n / 19.0) ** 2))[:, None]
    for window in eg.WINDOWS:
        fit, = eg.fit_growth(var, 38, window)
        assert fit["p"] == pytest.approx(p, abs=0.05), (window, fit)
        assert fit["r2"] > 0.999 or p == 0.0
    assert eg.fit_growth(var, 38, "late")[0]["n0"] == 38


def test_bootstrap_ci_of_a_random_walk_and_of_white_noise():
    """Errors that are a random walk have var = n sigma^2 (p = 1); white errors do not grow (p = 0): each
    CI holds its p, and neither holds the other's."""
    rng = np.random.default_rng(3)
    white = rng.normal(size=(120, 381, 2))
    walk = np.cumsum(white, axis=1)
    for err, p in ((walk, 1.0), (white, 0.0)):
        low, high = eg.bootstrap_exponents(err, 38, resamples=200, seed=1)
        assert np.all(low < p) and np.all(p < high), (p, low, high)
        assert np.all(high - low < 0.5)


def _linear_cfg(path, damping=None, duration=3.0):
    """The config's elastic building, ideal instruments but the load cells' white noise (no quantisation)."""
    cfg = _with(load_config(path), "elastic")
    pdtc = {"motion.duration": duration} if damping is None else {"motion.duration": duration, "damping_ratio": damping}
    return cfg.replace(pdtc=pdtc, building={"force.bits": 0, "displacement.bits": 0})


def test_closed_form_slope_is_the_linear_models_growth():
    """Undamped explicit Newmark, elastic building, white load-cell noise: the exact variance (covariance
    propagated through the integrator's own step) grows by the closed-form slope per step."""
    cfg = _linear_cfg(PAPER)
    m, _c, k = assembly.pdtc_matrices(cfg)
    dt = cfg.shared["time_step"]
    noise = np.diag(np.square(cfg.sections["building"]["force.sigma"]))
    steps, period = 4000, eg.period_steps(m, k, dt)
    var = eg.linear_error_variance(assembly.make_integrator_from(cfg), k, noise, steps)
    slope = eg.undamped_variance_slope(m, k, dt, noise)
    late, mid = var[-period:].mean(axis=0), var[steps // 2 - period // 2: steps // 2 + period // 2].mean(axis=0)
    np.testing.assert_allclose((late - mid) / (steps - period / 2 - steps // 2 + 0.5), slope, rtol=5e-3)
    assert all(f["p"] == pytest.approx(1.0, abs=0.01) for f in eg.fit_growth(var, period, "late"))
    # the start-up transient: a force error integrated twice, var ~ n^3 over the first steps
    assert eg.power_law_fit(np.arange(1, 6), var[1:6, 0])["p"] > 2.5


def test_undamped_ideal_study_matches_the_closed_form():
    """The paper's PDTC (no numerical damping), elastic building, ideal AC: the Monte Carlo variance is
    the linear model's within its sampling error ((runs - 1) var_MC / var is chi-square with runs - 1
    degrees of freedom: Gaussian errors), and the late window's CI on p holds 1."""
    runs = 60
    cfg = _linear_cfg(PAPER)
    study = error_growth(cfg, runs=runs, ac="ideal", buildings=("elastic",), workers=2, bootstrap=300)
    res = study["buildings"]["elastic"]
    var = res["variance"]
    m, _c, k = assembly.pdtc_matrices(cfg)
    noise = np.diag(np.square(cfg.sections["building"]["force.sigma"]))
    exact = eg.linear_error_variance(assembly.make_integrator_from(cfg), k, noise, len(var) - 1)
    lo, hi = chi2.ppf([0.0005, 0.9995], runs - 1) / (runs - 1)
    period = res["growth"]["period_steps"]
    for n in (period, len(var) // 2, len(var) - 1):
        ratio = var[n] / exact[n]
        assert np.all((lo < ratio) & (ratio < hi)), (n, ratio, lo, hi)
    for f in res["growth"]["late"]:
        assert f["p_ci"][0] < 1.0 < f["p_ci"][1], f
    slope = eg.undamped_variance_slope(m, k, cfg.shared["time_step"], noise)
    assert np.all(np.abs(exact[-1] / (slope * (len(var) - 1)) - 1.0) < 0.1)
    # the force noise recovered from the errors is the load cells' own: white, 200 N, independent
    cov, lag1 = eg.effective_force_noise(res["errors"], m, k, np.zeros_like(k), cfg.shared["time_step"])
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), cfg.sections["building"]["force.sigma"], rtol=0.02)
    assert abs(cov[0, 1]) < 0.02 * cov[0, 0] and abs(lag1) < 0.02


def test_numerical_damping_makes_the_variance_saturate():
    """The shipped 5 % Rayleigh damping, elastic building, ideal AC: the error system is asymptotically
    stable, its variance tends to a constant, and over the late window of a 10 s test p's CI lies below 0.5."""
    cfg = _linear_cfg(CONFIG, duration=10.0)
    assert cfg.sections["pdtc"]["damping_ratio"] == 0.05
    study = error_growth(cfg, runs=30, ac="ideal", buildings=("elastic",), workers=2, bootstrap=300)
    for f in study["buildings"]["elastic"]["growth"]["late"]:
        assert f["p_ci"][1] < 0.5, f


def test_equivalent_stiffness_and_damping_of_a_known_loop():
    """A loop that answers the command c with (K + dK) c + C (c_n - c_n-1) / T_e: the regression finds dK
    and C, and C = Rayleigh 5 % gives 5 % on both modes."""
    cfg = load_config(CONFIG)
    m, c_ray, k = assembly.pdtc_matrices(cfg)
    np.testing.assert_allclose(eg.modal_damping_ratios(m, k, c_ray), [0.05, 0.05], rtol=1e-9)
    dt = 0.01
    rng = np.random.default_rng(2)
    cmd = np.cumsum(rng.normal(0.0, 1e-4, (2001, 2)), axis=0)
    dk = -0.1 * k
    force = cmd @ (k + dk).T
    force[1:] += np.diff(cmd, axis=0) / dt @ (0.01 * c_ray).T
    got_dk, got_c, resid = eg.equivalent_stiffness_damping(cmd, force, k, dt)
    np.testing.assert_allclose(got_dk, dk, atol=1e-6 * np.abs(k).max())
    np.testing.assert_allclose(eg.modal_damping_ratios(m, k, got_c), [5e-4, 5e-4], rtol=1e-6)
    assert resid < 1e-9


# ----------------------------------------------------------------------------------- on Dask (issue 13)
def _study(out, *extra, runs=4, duration=1.5, timeout=300):
    return pdtm("study", "error-growth", CONFIG, "--runs", runs, "--duration", duration, "--building", "qhyst",
                "--seed", 3, "--out", out, "--quiet", *extra, timeout=timeout)


@pytest.fixture(scope="module")
def one_worker_study(tmp_path_factory) -> Path:
    """The output of _study on a local cluster of one worker (the tests below compare with it; copy it to
    change it)."""
    out = tmp_path_factory.mktemp("study") / "one"
    one = _study(out, "--workers", 1)
    assert one.returncode == 0, one.stderr
    return out


def test_one_and_two_workers_give_the_same_study(tmp_path, one_worker_study):
    """Seeded per task and merged in task order: the variances do not depend on the number of workers."""
    two = _study(tmp_path / "two", "--workers", 2)
    assert two.returncode == 0, two.stderr
    a = np.load(one_worker_study / "variance.npz")["qhyst_variance"]
    b = np.load(tmp_path / "two" / "variance.npz")["qhyst_variance"]
    assert a.shape == (150, 2) and np.all(a[-1] > 0)
    np.testing.assert_array_equal(a, b)
    # every run's result was written as it came: the noise-free test and the 4 seeds
    assert sorted(p.name for p in (tmp_path / "two" / "tasks").glob("*.pkl")) == sorted(
        ["qhyst-noise-free.pkl"] + [f"qhyst-seed-{s}.pkl" for s in range(3, 7)])


@batch_scenario("study-worker-killed", cost=1.0)
def _a_worker_killed_mid_study_loses_nothing(tmp_path, _env):
    """(Two local studies: load-independent results, so in the session's batch.)"""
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


@pytest.mark.batch_runs("study-worker-killed")
def test_a_worker_killed_mid_study_loses_nothing(batch_runs):
    """SIGKILL one of the two workers once results come in: Dask runs its tasks again, the study
    completes with the variances of an undisturbed one (the scenario above)."""
    batch_runs["study-worker-killed"]


def test_a_stopped_study_resumes_with_the_runs_it_has(tmp_path, one_worker_study):
    """--resume OUT runs only the missing tests (the others' files are not rewritten) and ends with the
    uninterrupted study's result; other options than the stopped study's are refused."""
    out = tmp_path / "s"
    shutil.copytree(one_worker_study, out)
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


@batch_scenario("study-scheduler", cost=1.5)
def _study_on_a_separate_scheduler_and_worker(tmp_path, _env):
    """(Dask processes, a study, and a 10 s wait for a scheduler that is not there: in the session's batch.)"""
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
    gone = _study(tmp_path / "nowhere", "--scheduler", "tcp://127.0.0.1:9", timeout=300)  # (a hang guard)
    return tmp_path / "remote", gone, tmp_path / "nowhere"


@pytest.mark.batch_runs("study-scheduler")
def test_study_on_a_separate_scheduler_and_worker(batch_runs, one_worker_study):
    """`dask scheduler` and `dask worker` as processes of their own on 127.0.0.1: --scheduler runs the study
    there, with the local study's result; an address where no scheduler answers is a one-line error."""
    remote, gone, nowhere = batch_runs["study-scheduler"]
    np.testing.assert_array_equal(np.load(remote / "variance.npz")["qhyst_variance"],
                                  np.load(one_worker_study / "variance.npz")["qhyst_variance"])
    assert gone.returncode == 2 and "no Dask scheduler answers" in gone.stderr
    assert len(gone.stderr.strip().splitlines()) == 1 and not nowhere.exists()
