"""`pdtm analyze`: figures and metrics from rig bags and from `pdtm simulate` outputs."""
import json

import numpy as np
import pytest

from conftest import CONFIG, pdtm, pdtm_all
from pdtm_ros.analysis.analyze import load_run
from pdtm_ros.params.config import load_config


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("analysis")
    out = {f"sim-{ac}": base / f"sim-{ac}" for ac in ("ideal", "realistic")}
    pdtm_all(*[("simulate", CONFIG, "--duration", 4, "--ac", ac, "--out", base / f"sim-{ac}", "--quiet")
               for ac in ("ideal", "realistic")], check=True)
    return base, out


def _tracking_metrics_here(x_d, x_m, dt) -> dict:
    """J1-J3 (vRTHS benchmark) and TI (OpenFresco) as shared/reference/facts.md defines them, computed here
    with scipy: J1 the lag (0-49 samples) maximising the correlation of measured with desired displacement."""
    from scipy.integrate import trapezoid
    from scipy.stats import pearsonr

    n = len(x_d)
    corr = [pearsonr(x_d[:n - k], x_m[k:]).statistic for k in range(50)]
    e = x_m - x_d
    return {"J1_delay_s": int(np.argmax(corr)) * dt,
            "J2_rms_pct": 100 * np.sqrt(np.mean((e - e.mean()) ** 2)) / np.sqrt(np.mean((x_d - x_d.mean()) ** 2)),
            "J3_peak_pct": 100 * np.abs(e).max() / np.abs(x_d).max(),
            "TI_m2": 0.5 * (trapezoid(x_m, x_d) - trapezoid(x_d, x_m))}


def _global_errors_here(reference, response) -> dict:
    """The global RMS and peak errors of a floor's PDTC displacement against a reference run (%), as
    docs/outputs.md names them (J4-J9 of the vRTHS benchmark, shared/reference/facts.md): RMS(e)/RMS(ref) is
    the ratio of the vectors' 2-norms over the common steps, and the peaks'."""
    n = min(len(reference), len(response))
    ref, e = reference[:n], response[:n] - reference[:n]
    return {"rms_error_pct": 100 * np.linalg.norm(e) / np.linalg.norm(ref),
            "peak_error_pct": 100 * np.abs(e).max() / np.abs(ref).max()}


def _energy_here(hist, pdtc) -> dict:
    """The PsD equation's energy balance at the end of the run (J), from docs/outputs.md, computed here with
    scipy from the history and the config's pdtc section: input -∫(M ι a_g)·dd, kinetic ½vᵀMv, damping
    ∫(C v)·dd with C Rayleigh damping of modes 1 and n (ratio ζ), restoring ∫r·dd of the measured force (each
    integral by the trapezoidal rule over the steps, floor by floor); the balance error and its peak relative
    to the peak input; the restoring work per story split into the recoverable ½V²/k (story shear V, the
    PDTC's story stiffness k) and the hysteretic rest."""
    from scipy.integrate import cumulative_trapezoid
    from scipy.linalg import eigh

    d, v, ag, r = hist["d"], hist["v"], hist["ag"], hist["f_meas"]
    m = np.diag(pdtc["mass"])
    k1, k2 = pdtc["story_stiffness"]
    k = np.array([[k1 + k2, -k2], [-k2, k2]])
    w = np.sqrt(eigh(k, m, eigvals_only=True))  # rad/s, ascending
    zeta = pdtc["damping_ratio"]
    c = 2 * zeta * w[0] * w[-1] / (w[0] + w[-1]) * m + 2 * zeta / (w[0] + w[-1]) * k

    def work(force):  # J, at every step
        return sum(cumulative_trapezoid(force[:, i], d[:, i], initial=0.0) for i in range(d.shape[1]))

    e_in, e_d, e_r = work(-np.outer(ag, m @ np.ones(2))), work(v @ c.T), work(r)
    e_k = 0.5 * np.array([vn @ m @ vn for vn in v])
    err = e_in - (e_k + e_d + e_r)
    drift = np.column_stack([d[:, 0], d[:, 1] - d[:, 0]])
    shear = np.column_stack([r[:, 0] + r[:, 1], r[:, 1]])
    story_work = np.array([cumulative_trapezoid(shear[:, j], drift[:, j], initial=0.0)[-1] for j in range(2)])
    recoverable = 0.5 * shear[-1] ** 2 / np.array([k1, k2])
    return {"input": e_in[-1], "kinetic": e_k[-1], "damping": e_d[-1], "restoring": e_r[-1], "error": err[-1],
            "relative_error": np.abs(err).max() / np.abs(e_in).max(), "recoverable": recoverable.sum(),
            "hysteretic": (story_work - recoverable).sum(), "scale": np.abs(e_in).max(),
            "stories": [{"story": j + 1, "restoring": story_work[j], "recoverable": recoverable[j],
                         "hysteretic": story_work[j] - recoverable[j]} for j in range(2)]}


def test_analyze_simulate_output_against_ideal(runs):
    base, out = runs
    dest = base / "an-sim"
    proc = pdtm("analyze", out["sim-realistic"], "--against", out["sim-ideal"], "--out", dest, check=True)
    assert "J1" in proc.stdout and "RMS error" in proc.stdout
    metrics = json.loads((dest / "metrics.json").read_text())
    assert [t["floor"] for t in metrics["tracking"]] == [1, 2]
    with np.load(out["sim-realistic"] / "history.npz") as z:
        d_cmd, x_meas = z["servo_d_cmd"], z["servo_x_meas"]
    for i, t in enumerate(metrics["tracking"]):
        assert t["basis"] == "servo ticks"
        expected = _tracking_metrics_here(d_cmd[:, i], x_meas[:, i], 1.0 / 1024.0)
        assert t["J1_delay_s"] == expected["J1_delay_s"] > 0  # the realistic AC lags its command
        for key in ("J2_rms_pct", "J3_peak_pct", "TI_m2"):
            assert t[key] == pytest.approx(expected[key], rel=1e-9), key
        assert t["TI_m2"] < 0  # a lag: damping removed
    with np.load(out["sim-realistic"] / "history.npz") as z, np.load(out["sim-ideal"] / "history.npz") as ideal:
        hist, d_ideal = {k: z[k] for k in ("d", "v", "ag", "f_meas")}, ideal["d"]
    assert [g["floor"] for g in metrics["global_errors"]] == [1, 2]
    for i, g in enumerate(metrics["global_errors"]):
        expected = _global_errors_here(d_ideal[:, i], hist["d"][:, i])
        for key in ("rms_error_pct", "peak_error_pct"):
            assert g[key] == pytest.approx(expected[key], rel=1e-9), (g["floor"], key)
    energy = metrics["energy"]
    expected = _energy_here(hist, load_config(CONFIG).sections["pdtc"])
    tol = 1e-9 * expected["scale"]  # J: the terms' rounding, relative to the peak input energy
    for key in ("input", "kinetic", "damping", "restoring", "error", "recoverable", "hysteretic"):
        assert energy[key] == pytest.approx(expected[key], rel=1e-9, abs=tol), key
    assert energy["relative_error"] == pytest.approx(expected["relative_error"], rel=1e-6, abs=1e-12)
    assert energy["hysteretic_of_peak_input"] == pytest.approx(expected["hysteretic"] / expected["scale"], rel=1e-9,
                                                               abs=1e-12)
    for got, want in zip(energy["stories"], expected["stories"], strict=True):
        assert got["story"] == want["story"]
        for key in ("restoring", "recoverable", "hysteretic"):
            assert got[key] == pytest.approx(want[key], rel=1e-9, abs=tol), (got["story"], key)
    assert energy["relative_error"] < 0.01  # the PsD equation's energy balance closes within 1 %
    for name in ("displacement_tracking", "hysteresis", "valve_currents", "figure2", "energy"):
        assert (dest / f"{name}.png").stat().st_size > 10_000
    assert "| floor |" in (dest / "summary.md").read_text()


def test_against_reference_runs_the_ideal_ac_test_of_the_run(runs):
    """--against-reference rebuilds the run's own test from its result.json, runs it with the ideal AC and
    gives the same Figure 2 and global errors as --against an ideal-AC `pdtm simulate` of that test."""
    base, out = runs
    dest = base / "an-ref"
    run = out["sim-realistic"]
    _against, proc = pdtm_all(("analyze", run, "--against", out["sim-ideal"], "--out", base / "an-against"),
                              ("analyze", run, "--against-reference", "--out", dest), check=True)
    assert "ideal-AC reference" in proc.stdout and "RMS error" in proc.stdout
    ref = json.loads((dest / "reference-ideal" / "result.json").read_text())
    assert ref["ac"] == "ideal" and ref["steps"] == 399
    got = json.loads((dest / "metrics.json").read_text())
    want = json.loads((base / "an-against" / "metrics.json").read_text())
    assert got["against"] == "reference-ideal"
    assert got["global_errors"] == want["global_errors"]
    assert (dest / "figure2.png").stat().st_size > 10_000
    proc = pdtm("analyze", out["sim-realistic"], "--against", out["sim-ideal"], "--against-reference")
    assert proc.returncode == 2 and "not allowed with" in proc.stderr


def test_against_reference_needs_the_whole_test(runs, tmp_path):
    """An output without its test's parameters (an older pdtm's) is refused in one line, not guessed."""
    _base, out = runs
    old = tmp_path / "old"
    old.mkdir()
    (old / "history.npz").write_bytes((out["sim-ideal"] / "history.npz").read_bytes())
    result = json.loads((out["sim-ideal"] / "result.json").read_text())
    del result["params"]
    (old / "result.json").write_text(json.dumps(result))
    proc = pdtm("analyze", old, "--against-reference")
    assert proc.returncode == 2 and "whole test's parameters" in proc.stderr and "Traceback" not in proc.stderr


def _elastic_config(tmp_path):
    text = CONFIG.read_text()
    assert "hysteresis: [qhyst, qhyst]" in text
    cfg = tmp_path / "elastic.yaml"
    cfg.write_text(text.replace("hysteresis: [qhyst, qhyst]", "hysteresis: [elastic, elastic]"))
    return cfg


def test_energy_split_elastic_vs_qhyst(runs, tmp_path):
    """The restoring work splits into recoverable + hysteretic per story: an elastic building dissipates
    (almost) nothing, the Q-hyst building a large share of the input."""
    base, out = runs
    cfg = _elastic_config(tmp_path)
    acs = ("ideal", "realistic")
    pdtm_all(*[("simulate", cfg, "--duration", 4, "--ac", ac, "--out", tmp_path / f"el-{ac}", "--quiet") for ac in acs],
             check=True)
    pdtm_all(*[("analyze", tmp_path / f"el-{ac}", "--out", tmp_path / f"an-el-{ac}") for ac in acs],
             ("analyze", out["sim-realistic"], "--out", base / "an-qhyst"), check=True)
    energies = {f"elastic-{ac}": json.loads((tmp_path / f"an-el-{ac}" / "metrics.json").read_text())["energy"]
                for ac in acs}
    energies["qhyst-realistic"] = json.loads((base / "an-qhyst" / "metrics.json").read_text())["energy"]
    for e in energies.values():
        assert e["restoring"] == pytest.approx(e["recoverable"] + e["hysteretic"], rel=1e-9, abs=1e-6)
        assert e["restoring"] == pytest.approx(sum(s["restoring"] for s in e["stories"]), rel=1e-9, abs=1e-6)
        assert all(s["peak_recoverable"] > 0 for s in e["stories"])
    # ideal AC: only the instruments' noise (0.2 % of the input here)
    assert abs(energies["elastic-ideal"]["hysteretic_of_peak_input"]) < 0.01
    # realistic AC: also the load cells' inertia and damping share and the tracking error (about 3 %)
    assert abs(energies["elastic-realistic"]["hysteretic_of_peak_input"]) < 0.06
    qh = energies["qhyst-realistic"]
    assert qh["hysteretic_of_peak_input"] > 0.2
    assert qh["stories"][0]["hysteretic"] > 0 and qh["stories"][0]["hysteretic"] > 10 * qh["stories"][0]["recoverable"]


@pytest.mark.batch_runs("rig-ideal", "rig-realistic")
def test_figure2_from_two_real_bags(runs, batch_runs, reference):
    """The session's two 0.3 s sim rigs (conftest's batch runs, shared with test_rig.py)."""
    base, _out = runs
    for ac in ("ideal", "realistic"):
        proc, _rig = batch_runs[f"rig-{ac}"]
        assert proc.returncode == 0, proc.stderr
    rig_ideal, rig_realistic = batch_runs["rig-ideal"][1], batch_runs["rig-realistic"][1]
    dest = base / "an-rig"
    # the bag carries its whole test (the recorder stores the params file): the ideal-AC reference run of it
    # equals the ideal-AC rig (bit-identical, so the same global errors)
    pdtm_all(("analyze", rig_realistic, "--against", rig_ideal, "--out", dest),
             ("analyze", rig_realistic, "--against-reference", "--out", base / "an-rig-ref"), check=True)
    metrics = json.loads((dest / "metrics.json").read_text())
    assert (dest / "figure2.png").stat().st_size > 10_000
    assert metrics["steps"] == 29
    ref = json.loads((base / "an-rig-ref" / "metrics.json").read_text())
    for g, r in zip(metrics["global_errors"], ref["global_errors"]):
        assert g["rms_error_pct"] == pytest.approx(r["rms_error_pct"], rel=1e-9)
        assert g["peak_error_pct"] == pytest.approx(r["peak_error_pct"], rel=1e-9)
    # the servo series rebuilt from the bag equal those the reference run keeps
    rig, ref = load_run(rig_realistic), load_run(reference("0.3", "realistic")[2])
    n = len(ref.servo["t"])
    for key in ("d_cmd", "x_meas", "u"):
        np.testing.assert_array_equal(rig.servo[key][:n], ref.servo[key], err_msg=key)


def test_analyze_rejects_what_is_not_a_run(tmp_path):
    proc = pdtm("analyze", tmp_path)
    assert proc.returncode == 2 and "neither a `pdtm simulate` output" in proc.stderr
