"""`pdtm sweep`: the reference test over a grid of parameters, as Dask tasks (issue 13)."""
import csv
import json

import numpy as np
import pytest

from conftest import CONFIG, pdtm
from pdtm_ros.params.config import load_config
from pdtm_ros.analysis.sweep import evaluate_point, parse_params, point_config


def _rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def _sampled_spectral_radius(cfg, gd: float) -> float:
    """max |eig| of the servo-rate loop as the emulator samples it (core/loop_design.sampled_loop: the AC one
    period behind, the exchange once per tick) for the specimen, actuators and force gain of ``cfg`` and the
    displacement gain ``gd`` on every floor, at the config's servo rate."""
    from pdtm_ros.core.loop_design import sampled_loop
    from pdtm_ros.params import assembly

    b, a = assembly.make_building(cfg), assembly.actuator_params(cfg)
    gf = cfg.sections["actuator_controller"]["gf"]
    ad, _bd = sampled_loop(b.M, b.C, b.K, a, [gd] * cfg.n_floors, gf, 1.0 / cfg.shared["servo_rate_hz"])
    return float(np.abs(np.linalg.eigvals(ad)).max())


def test_one_parameter_sweep_on_two_workers_refuses_a_point_that_breaks_condition_5(tmp_path):
    out = tmp_path / "gd"
    proc = pdtm("sweep", CONFIG, "--param", "actuator_controller.gd=20:100:5", "--duration", 0.5, "--workers", 2,
                "--out", out, "--quiet")
    assert proc.returncode == 0, proc.stderr
    rows = _rows(out / "sweep.csv")
    assert [float(r["actuator_controller.gd"]) for r in rows] == [20.0, 40.0, 60.0, 80.0, 100.0]
    assert [r["status"] for r in rows] == ["ok"] * 4 + ["refused"]
    assert "condition (5)" in rows[-1]["reason"] and "refused" in proc.stdout
    assert rows[-1]["rms_error_pct_floor1"] == ""  # not run
    cfg = load_config(CONFIG)
    kh_gf = cfg.sections["hydraulic_actuators"]["kh"][0] * cfg.sections["actuator_controller"]["gf"][0]
    for r in rows[:4]:
        gd = float(r["actuator_controller.gd"])
        assert float(r["margin5_floor1"]) == pytest.approx(kh_gf / gd, rel=1e-12)
        # the spectral radius of the emulated servo-rate loop with the point's gain, computed here (as test_plant)
        assert float(r["spectral_radius"]) == pytest.approx(_sampled_spectral_radius(cfg, gd), rel=1e-12), gd
        assert float(r["lab_time_s"]) == pytest.approx(49 * 160 / 1024)  # 0.5 s at T_e = 0.01 s: 49 steps
    # a point's figures are those of its own test, run here directly
    cfg = cfg.replace(pdtc={"motion.duration": 0.5})
    params = parse_params(["actuator_controller.gd=20:100:5"])
    pcfg, reason = point_config(cfg, params, (40.0,))
    assert reason == ""
    direct = evaluate_point(pcfg, "realistic")
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["points"][1]["metrics"] == json.loads(json.dumps(direct))
    assert doc["points"][4]["status"] == "refused" and "metrics" not in doc["points"][4]
    # towards the boundary of (5) the sampled loop's spectral radius nears 1 and the error against the
    # ideal-AC test grows (at the start of El Centro the motion is tiny: the noise weighs heavily)
    rho = [float(r["spectral_radius"]) for r in rows[:4]]
    rms = [float(r["rms_error_pct_floor1"]) for r in rows[:4]]
    assert rho == sorted(rho) and rms == sorted(rms)
    assert (out / "sweep.png").stat().st_size > 10_000


def test_two_parameter_sweep_gives_a_heat_map_in_grid_order(tmp_path):
    out = tmp_path / "grid"
    proc = pdtm("sweep", CONFIG, "--param", "actuator_controller.gd=20:40:2", "--param", "/**.hold_time=0.0625:0.125:3",
                "--metric", "tracking_error_peak", "--duration", 0.3, "--out", out, "--quiet")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((out / "sweep.json").read_text())
    assert [tuple(p["values"].values()) for p in doc["points"]] == [
        (20.0, 0.0625), (20.0, 0.09375), (20.0, 0.125), (40.0, 0.0625), (40.0, 0.09375), (40.0, 0.125)]
    assert all(p["status"] == "ok" for p in doc["points"])
    lab = [p["metrics"]["lab_time_s"] for p in doc["points"]]
    assert lab[0] < lab[1] < lab[2] and lab[:3] == lab[3:]  # the hold sets the lab time
    assert (out / "sweep.png").stat().st_size > 10_000 and doc["metric"] == "tracking_error_peak"


@pytest.mark.parametrize("param, message", [
    ("actuator_controller.gdx=10:60:11", "unknown key 'gdx'"),
    ("nosuch.gd=10:60:11", "unknown section 'nosuch'"),
    ("actuator_controller.gd=10:60:0", "empty range"),
    ("actuator_controller.gd=ten:60:11", "not numeric"),
    ("actuator_controller.gd=10:60:2.5", "whole number"),
    ("actuator_controller.gd", "expected KEY=START:STOP:COUNT"),
    ("pdtc.integrator=1:2:2", "not a numeric parameter"),
])
def test_bad_param_is_a_one_line_error_and_nothing_is_written(tmp_path, param, message):
    out = tmp_path / "bad"
    proc = pdtm("sweep", CONFIG, "--param", param, "--out", out, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pdtm: error: ") and message in lines[0], lines
    assert not out.exists()
