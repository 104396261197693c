"""`pdtm simulate`: the single-process reference run of a test, written as result.json and history.npz
(the same fields as a rig's)."""
from __future__ import annotations

import time
from pathlib import Path

BAR_DELAY_S = 0.5  # s a run lasts before its progress bar appears (tqdm's ``delay``)


def progress_bar(total: int, desc: str):
    """(progress(n), close()) of a tqdm bar over ``total`` steps that appears once the run has lasted
    :data:`BAR_DELAY_S` s, as tqdm's ``delay`` would show it; tqdm is imported then, so a shorter run
    (the ideal AC's reference of a record) shows no bar and does not load it."""
    start = time.perf_counter()
    bar = None
    last = 0

    def progress(n: int) -> None:
        nonlocal bar, last
        if bar is None:
            if time.perf_counter() - start < BAR_DELAY_S:
                return
            from tqdm import tqdm

            bar = tqdm(total=total, initial=n, unit="step", desc=desc, mininterval=0.5)
        else:
            bar.update(n - last)
        last = n

    def close() -> None:
        if bar is not None:
            bar.close()

    return progress, close


def simulate_command(cfg, opts, out: Path, motion=None) -> int:
    """`pdtm simulate`: the single-process reference run of the whole PsD test, into ``out`` (``motion``: the
    test's ground motion, if already made from ``cfg``)."""
    from pdtm_ros.params import assembly
    from pdtm_ros.core.psd_test import run
    from pdtm_ros.records.results import peak_mm, summarise, write_outputs

    test = assembly.make_test(cfg, opts.ac, motion)
    progress, close = (None, None) if opts.quiet else progress_bar(test.steps, f"simulate ({opts.ac} AC)")
    hist, wall = run(test, opts.ac, progress)
    if close is not None:
        close()
    result = summarise(test, hist, opts.ac, wall, cfg)
    write_outputs(out, result, hist)
    print(f"pdtm simulate: {test.steps} steps, {opts.ac} AC, peak floor displacement {peak_mm(result)}, "
          f"{wall:.2f} s wall")
    print(f"pdtm simulate: wrote {out / 'result.json'} and {out / 'history.npz'}")
    return 0
