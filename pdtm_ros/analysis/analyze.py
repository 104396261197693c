"""`pdtm analyze`: figures and tracking metrics of a run (a rig's bag or a `pdtm simulate` output).

A run is read into per-step arrays (:class:`RunHistory`) and, where the run
has them, servo-rate series (command, measured displacement, currents).  The
command of every servo tick of a rig run is rebuilt from its /pdtc/command
messages with the core's own :class:`StepSchedule`.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pdtm_ros.params.assembly import make_schedule, make_test, pdtc_matrices
from pdtm_ros.io.bag import T_PARAMS_FILE, BagError, deserialize, find_bag, read_messages
from pdtm_ros.params.config import LabConfig, load_config, parse_params
from pdtm_ros.core import metrics as M
from pdtm_ros.core.psd_test import RunHistory
from pdtm_ros.records.history import history_from_bag
from pdtm_ros.interfaces import T_COMMAND, T_CURRENT, T_DAQ, T_PARAMETERS  # T_PARAMETERS: the PDTC's parameters


@dataclass
class Run:
    name: str
    hist: RunHistory
    dt: float  # T_e, s
    servo_rate_hz: float | None
    servo: dict[str, np.ndarray] | None  # t, d_cmd, x_meas, u (per tick x floor); a rig bag's f_meas too
    # the run's parameters: the whole test's where the run carries them (a rig bag's /pdtm/params_file,
    # a simulate result.json's params), else at least the PDTC's (M, C, K for the energy balance)
    cfg: LabConfig | None = None

    @property
    def whole_test(self) -> bool:
        """True if ``cfg`` holds every section, so that the reference run of the test can be built."""
        return self.cfg is not None and all(s in self.cfg.sections for s in ("building", "hydraulic_actuators",
                                                                               "actuator_controller"))


def load_run(path: str | Path) -> Run:
    """A `pdtm simulate` output directory (history.npz) or a rig run / bag directory."""
    path = Path(path)
    if (path / "history.npz").is_file():
        return _load_simulate(path)
    bag = find_bag(path)
    if bag is None:
        raise BagError(f"{path}: neither a `pdtm simulate` output (history.npz) nor a bag (metadata.yaml + .mcap)")
    return _load_bag(bag, path.name)


def _load_simulate(path: Path) -> Run:
    z = np.load(path / "history.npz")
    result = json.loads((path / "result.json").read_text())
    hist = RunHistory(*(z[k] for k in ("t", "ag", "d", "d_cmd", "x_meas", "f_meas", "v", "a", "x_true", "r_true")))
    servo = None
    if "servo_t" in z:
        servo = {k: z[f"servo_{k}"] for k in ("t", "d_cmd", "x_meas", "u")}
    cfg = None
    cfg_path = Path(result.get("config", ""))
    if "params" in result:
        cfg = parse_params(result["params"], str(cfg_path))
    elif cfg_path.is_file():  # an output of an older pdtm: the config file without the CLI's overrides
        full = load_config(cfg_path)
        cfg = LabConfig(full.path, full.shared, {"pdtc": full.sections["pdtc"]})
    return Run(path.name, hist, result["dt"], result.get("servo_rate_hz") if servo else None, servo, cfg)


def _load_bag(bag: Path, name: str) -> Run:
    params = params_file = None
    commands, daq, currents = [], [], []
    topics = [T_PARAMETERS, T_PARAMS_FILE, T_COMMAND, T_DAQ, T_CURRENT]
    for topic, _t, raw in read_messages(bag, topics):
        if topic == T_PARAMETERS:
            params = deserialize(raw, "std_msgs/msg/String").data
        elif topic == T_PARAMS_FILE:
            params_file = deserialize(raw, "std_msgs/msg/String").data
        elif topic == T_COMMAND:
            commands.append(deserialize(raw, "trajectory_msgs/msg/JointTrajectory"))
        elif topic == T_DAQ:
            daq.append(deserialize(raw, "sensor_msgs/msg/JointState"))
        else:
            currents.append(deserialize(raw, "sensor_msgs/msg/JointState"))
    if params is None:
        raise BagError(f"{bag}: no {T_PARAMETERS} message: not a pdtm_ros rig bag")
    cfg = parse_params(params, f"{bag} {T_PARAMETERS}", partial=True)
    if params_file is not None:
        cfg = parse_params(params_file, f"{bag} {T_PARAMS_FILE}")
    rate = cfg.shared["servo_rate_hz"]
    hist = history_from_bag(bag, cfg.n_floors, rate)
    servo = None
    if currents and cfg.shared["clock_mode"] == "sim":
        servo = _servo_series(commands, daq, currents, rate, cfg)
    return Run(name, hist, cfg.shared["time_step"], rate if servo else None, servo, cfg)


def reference_run(cfg: LabConfig, out: Path, ac: str = "ideal") -> Run:
    """Run the single-process reference of the test ``cfg`` (``pdtm simulate``), write its result.json and
    history.npz to ``out`` and load it as a Run."""
    from pdtm_ros.core.psd_test import run
    from pdtm_ros.records.results import summarise, write_outputs

    test = make_test(cfg, ac)
    hist, wall = run(test, ac)
    write_outputs(out, summarise(test, hist, ac, wall, cfg), hist)
    return load_run(out)


def against_reference(run: Run, out: Path) -> Run:
    """The ideal-AC reference run of ``run``'s own test (Figure 2 compares the realistic AC with the
    ideal), written to ``out/reference-ideal``."""
    if not run.whole_test:
        raise BagError(f"{run.name}: the run does not carry its whole test's parameters (bags and simulate "
                       "outputs of older pdtm versions do not): use --against with an ideal-AC run of the test")
    return reference_run(run.cfg, out / "reference-ideal", "ideal")


def _servo_series(commands, daq, currents, rate, cfg) -> dict[str, np.ndarray]:
    """Per-tick command (rebuilt with the core's StepSchedule), measured displacement and currents."""
    sched = make_schedule(cfg)

    def tick(stamp) -> int:
        return int(round((stamp.sec * 1_000_000_000 + stamp.nanosec) * rate / 1e9))

    u = {tick(m.header.stamp): np.asarray(m.effort) for m in currents}
    daq = {tick(m.header.stamp): m for m in daq}
    ks = np.array(sorted(k for k in u if k in daq))
    starts = sorted(command_start(c, tick) for c in commands)
    return {"t": ks / rate, "d_cmd": commands_at(starts, ks, sched, len(u[ks[0]])),
            "x_meas": np.array([daq[k].position for k in ks]), "f_meas": np.array([daq[k].effort for k in ks]),
            "u": np.array([u[k] for k in ks])}


def command_start(cmd, tick) -> tuple[int, np.ndarray, np.ndarray]:
    """(servo tick the step's ramp starts from, d_n, d_{n+1}) of a /pdtc/command JointTrajectory;
    ``tick(stamp)`` maps its stamp (the DAQ sample it follows) to a tick."""
    return tick(cmd.header.stamp), np.asarray(cmd.points[0].positions), np.asarray(cmd.points[-1].positions)


def commands_at(starts: list, ks: np.ndarray, sched, n: int) -> np.ndarray:
    """The command (m) of each servo tick in ``ks`` (len(ks) x n; NaN before the first command), rebuilt
    from the sorted :func:`command_start` tuples with the core's StepSchedule."""
    d = np.full((len(ks), n), np.nan)
    idx = np.searchsorted([c[0] for c in starts], ks, side="right") - 1
    for row, (k, i) in enumerate(zip(ks, idx)):
        if i >= 0:
            start, d_prev, d_next = starts[i]
            d[row] = sched.command(d_prev, d_next, min(k - start, sched.ticks - 1))
    return d


def tracking_metrics(run: Run) -> list[dict]:
    """J1–J3 and TI per floor: servo-rate series when the run has them, else end-of-hold samples."""
    if run.servo is not None:
        d, xm, dt, basis = run.servo["d_cmd"], run.servo["x_meas"], 1.0 / run.servo_rate_hz, "servo ticks"
    else:
        d, xm, dt, basis = run.hist.d_cmd[1:], run.hist.x_meas[1:], run.dt, "PsD steps (end of hold)"
    out = []
    for i in range(d.shape[1]):
        out.append({"floor": i + 1, "basis": basis,
                    "J1_delay_s": M.tracking_delay(d[:, i], xm[:, i], dt),
                    "J2_rms_pct": M.normalised_rms_error(d[:, i], xm[:, i]),
                    "J3_peak_pct": M.normalised_peak_error(d[:, i], xm[:, i]),
                    "TI_m2": M.tracking_indicator(d[:, i], xm[:, i])})
    return out


def global_errors(run: Run, reference: Run) -> list[dict]:
    """Errors of the PDTC displacement history against a reference run (the benchmark's J4–J9 kind)."""
    n = min(len(run.hist.d), len(reference.hist.d))
    return [{"floor": i + 1, **M.global_errors(reference.hist.d[:n, i], run.hist.d[:n, i])}
            for i in range(run.hist.d.shape[1])]


def energy(run: Run) -> tuple[dict, dict]:
    """Energy balance of the PsD equation along the run (J): metrics.json's ``energy`` (values at the
    end, per story and in total) and the histories.  The restoring work of the measured force is split
    per story into recoverable strain energy ½V²/k with the PDTC's initial-stiffness estimate k and
    hysteretic energy (see :func:`pdtm_ros.core.metrics.story_energy` for the assumption)."""
    h = run.hist
    m, c, _k = pdtc_matrices(run.cfg)
    eb = M.energy_balance(m, c, h.ag, h.d, h.v, h.f_meas)
    eb["story"] = M.story_energy(h.d, h.f_meas, run.cfg.sections["pdtc"]["story_stiffness"])
    eb["recoverable"] = eb["story"]["recoverable"].sum(axis=1)
    eb["hysteretic"] = eb["story"]["hysteretic"].sum(axis=1)
    scale = max(float(np.max(np.abs(eb["input"]))), 1e-30)
    out = {k: float(eb[k][-1]) for k in ("input", "kinetic", "damping", "restoring", "recoverable", "hysteretic",
                                          "error")}
    out["relative_error"] = eb["relative_error"]
    out["hysteretic_of_peak_input"] = out["hysteretic"] / scale
    out["stories"] = [{"story": j + 1, **{k: float(eb["story"][k][-1, j]) for k in ("restoring", "recoverable",
                                                                                   "hysteretic")},
                       "peak_recoverable": float(eb["story"]["recoverable"][:, j].max())}
                      for j in range(h.d.shape[1])]
    return out, eb


def analyze(run: Run, out: Path, against: Run | None = None) -> dict:
    """Write the figures, metrics.json and summary.md of ``run`` (and Figure 2 against ``against``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    h = run.hist
    nf = h.d.shape[1]
    figures = []

    fig, axes = plt.subplots(nf, 2, figsize=(12, 3.2 * nf), squeeze=False)
    for i in range(nf):
        ax = axes[i, 0]
        ax.plot(h.t, 1e3 * h.d_cmd[:, i], lw=1, label="commanded d")
        ax.plot(h.t, 1e3 * h.x_meas[:, i], lw=0.8, label="measured x (end of hold)")
        ax.set_ylabel(f"floor {i + 1} (mm)")
        ax.legend(fontsize=8)
        ax = axes[i, 1]
        ax.plot(h.t, 1e3 * (h.x_meas[:, i] - h.d_cmd[:, i]), lw=0.8)
        ax.set_ylabel("tracking error (mm)")
    axes[-1, 0].set_xlabel("earthquake time t (s)")
    axes[-1, 1].set_xlabel("earthquake time t (s)")
    fig.suptitle(f"{run.name}: commanded vs measured displacement")
    fig.tight_layout()
    figures.append(_save(fig, out / "displacement_tracking.png"))

    drift, shear = M.story_drift_shear(h.x_meas, h.f_meas)
    fig, axes = plt.subplots(1, nf, figsize=(5.5 * nf, 4.2), squeeze=False)
    for i in range(nf):
        axes[0, i].plot(1e3 * drift[:, i], 1e-3 * shear[:, i], lw=0.7)
        axes[0, i].set_xlabel(f"story {i + 1} drift (mm)")
        axes[0, i].set_ylabel("story shear from the load cells (kN)")
    fig.suptitle(f"{run.name}: measured restoring force vs drift")
    fig.tight_layout()
    figures.append(_save(fig, out / "hysteresis.png"))

    if run.servo is not None:
        fig, ax = plt.subplots(figsize=(12, 3.5))
        for i in range(nf):
            ax.plot(run.servo["t"], 1e3 * run.servo["u"][:, i], lw=0.5, label=f"floor {i + 1}")
        ax.set_xlabel("lab time (s)")
        ax.set_ylabel("servo-valve current (mA)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        figures.append(_save(fig, out / "valve_currents.png"))

    result = {"run": run.name, "steps": len(h.d) - 1, "dt": run.dt, "tracking": tracking_metrics(run)}
    if run.cfg is not None:
        result["energy"], eb = energy(run)
        fig, axes = plt.subplots(2, 1, figsize=(12, 7), sharex=True)
        ax = axes[0]
        for key in ("input", "kinetic", "damping", "recoverable", "hysteretic", "error"):
            ax.plot(h.t, 1e-3 * eb[key], lw=1, label=key)
        ax.plot(h.t, 1e-3 * eb["restoring"], "k:", lw=0.8, label="restoring = recoverable + hysteretic")
        ax.set_ylabel("energy (kJ)")
        ax.set_title(f"{run.name}: energy balance of the PsD equation (measured restoring force)")
        ax.legend(fontsize=8, ncol=2)
        ax = axes[1]
        for j in range(nf):
            line, = ax.plot(h.t, 1e-3 * eb["story"]["hysteretic"][:, j], lw=1, label=f"story {j + 1} hysteretic")
            ax.plot(h.t, 1e-3 * eb["story"]["recoverable"][:, j], lw=0.7, ls="--", color=line.get_color(),
                    label=f"story {j + 1} recoverable (½V²/k)")
        ax.set_xlabel("earthquake time t (s)")
        ax.set_ylabel("energy per story (kJ)")
        ax.legend(fontsize=8, ncol=2)
        fig.tight_layout()
        figures.append(_save(fig, out / "energy.png"))
    if against is not None:
        result["against"] = against.name
        result["global_errors"] = global_errors(run, against)
        n = min(len(h.d), len(against.hist.d))
        fig, axes = plt.subplots(nf, 1, figsize=(12, 3.2 * nf), squeeze=False)
        for i in range(nf):
            ax = axes[i, 0]
            ax.plot(against.hist.t[:n], 1e3 * against.hist.d[:n, i], lw=1, label=f"{against.name}")
            ax.plot(h.t[:n], 1e3 * h.d[:n, i], lw=1, label=f"{run.name}")
            ax.plot(h.t[:n], 1e3 * (h.d[:n, i] - against.hist.d[:n, i]), lw=0.8, label="difference")
            ax.set_ylabel(f"floor {i + 1} displacement (mm)")
            ax.legend(fontsize=8)
        axes[-1, 0].set_xlabel("earthquake time t (s)")
        fig.suptitle("Figure 2 of the paper: response with a realistic vs an ideal actuator controller")
        fig.tight_layout()
        figures.append(_save(fig, out / "figure2.png"))
    result["figures"] = [str(f) for f in figures]
    (out / "metrics.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / "summary.md").write_text(_summary(result))
    return result


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def _summary(r: dict) -> str:
    lines = [f"# Analysis of {r['run']}", "", f"{r['steps']} PsD steps of {r['dt']:g} s.", "",
             "| floor | J1 delay (ms) | J2 (%) | J3 (%) | TI (m²) | basis |", "|---|---|---|---|---|---|"]
    for t in r["tracking"]:
        lines.append(f"| {t['floor']} | {1e3 * t['J1_delay_s']:.1f} | {t['J2_rms_pct']:.2f} | {t['J3_peak_pct']:.2f} "
                     f"| {t['TI_m2']:.3e} | {t['basis']} |")
    if "global_errors" in r:
        lines += ["", f"Against {r['against']} (PDTC displacement):", "",
                  "| floor | RMS error (%) | peak error (%) |", "|---|---|---|"]
        lines += [f"| {g['floor']} | {g['rms_error_pct']:.2f} | {g['peak_error_pct']:.2f} |" for g in r["global_errors"]]
    if "energy" in r:
        e = r["energy"]
        kj = lambda v: f"{v / 1e3:.4g}"  # noqa: E731
        per_story = ", ".join(kj(st["hysteretic"]) for st in e["stories"])
        lines += ["", f"Energy at the end (kJ): input {kj(e['input'])}, kinetic {kj(e['kinetic'])}, "
                  f"damping {kj(e['damping'])}, restoring {kj(e['restoring'])} = recoverable "
                  f"{kj(e['recoverable'])} + hysteretic {kj(e['hysteretic'])} (per story {per_story}); "
                  f"balance error {100 * e['relative_error']:.2f} % of the peak input energy."]
    lines += ["", "TI < 0: the measurement lags the command (damping removed); TI > 0: it leads.", ""]
    lines += [f"![{Path(f).stem}]({Path(f).name})" for f in r["figures"]]
    return "\n".join(lines) + "\n"


def analyze_command(opts) -> int:
    """`pdtm analyze RUN` with its options ``opts``: figures and tracking metrics, Figure 2 against a run."""
    from pdtm_ros.io.bag import BagError
    from pdtm_ros.params.config import ConfigError

    out = Path(opts.out) if opts.out else Path(opts.run) / "analysis"
    try:
        run = load_run(opts.run)
        against = load_run(opts.against) if opts.against else None
        if opts.against_reference:
            against = against_reference(run, out)
            print(f"pdtm analyze: ran the ideal-AC reference of the test ({len(against.hist.d) - 1} steps) "
                  f"-> {out / 'reference-ideal'}")
    except (BagError, OSError, KeyError) as exc:
        raise ConfigError(f"{exc}") from None
    result = analyze(run, out, against)
    for t in result["tracking"]:
        print(f"pdtm analyze: floor {t['floor']}: J1 {1e3 * t['J1_delay_s']:.1f} ms, J2 {t['J2_rms_pct']:.2f} %, "
              f"J3 {t['J3_peak_pct']:.2f} %, TI {t['TI_m2']:.2e} m² ({t['basis']})")
    for g in result.get("global_errors", []):
        print(f"pdtm analyze: floor {g['floor']} against {result['against']}: RMS error {g['rms_error_pct']:.2f} %, "
              f"peak error {g['peak_error_pct']:.2f} %")
    print(f"pdtm analyze: wrote {out / 'metrics.json'}, {out / 'summary.md'} and {len(result['figures'])} figures")
    return 0
