"""What the browser console costs the rig: prints figures (not a test).

    .venv/bin/python bench/bench_console.py [--duration S] [--pairs N]

Sim-clock rigs of the default test (``--duration`` s of El Centro), alternating: a plain `pdtm rig`, and
`pdtm rig --console` with a real headless Chromium (Debian's chromium + chromium-driver, selenium)
showing the live page from tick 0 to the end.  Prints each run's servo ticks/s in the test phase
(result.json ``ticks_per_s``), the frames/s the page received and drew, and the load average before and
after each run: the machine is shared, so read the ratio of neighbouring runs, not the absolute figures.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = shutil.which("chromium")
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu", "--window-size=1400,1900",
                "--no-proxy-server"):
        opts.add_argument(arg)
    return webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=opts)


def one_run(out: Path, duration: float, console: bool, driver, timeout: float) -> dict:
    cmd = [sys.executable, "-m", "pdtm_ros.cli", "rig", "--duration", str(duration), "--clock", "sim",
           "--out", str(out), "--quiet", "--timeout", str(timeout)] + (["--console"] if console else [])
    load0 = os.getloadavg()[0]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    frames = None
    if console:
        url_file = out / "console.url"
        while not url_file.is_file() and proc.poll() is None:
            time.sleep(0.2)
        driver.get(url_file.read_text().strip())
        t0, f0 = time.monotonic(), 0
        while proc.poll() is None:
            time.sleep(0.5)
            try:
                f = driver.execute_script("return window.pdtmConsole ? window.pdtmConsole.frames : 0")
            except Exception:  # the console went away with the rig
                break
            if f and not f0:
                t0, f0 = time.monotonic(), f
            if f:
                frames = (f - f0) / max(time.monotonic() - t0, 1e-9)
    proc.communicate()
    result = json.loads((out / "result.json").read_text())
    return {"ticks_per_s": result.get("ticks_per_s"), "status": result["status"], "frames_per_s": frames,
            "load": (load0, os.getloadavg()[0]), "cpu_share": result.get("cpu_share", {})}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=1.5, help="s of El Centro per run (default 1.5)")
    ap.add_argument("--pairs", type=int, default=2, help="pairs of runs (plain, with the console)")
    ap.add_argument("--timeout", type=float, default=600.0,
                    help="s before a rig is given up (a watchdog may hold a rig on a saturated machine)")
    args = ap.parse_args()
    driver = browser()
    rows = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for i in range(args.pairs):
                for console in (False, True):
                    r = one_run(Path(tmp) / f"run-{i}-{int(console)}", args.duration, console, driver, args.timeout)
                    rows.append((console, r))
                    print(f"{'console + browser' if console else 'plain':18s} {r['status']:9s} "
                          f"{r['ticks_per_s'] or float('nan'):7.0f} servo ticks/s"
                          + (f", page {r['frames_per_s']:.1f} frames/s" if r["frames_per_s"] else "")
                          + f", load average {r['load'][0]:.1f} -> {r['load'][1]:.1f}", flush=True)
    finally:
        driver.quit()
    plain = [r["ticks_per_s"] or float("nan") for c, r in rows if not c]
    with_console = [r["ticks_per_s"] or float("nan") for c, r in rows if c]
    ratios = [b / a for a, b in zip(plain, with_console)]
    print(f"mean ticks/s: plain {sum(plain) / len(plain):.0f}, with the console and a browser "
          f"{sum(with_console) / len(with_console):.0f}; pair ratios {', '.join(f'{x:.3f}' for x in ratios)}")


if __name__ == "__main__":
    main()
