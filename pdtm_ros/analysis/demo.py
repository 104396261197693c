"""`pdtm demo`, the main job: the default test on the distributed rig (sim clock, realistic AC), checked
number for number against the single-process reference run of the same test, then the paper's Figure 2
of the rig's bag against the ideal-AC test."""
from __future__ import annotations

import sys
from pathlib import Path

RIG_VS_REFERENCE = ("d", "v", "a", "x_meas", "f_meas")  # the histories compared, relative difference


def run_demo(cfg, out: Path, quiet: bool = False, say=print) -> int:
    """The demo's three parts into ``out`` (reference/, rig/, analysis/), told line by line through ``say``;
    exit code 0 if the rig equals the reference (largest relative difference <= 1e-9)."""
    import numpy as np

    from pdtm_ros.analysis.analyze import analyze, load_run, reference_run
    from pdtm_ros.core.psd_test import run
    from pdtm_ros.launch.rig import RigSpec, run_rig
    from pdtm_ros.params import assembly
    from pdtm_ros.records.history import history_from_bag
    from pdtm_ros.records.results import drops_warning, peak_mm, summarise, write_outputs

    assembly.check_startable(cfg, "realistic")
    spec = RigSpec(cfg, out / "rig", "realistic", "sim", quiet=quiet)  # (refuses a used --out before the reference)
    test = assembly.make_test(cfg, "realistic")
    say(f"pdtm demo: {test.motion.name}, {test.steps} PsD steps of {test.integrator.dt:g} s, "
        f"{test.steps * test.schedule.ticks} servo ticks at {test.servo_rate_hz:g} Hz")
    say("pdtm demo: 1/3 single-process reference run ...")
    hist, wall = run(test, "realistic")
    write_outputs(out / "reference", summarise(test, hist, "realistic", wall, cfg), hist)
    say(f"pdtm demo:     {wall:.1f} s wall -> {out / 'reference'}")
    say("pdtm demo: 2/3 distributed rig (the AC, the PDTC, the recorder and the composed plant as processes, "
        "sim clock) ...")
    code, result = run_rig(spec)
    if code:
        print(f"pdtm demo: rig ABORTED: {result['reason']}", file=sys.stderr)
        return code
    if drops_warning(result):
        print(drops_warning(result), file=sys.stderr)
    rig_hist = history_from_bag(out / "rig" / "bag", cfg.n_floors, test.servo_rate_hz)
    diff = max(float(np.abs(getattr(rig_hist, k) - getattr(hist, k)).max() / np.abs(getattr(hist, k)).max())
               for k in RIG_VS_REFERENCE)
    say(f"pdtm demo:     {result['wall_time_s']:.1f} s wall, {result['ticks_per_s']:.0f} servo ticks/s, "
        f"peak floor displacement {peak_mm(result)}")
    say(f"pdtm demo: rig vs reference, largest relative difference of d, v, a, x_meas, f_meas: {diff:.1e}")
    say("pdtm demo: 3/3 the paper's Figure 2: the rig's bag against the ideal-AC test ...")
    analysis = analyze(load_run(out / "rig"), out / "analysis", reference_run(cfg, out / "ideal", "ideal"))
    for g in analysis["global_errors"]:
        say(f"pdtm demo:     floor {g['floor']}: realistic vs ideal AC, RMS error {g['rms_error_pct']:.2f} %, "
            f"peak error {g['peak_error_pct']:.2f} %")
    say(f"pdtm demo: bag in {out / 'rig' / 'bag'}")
    say(f"pdtm demo: results in {out / 'rig' / 'result.json'} and {out / 'reference' / 'result.json'}")
    say(f"pdtm demo: figures and metrics in {out / 'analysis'} (figure2.png, metrics.json, summary.md)")
    return 0 if diff <= 1e-9 else 1
