"""`pdtm simulate`: the single-process reference run of a test, written as result.json and history.npz
(the same fields as a rig's)."""
from __future__ import annotations

from pathlib import Path


def simulate_command(cfg, opts, out: Path) -> int:
    """`pdtm simulate`: the single-process reference run of the whole PsD test, into ``out``."""
    from pdtm_ros.params import assembly
    from pdtm_ros.core.psd_test import run
    from pdtm_ros.records.results import peak_mm, summarise, write_outputs

    test = assembly.make_test(cfg, opts.ac)
    progress = bar = None
    if not opts.quiet:  # (tqdm is imported only for its bar)
        from tqdm import tqdm

        bar = tqdm(total=test.steps, unit="step", desc=f"simulate ({opts.ac} AC)", mininterval=0.5)
        last = [0]

        def progress(n):
            bar.update(n - last[0])
            last[0] = n

    hist, wall = run(test, opts.ac, progress)
    if bar is not None:
        bar.close()
    result = summarise(test, hist, opts.ac, wall, cfg)
    write_outputs(out, result, hist)
    print(f"pdtm simulate: {test.steps} steps, {opts.ac} AC, peak floor displacement {peak_mm(result)}, "
          f"{wall:.2f} s wall")
    print(f"pdtm simulate: wrote {out / 'result.json'} and {out / 'history.npz'}")
    return 0
