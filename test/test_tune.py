"""`pdtm tune`: the Pareto front of lab time against accuracy over the AC gains and the schedule (issue 14)."""
import csv
import json

import pytest
import yaml

from conftest import CONFIG, pdtm
from pdtm_ros.analysis.tune import Constraints, Schedule, evaluate_candidate
from pdtm_ros.params.config import load_config

SHORT = ["--duration", "0.3", "--popsize", "1", "--maxiter", "1", "--workers", "2", "--quiet"]


def _rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def _num(row, key):
    return float(row[key])


def test_front_is_monotone_feasible_reproducible_and_the_tuned_config_passes_check(tmp_path):
    out = tmp_path / "tune"
    proc = pdtm("tune", CONFIG, *SHORT, "--schedule", "16+32", "--schedule", "32+48", "--schedule", "64+96",
                "--out", out, timeout=600)
    assert proc.returncode == 0, proc.stderr
    rows = _rows(out / "pareto.csv")
    # 1 shipped + 3 schedules x (5 members x 2 generations): differential evolution's population is >= 5
    assert len(rows) == 1 + 3 * 10
    front = sorted((r for r in rows if r["on_front"] == "1"), key=lambda r: _num(r, "lab_time_s"))
    assert front, proc.stdout
    feasible = [r for r in rows if r["status"] == "feasible"]
    # monotone: more lab time never costs accuracy, and no feasible point beats a front point on both
    times, errs = [_num(r, "lab_time_s") for r in front], [_num(r, "error_pct") for r in front]
    assert times == sorted(times) and all(a > b for a, b in zip(errs, errs[1:]))
    for f in front:
        assert not any(_num(r, "lab_time_s") <= _num(f, "lab_time_s") and _num(r, "error_pct") < _num(f, "error_pct")
                       for r in feasible)
    # every front point meets the constraints (the defaults: (5) margin 1.5, rho 0.98, 0.8 of every limit)
    for r in front:
        assert r["status"] == "feasible" and r["reason"] == ""
        assert min(_num(r, f"margin5_floor{i}") for i in (1, 2)) >= 1.5
        assert _num(r, "spectral_radius") <= 0.98
        assert _num(r, "settling_time_s") <= _num(r, "step_time_s")
        assert r["valve_saturated_ticks"] == "0" and r["stroke_exceeded_ticks"] == "0"
        for lim in ("displacement", "force", "tracking_error", "current"):
            assert max(_num(r, f"interlock_{lim}_fraction_floor{i}") for i in (1, 2)) <= 0.8
        assert _num(r, "error_pct") == max(_num(r, f"rms_error_pct_floor{i}") for i in (1, 2))
    # a front point's figures are those of its own test, evaluated here again directly
    cfg = load_config(CONFIG)
    cfg = cfg.replace(pdtc={"motion.duration": 0.3})
    r = front[0]
    direct = evaluate_candidate(cfg, Schedule(int(r["ramp_ticks"]), int(r["hold_ticks"])),
                                [_num(r, "gd_floor1"), _num(r, "gd_floor2")],
                                [_num(r, "gf_floor1"), _num(r, "gf_floor2")], Constraints(), (1, 2))
    assert direct.status == "feasible" and direct.error == pytest.approx(_num(r, "error_pct"), rel=1e-12)
    # the chosen point (objective time: the shortest test at least as accurate as the shipped gains)
    doc = json.loads((out / "tune.json").read_text())
    shipped, chosen = doc["shipped"], doc["chosen"]
    assert chosen["on_front"] and chosen["status"] == "feasible"
    assert shipped["status"] == "feasible", shipped  # the shipped gains meet the default constraints
    assert chosen["error"] <= shipped["error"] and chosen["lab_time_s"] <= shipped["lab_time_s"]
    # its params file: the config's own test (whole motion) with the tuned gains and schedule; pdtm check accepts it
    tuned = yaml.safe_load((out / "tuned.yaml").read_text())
    ac = tuned["actuator_controller"]["ros__parameters"]
    assert ac["gd"] == pytest.approx(chosen["gd"], rel=1e-12) and ac["gf"] == pytest.approx(chosen["gf"], rel=1e-12)
    shared = tuned["/**"]["ros__parameters"]
    assert round(shared["ramp_time"] * 1024) == chosen["schedule"]["ramp_ticks"]
    assert tuned["pdtc"]["ros__parameters"]["motion"]["duration"] == 20.0
    check = pdtm("check", out / "tuned.yaml")
    assert check.returncode == 0, check.stderr
    summary = (out / "summary.md").read_text()
    for text in ("shipped", "tuned", "lab time", "RMS error", "peak error", "tracking error", "margin",
                 "settling time"):
        assert text in summary
    assert (out / "pareto.png").stat().st_size > 10_000


def test_a_config_with_no_feasible_point_is_refused_and_nothing_is_written(tmp_path):
    cfg = yaml.safe_load(CONFIG.read_text())
    # a 10 um tracking-error interlock: the transducer noise alone (5 um sigma) comes near it on every test
    cfg["actuator_controller"]["ros__parameters"]["limits"]["tracking_error"] = [1.0e-5, 1.0e-5]
    path = tmp_path / "tight.yaml"
    path.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "none"
    proc = pdtm("tune", path, *SHORT, "--schedule", "32+64", "--gain-span", "2", "--out", out, timeout=600)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    # the one error line ends the output; on a loaded machine the local cluster's workers may log a missed
    # heartbeat while it shuts down (distributed's own ERROR lines, not pdtm's)
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.startswith("pdtm")]
    assert len(lines) == 1 and proc.stderr.strip().splitlines()[-1] == lines[0]
    assert lines[0].startswith("pdtm: error:") and "no feasible point" in lines[0] and "tracking_error" in lines[0]
    assert not out.exists()


@pytest.mark.parametrize("args, says", [
    (["--floors", "3"], "unknown floor 3"),
    (["--floors", "one"], "--floors"),
    (["--max-step-time", "0.01", "--schedule", "32+64"], "every candidate schedule's step takes longer"),
    (["--max-error", "-1"], "--max-error"),
    (["--margin5", "0.9"], "--margin5"),
    (["--rho-max", "1.2"], "--rho-max"),
    (["--limit-fraction", "0"], "--limit-fraction"),
    (["--schedule", "0+64"], "--schedule"),
    (["--ac", "ideal"], "--ac"),
])
def test_bad_arguments_get_one_line_and_exit_2_with_nothing_written(tmp_path, args, says):
    out = tmp_path / "bad"
    proc = pdtm("tune", CONFIG, *SHORT, *args, "--out", out)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pdtm: error:") and says in lines[0], lines
    assert not out.exists()
