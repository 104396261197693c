"""What `pdtm tune` writes (:mod:`.tune`): pareto.csv / .png, tuned.yaml (the chosen point on the user's
config), summary.md and tune.json."""
from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import asdict
from pathlib import Path

from pdtm_ros.analysis.tune import Candidate, Constraints, TuneResult, tuned_config
from pdtm_ros.params.config import LabConfig


_CSV_HEAD = ("ramp_ticks", "hold_ticks", "step_time_s", "lab_time_s", "status", "on_front", "error_pct",
             "settling_time_s", "ratio6", "spectral_radius", "valve_saturated_ticks", "stroke_exceeded_ticks")


def _csv(cands: list[Candidate], n: int, rate: float) -> str:
    per = ["gd", "gf", "rms_error_pct", "peak_error_pct", "tracking_error_peak", "margin5"]
    lim = ["displacement", "force", "tracking_error", "current"]
    head = list(_CSV_HEAD) + [f"{k}_floor{i + 1}" for k in per for i in range(n)] + \
        [f"interlock_{k}_fraction_floor{i + 1}" for k in lim for i in range(n)] + ["reason"]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(head)
    for c in cands:
        m = c.metrics
        row = [c.schedule.ramp, c.schedule.hold, c.schedule.ticks / rate, _f(c.lab_time_s), c.status,
               int(c.on_front), _f(c.error), _f(c.settling_time_s), m.get("ratio6", ""), m.get("spectral_radius", ""),
               m.get("valve_saturated_ticks", ""), m.get("stroke_exceeded_ticks", "")]
        row += c.gd + c.gf
        for k in per[2:]:
            row += list(m[k]) if k in m else [""] * n
        for k in lim:
            row += list(m["interlock_fraction"][k]) if "interlock_fraction" in m else [""] * n
        w.writerow(row + [c.reason])
    return buf.getvalue()


def _f(v: float):
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else v


def _summary(res: TuneResult, cfg: LabConfig, test_cfg: LabConfig, floors, cons: Constraints, params_name: str) -> str:
    rate = cfg.shared["servo_rate_hz"]
    s, c = res.shipped, res.chosen

    def vec(v, fmt):
        return "[" + ", ".join(format(x, fmt) for x in v) + "]"

    def col(k: Candidate):
        m = k.metrics
        return [
            f"{k.schedule.ramp} + {k.schedule.hold} ticks ({k.schedule.ticks / rate * 1000:.1f} ms)",
            vec(k.gd, ".4g"), vec(k.gf, ".4g"),
            f"{k.lab_time_s:.3f}" if k.metrics else "-",
            vec(m["rms_error_pct"], ".3f") if m.get("rms_error_pct") else "-",
            vec(m["peak_error_pct"], ".3f") if m.get("peak_error_pct") else "-",
            vec([1000 * v for v in m["tracking_error_peak"]], ".4f") if m.get("tracking_error_peak") else "-",
            vec(m["margin5"], ".3f") if m.get("margin5") else "-",
            f"{m['ratio6']:.4f}" if "ratio6" in m else "-",
            f"{m['spectral_radius']:.5f}" if "spectral_radius" in m else "-",
            f"{k.settling_time_s * 1000:.1f}",
            ", ".join(f"{n} {max(v):.2f}" for n, v in m["interlock_fraction"].items()) if "interlock_fraction" in m else "-",
            k.status + (f" ({k.reason})" if k.reason else ""),
        ]

    rows = ["step schedule (ramp + hold)", "Gd (A/m)", "Gf (A/N)", "lab time per test (s)",
            "RMS error vs ideal AC (%, per floor)", "peak error vs ideal AC (%, per floor)",
            "end-of-hold tracking error peak (mm, per floor)", "condition (5) margin Kh Gf / Gd",
            "condition (6) ratio", "sampled-loop spectral radius", "2 % settling time (ms)",
            "peak / interlock limit (worst floor)", "status"]
    a, b = col(s), col(c)
    motion = {k.split(".", 1)[1]: v for k, v in test_cfg.sections["pdtc"].items() if k.startswith("motion.")}
    lines = [f"# pdtm tune: {cfg.path}", "",
             f"Objective: **{res.objective}** " + _objective_text(res),
             f"Error counted on floors {', '.join(map(str, floors))} (the largest of them); evaluated on the motion "
             f"{motion}.",
             f"Constraints: (5) margin >= {cons.margin5:g}, spectral radius <= {cons.rho_max:g}, 2 % settling "
             f"time <= ramp + hold, no valve saturation or stroke excess, every interlock quantity <= "
             f"{cons.limit_fraction:g} of its limit.",
             f"{len(res.candidates)} candidates evaluated ({sum(k.status == 'feasible' for k in res.candidates)} "
             f"feasible, {sum(k.status == 'pruned' for k in res.candidates)} pruned by the loop design), "
             f"{len(res.front)} on the Pareto front (pareto.csv, pareto.png).", "",
             "| | shipped | tuned |", "|---|---|---|"]
    lines += [f"| {r} | {x} | {y} |" for r, x, y in zip(rows, a, b)]
    if s.status == "feasible" and c.metrics:
        lines += ["", f"Tuned vs shipped: lab time x {c.lab_time_s / s.lab_time_s:.3f}, "
                      f"RMS error x {c.error / s.error:.3f} (floors {', '.join(map(str, floors))})."]
    lines += ["", f"The tuned params file: `{params_name}` (the config's own motion; `pdtm check {params_name}`)."]
    return "\n".join(lines) + "\n"


def _objective_text(res: TuneResult) -> str:
    if res.objective == "time":
        if res.limit is None:
            return "(least lab time; no error bound: the shipped gains are not feasible and no --max-error was given)"
        return (f"(least lab time with RMS error <= {res.limit:.4g} %"
                + ("" if res.max_error is not None else ", the shipped gains' error") + ")")
    return (f"(least RMS error with a step of <= {res.limit * 1000:.1f} ms"
            + ("" if res.max_step_time is not None else ", the shipped step") + ")")


def write_tune(res: TuneResult, cfg: LabConfig, test_cfg: LabConfig, floors, cons: Constraints, out: Path) -> list[Path]:
    """pareto.csv, pareto.png, tuned.yaml (the chosen point on ``cfg``), summary.md, tune.json."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pdtm_ros.io.files import write_atomic, write_text_atomic

    tuned = tuned_config(cfg, res.chosen)
    rate = cfg.shared["servo_rate_hz"]
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "pareto.csv", out / "tuned.yaml", out / "summary.md", out / "tune.json", out / "pareto.png"]
    write_text_atomic(files[0], _csv(res.candidates, cfg.n_floors, rate))
    write_text_atomic(files[1], f"# pdtm tune of {cfg.path}: objective {res.objective}\n" + tuned.to_params_yaml(launch_keys=False))
    write_text_atomic(files[2], _summary(res, cfg, test_cfg, floors, cons, files[1].name))
    doc = {"config": str(cfg.path), "objective": res.objective, "floors": list(floors), "constraints": asdict(cons),
           "shipped": _doc(res.shipped), "chosen": _doc(res.chosen), "front": [_doc(c) for c in res.front]}
    write_text_atomic(files[3], json.dumps(doc, indent=2, default=float) + "\n")
    fig, ax = plt.subplots(figsize=(7, 5))
    feas = [c for c in res.candidates if c.status == "feasible"]
    bad = [c for c in res.candidates if c.status == "infeasible"]
    ax.scatter([c.lab_time_s for c in feas], [c.error for c in feas], s=12, c="0.6", label="feasible")
    if bad:
        ax.scatter([c.lab_time_s for c in bad], [c.error for c in bad], s=12, marker="x", c="tab:red", alpha=0.5,
                   label="infeasible (its test broke a limit)")
    ax.step([c.lab_time_s for c in res.front], [c.error for c in res.front], "o-", where="post", c="tab:blue",
            label="Pareto front")
    if res.shipped.metrics:
        ax.plot(res.shipped.lab_time_s, res.shipped.error, "*", ms=16, c="tab:orange", label="shipped gains")
    ax.plot(res.chosen.lab_time_s, res.chosen.error, "o", ms=14, mfc="none", mec="k", mew=2, label="chosen")
    ax.set_xlabel("lab time per test (s)")
    ax.set_ylabel(f"RMS error vs ideal AC (%), floors {', '.join(map(str, floors))}")
    ax.set_yscale("log")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title("pdtm tune: lab time against accuracy")
    fig.tight_layout()
    write_atomic(files[4], lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    plt.close(fig)
    return files


def _doc(c: Candidate) -> dict:
    d = asdict(c)
    d["schedule"] = {"ramp_ticks": c.schedule.ramp, "hold_ticks": c.schedule.hold}
    return d
