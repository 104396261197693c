#!/usr/bin/env python
"""The error-growth study's measurements (docs/validation.md, "The paper's error growth"): p with its bootstrap 95 % CI.

For the paper's PDTC (config/paper_two_story.yaml: no numerical damping) and the shipped default
(config/two_story_qhyst.yaml: 5 % Rayleigh), each with the ideal and the realistic AC, the elastic and
the Q-hyst building, the whole configured test (20 s of El Centro): the Monte Carlo of `pdtm study
error-growth` (core/error_growth.py: envelope fit over the late window, n >= one natural period, and
the whole test).  Then, for the elastic building and the paper's PDTC, the linear model:

* ideal AC: the exact variance of the linear error system (load-cell noise only) against the Monte
  Carlo, and the closed-form slope;
* realistic AC: the stiffness and damping the servo loop adds at the PsD rate (regression of the
  noise-free run's end-of-hold force on the command and its increment), the equivalent damping ratio
  per mode, the force noise it feeds the PDTC (recovered from the errors), and the linear model with
  them against the Monte Carlo variance (and the same model without the added damping).

Usage: ``.venv/bin/python bench/bench_error_growth.py [--runs-ideal 100] [--runs-realistic 50]
[--ac ideal|realistic|both] [--configs paper|default|both] [--building elastic|qhyst|both] [--out DIR]
[--duration S] [--json FILE]``.  Not a test, and a long one with the defaults (every realistic run is a
whole reference test): use fewer runs and a shorter --duration for a quick look.  Writes each study's
metrics.json / error_growth.png under DIR (default bags/bench-error-growth).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchjson import Figures, add_json_argument  # noqa: E402
from pdtm_ros.params import assembly  # noqa: E402
from pdtm_ros.params.config import load_config  # noqa: E402
from pdtm_ros.core import error_growth as eg  # noqa: E402
from pdtm_ros.core.psd_test import run  # noqa: E402
from pdtm_ros.analysis.study import _with, error_growth, write_study  # noqa: E402

CONFIGS = {"paper (undamped PDTC)": ROOT / "config" / "paper_two_story.yaml",
           "default (5 % Rayleigh)": ROOT / "config" / "two_story_qhyst.yaml"}


def fmt(growth: dict) -> str:
    out = []
    for w in eg.WINDOWS:
        parts = []
        for f in growth[w]:
            lo, hi = f["p_ci"]
            ci = f" [{lo:.2f}, {hi:.2f}]" if lo is not None else " [CI -]"
            parts.append(f"{f['p']:.2f}{ci} (R² {f['r2']:.2f})" if f["p"] is not None else "-")
        out.append(f"{w} n>={growth[w][0]['n0']}: " + " / ".join(parts))
    return "; ".join(out)


def pstr(fit: dict) -> str:
    return "-" if fit["p"] is None else f"{fit['p']:.3f}"


def ratio_line(pred: np.ndarray, mc: np.ndarray, n0: int) -> str:
    r = pred[n0:] / mc[n0:]
    q = np.percentile(r, [10, 50, 90], axis=0)
    return " / ".join(f"median {q[1, i]:.2f} (10-90 % {q[0, i]:.2f}-{q[2, i]:.2f})" for i in range(r.shape[1]))


def add_growth(figs: Figures, what: str, growth: dict) -> None:
    for w in eg.WINDOWS:
        for i, f in enumerate(growth[w]):
            figs.add(f"{what}, p {w}, floor {i + 1}", f["p"], "")
            figs.add(f"{what}, p {w}, floor {i + 1}, 95 % CI low", f["p_ci"][0], "")
            figs.add(f"{what}, p {w}, floor {i + 1}, 95 % CI high", f["p_ci"][1], "")


def model_checks(ac: str, cfg, study, figs: Figures) -> None:
    """The linear model against the Monte Carlo of the elastic building with the paper's (undamped) PDTC."""
    res = study["buildings"]["elastic"]
    mc, err, n0 = res["variance"], res["errors"], res["growth"]["period_steps"]
    m, _c, k = assembly.pdtc_matrices(cfg)
    dt = cfg.shared["time_step"]
    integ = assembly.make_integrator_from(cfg)
    steps = len(mc) - 1
    sigma_f = np.diag(np.square(cfg.sections["building"]["force.sigma"]))
    if ac == "ideal":
        exact = eg.linear_error_variance(integ, k, sigma_f, steps)
        slope = eg.undamped_variance_slope(m, k, dt, sigma_f)
        print(f"\nideal AC, elastic, undamped PDTC: exact linear model / Monte Carlo, n >= {n0}: "
              f"{ratio_line(exact, mc, n0)}")
        print(f"  closed-form slope {slope} m²/step; exact var at the end / (slope n): "
              f"{exact[-1] / (slope * steps)}; model p: "
              + ", ".join(pstr(f) for f in eg.fit_growth(exact, n0, 'late')), flush=True)
        for i, v in enumerate(np.atleast_1d(slope)):
            figs.add(f"closed-form variance slope, floor {i + 1}", v, "m²/step")
        for i, f in enumerate(eg.fit_growth(exact, n0, "late")):
            figs.add(f"exact linear model, p late, floor {i + 1}", f["p"], "")
        return
    base_cfg = _with(cfg, "elastic", noise=False)
    hist, _wall = run(assembly.make_test(base_cfg, "realistic"), "realistic", keep_servo=False)
    dk, c_rate, resid = eg.equivalent_stiffness_damping(hist.d_cmd, hist.f_meas, k, dt)
    zeta = eg.modal_damping_ratios(m, k + dk, c_rate)
    _dk_x, c_x, _r = eg.equivalent_stiffness_damping(hist.d_cmd, hist.x_true @ k.T, k, dt)
    w_eff = np.sqrt(np.linalg.eigvals(np.linalg.solve(m, k + dk)).real)
    w_0 = np.sqrt(np.linalg.eigvals(np.linalg.solve(m, k)).real)
    print(f"\nrealistic AC, elastic, undamped PDTC, noise-free run: f_end_of_hold - K c = dK c + C (c_n - c_n-1)/T_e "
          f"(residual {100 * resid:.3f} % of rms f)")
    print(f"  dK = {dk.round(-3).tolist()} N/m: frequencies {np.sort(w_0).round(3)} -> {np.sort(w_eff).round(3)} rad/s")
    print(f"  C = {c_rate.round(1).tolist()} N s/m: equivalent damping ratio per mode {zeta.round(5)} "
          f"(from K x_true alone: {eg.modal_damping_ratios(m, k, c_x).round(6)}: the damping is in the "
          f"load cell's reading of the specimen's own damping and inertia at the end of the hold)")
    for i, z in enumerate(zeta):
        figs.add(f"realistic AC: equivalent damping ratio, mode {i + 1}", z, "")
    cov, lag1 = eg.effective_force_noise(err, m, k + dk, c_rate, dt)
    print(f"  force noise fed to the PDTC: std {np.sqrt(np.diag(cov)).round(1)} N (load cells alone "
          f"{np.sqrt(np.diag(sigma_f))}), correlation {cov[0, 1] / np.sqrt(cov[0, 0] * cov[1, 1]):.2f}, "
          f"lag-1 autocorrelation {lag1:.2f}")
    pred = eg.linear_error_variance(integ, k + dk, cov, steps, c_rate=c_rate)
    pred0 = eg.linear_error_variance(integ, k + dk, cov, steps)
    print(f"  linear model with that damping / Monte Carlo, n >= {n0}: {ratio_line(pred, mc, n0)}")
    print(f"  the same model without it / Monte Carlo:              {ratio_line(pred0, mc, n0)}")
    for name, v in (("with", pred), ("without", pred0)):
        print(f"  model {name} the damping: p " + "; ".join(
            f"{w} " + "/".join(pstr(f) for f in eg.fit_growth(v, n0, w)) for w in eg.WINDOWS), flush=True)
        for i, f in enumerate(eg.fit_growth(v, n0, "late")):
            figs.add(f"realistic AC: linear model {name} the damping, p late, floor {i + 1}", f["p"], "")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs-ideal", type=int, default=100)
    ap.add_argument("--runs-realistic", type=int, default=50)
    ap.add_argument("--duration", type=float, default=None, help="s of motion (default: the config's, 20 s)")
    ap.add_argument("--out", type=Path, default=ROOT / "bags" / "bench-error-growth")
    ap.add_argument("--ac", choices=["ideal", "realistic", "both"], default="both")
    ap.add_argument("--configs", choices=["paper", "default", "both"], default="both")
    ap.add_argument("--building", choices=["elastic", "qhyst", "both"], default="both")
    add_json_argument(ap)
    args = ap.parse_args()
    figs = Figures("bench_error_growth", args)
    acs = ("ideal", "realistic") if args.ac == "both" else (args.ac,)
    configs = list(CONFIGS.items()) if args.configs == "both" else [list(CONFIGS.items())[args.configs == "default"]]
    kinds = ("elastic", "qhyst") if args.building == "both" else (args.building,)
    for ac in acs:
        runs = args.runs_ideal if ac == "ideal" else args.runs_realistic
        for label, path in configs:
            cfg = load_config(path)
            if args.duration:
                cfg = cfg.replace(pdtc={"motion.duration": args.duration})
            t0 = time.perf_counter()
            study = error_growth(cfg, runs, seed=0, ac=ac, buildings=kinds)
            wall = time.perf_counter() - t0
            write_study(study, args.out / f"{ac}-{path.stem}", cfg.shared["time_step"])
            for kind, res in study["buildings"].items():
                print(f"{ac:9s} {label:24s} {kind:7s} {runs} runs ({wall:.0f} s): {fmt(res['growth'])}", flush=True)
                add_growth(figs, f"{ac} AC, {label}, {kind}, {runs} runs", res["growth"])
            if path.stem == "paper_two_story" and "elastic" in kinds:
                model_checks(ac, cfg, study, figs)
    figs.write(args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
