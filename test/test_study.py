"""The error-growth Monte Carlo (pdtm study error-growth)."""
import json

import numpy as np
import pytest

from conftest import CONFIG, batch_run, pdtm
from pdtm_ros.params.config import load_config
from pdtm_ros.analysis.study import _with, error_growth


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
