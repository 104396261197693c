"""What the browser console costs the rig: prints figures (not a test).

    .venv/bin/python bench/bench_console.py [--duration S] [--pairs N] [--browser-nice N] [--clock real] [--json FILE]

Sim-clock rigs of the default test (``--duration`` s of El Centro), in rounds of alternating runs: a plain
`pdtm rig`; `pdtm rig --console` with no browser (the console's server and ROS node, fed by the
recorder's decimated /pdtm/live copies, and the recorder's republishing); `pdtm rig --console` with a real
headless Chromium (Debian's chromium + chromium-driver, selenium) showing the live page from tick 0 to the
end; and the same with that browser under ``nice -n N`` (``--browser-nice``, default 19; 0 leaves this run
out: an operator's browser is usually on another machine, here it shares the rig's 2 cores), so the
console's cost is split between the server/node and the browser.  Prints each run's servo ticks/s
(result.json ``ticks_per_s``, and ``test_phase_ticks_per_s``), the CPU seconds of the console process and
of the browser during the run (and per kind of Chromium process: the renderer, which runs the page's
script and draws it, the GPU process, which composites in software here, …), the frames/s the page received, its redraws and the time of its own script
per redraw, and the load average before and after each run; at the end, per kind, the mean, the spread (min-max) of the plain runs as the machine's noise, and each run's ratio to the plain run
of its round.  The machine is shared: read the ratios of neighbouring runs, not the absolute figures.

``--clock real``: the same runs in real clock (the servo rate is the wall clock's, so the console's cost is
not in the ticks/s but in the servo loop's timing): per run the AC's and the plant's late ticks, the AC's
closure latency p50/p99 and the plant's lab/wall ratio, and per kind their means against the plain runs'.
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

from benchjson import Figures, add_json_argument

ROOT = Path(__file__).resolve().parent.parent
KINDS = ("plain", "console", "console + browser")  # + "console + browser nice N" with --browser-nice N > 0


def browser(nice: int, tmp: Path):
    """A headless Chromium under selenium; ``nice`` > 0: chromedriver (and so Chromium) under ``nice -n``."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = shutil.which("chromium")
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu", "--window-size=1400,1900",
                "--no-proxy-server"):
        opts.add_argument(arg)
    driver_exe = shutil.which("chromedriver")
    if nice:
        wrapper = tmp / "chromedriver-nice"
        wrapper.write_text(f'#!/bin/sh\nexec nice -n {nice} {driver_exe} "$@"\n')
        wrapper.chmod(0o755)
        driver_exe = str(wrapper)
    return webdriver.Chrome(service=Service(driver_exe), options=opts)


def _children() -> dict[int, list[int]]:
    kids: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                ppid = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d))
    return kids


def cpu_s(pid: int) -> float:
    """CPU seconds (user + system) of process ``pid``; 0 once it is gone."""
    from pdtm_ros.platform.scheduling import stat_cpu_seconds

    try:
        return stat_cpu_seconds(Path(f"/proc/{pid}/stat").read_text())
    except OSError:
        return 0.0


def process_kind(pid: int) -> str:
    """What a browser process does: Chromium's ``renderer`` (the page's script and drawing), ``gpu``
    (compositing, in software here), ``network``, another ``--type``, or the executable's name."""
    try:  # Chromium rewrites its processes' command lines (one string, its own name first): look for markers
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
    except OSError:
        return "gone"
    for marker, kind in ((b"--utility-sub-type=network.", "network"), (b"--renderer-client-id=", "renderer"),
                         (b"--gpu-preferences=", "gpu"), (b"--type=zygote", "zygote"), (b"--type=utility", "utility")):
        if marker in cmd:
            return kind
    name = Path(cmd.split(b" ", 1)[0].decode(errors="replace")).name
    return "chromium" if "chromium" in name.lower() else name or "?"


def tree_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds of ``pid`` and its live descendants (the browser: chromedriver, Chromium's processes),
    per :func:`process_kind`."""
    kids, total, todo = _children(), {}, [pid]
    while todo:
        p = todo.pop()
        kind = process_kind(p)
        total[kind] = total.get(kind, 0.0) + cpu_s(p)
        todo.extend(kids.get(p, []))
    return total


def console_pid(out: Path) -> int | None:
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                cmd = Path(f"/proc/{d}/cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if b"pdtm_ros.console" in cmd and str(out).encode() in cmd:
                return int(d)
    return None


def one_run(out: Path, duration: float, kind: str, driver, timeout: float, clock: str = "sim") -> dict:
    console = kind != "plain"  # the rest have a console; with ``driver`` a browser shows its page
    cmd = [sys.executable, "-m", "pdtm_ros.cli", "rig", "--duration", str(duration), "--clock", clock,
           "--out", str(out), "--quiet", "--timeout", str(timeout)] + (["--console"] if console else [])
    load0 = os.getloadavg()[0]
    browser_pid = driver.service.process.pid if driver is not None else None
    browser0 = tree_cpu_s(browser_pid) if driver is not None else {}
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    frames, console_cpu, pid, page = None, None, None, None
    if console:
        url_file = out / "console.url"
        while not url_file.is_file() and proc.poll() is None:
            time.sleep(0.2)
        pid = console_pid(out)
        if driver is not None:
            driver.get(url_file.read_text().strip())
        t0, f0 = time.monotonic(), 0
        while proc.poll() is None:
            time.sleep(0.5)
            if pid is not None:
                console_cpu = cpu_s(pid) or console_cpu  # the last figure before it exits
            if driver is None:
                continue
            try:
                f, renders, render_ms = driver.execute_script(
                    "const s = window.pdtmConsole; return s ? [s.frames, s.renders, s.render_ms] : [0, 0, 0]")
            except Exception:  # the console went away with the rig
                continue
            if renders:
                page = (renders, render_ms / renders)  # redraws, and the page's script per redraw (ms)
            if f and not f0:
                t0, f0 = time.monotonic(), f
            if f:
                frames = (f - f0) / max(time.monotonic() - t0, 1e-9)
        if driver is not None:
            driver.get("about:blank")  # the page stops drawing before the next run
    proc.communicate()
    browser_cpu = None  # CPU s of the browser's processes during the run, per kind
    if driver is not None:
        browser_cpu = {k: v - browser0.get(k, 0.0) for k, v in tree_cpu_s(browser_pid).items()}
    result = json.loads((out / "result.json").read_text())
    reports = result.get("node_reports", {})
    ac, plant = reports.get("actuator_controller", {}), reports.get("building", {})
    timing = {"ac_late": ac.get("late fraction"), "plant_late": plant.get("late fraction"),
              "closure_p50": ac.get("closure latency p50 s"), "closure_p99": ac.get("closure latency p99 s"),
              "lab_wall": plant.get("lab/wall ratio")}
    return {**{k: float(v) for k, v in timing.items() if v is not None},
            "ticks_per_s": result.get("ticks_per_s"), "test_phase": result.get("test_phase_ticks_per_s"),
            "status": result["status"], "frames_per_s": frames, "load": (load0, os.getloadavg()[0]),
            "cpu_share": result.get("cpu_share", {}), "wall_s": result.get("wall_time_s"),
            "console_cpu_s": console_cpu, "browser_cpu_s": browser_cpu, "page": page,
            "republished": reports.get("recorder", {}).get("live samples republished")}


TIMING = ("ac_late", "plant_late", "closure_p50", "closure_p99", "lab_wall")


def timing_line(r: dict) -> str:
    nan = float("nan")
    return (f"AC late {100 * r.get('ac_late', nan):.2f} %, plant late {100 * r.get('plant_late', nan):.2f} %, "
            f"closure p50/p99 {1e3 * r.get('closure_p50', nan):.2f}/{1e3 * r.get('closure_p99', nan):.2f} ms, "
            f"lab/wall {r.get('lab_wall', nan):.4f}")


def _f(v, fmt="7.0f") -> str:
    return format(v, fmt) if isinstance(v, (int, float)) else "    –"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=1.5, help="s of El Centro per run (default 1.5)")
    ap.add_argument("--pairs", type=int, default=2,
                    help="rounds of runs (plain, console without a browser, console with one); default 2")
    ap.add_argument("--browser-nice", type=int, default=19,
                    help="one more run per round with a browser under nice -n N (default 19: nearly as if it "
                         "were on another machine); 0: no such run")
    ap.add_argument("--clock", choices=("sim", "real"), default="sim",
                    help="sim (default): the cost is in the servo ticks/s; real: in the servo loop's timing")
    ap.add_argument("--timeout", type=float, default=600.0,
                    help="s before a rig is given up (a watchdog may hold a rig on a saturated machine)")
    add_json_argument(ap)
    args = ap.parse_args()
    figs = Figures("bench_console", args)
    rows = []
    kinds = KINDS + ((f"console + browser nice {args.browser_nice}",) if args.browser_nice else ())
    print(f"bench_console: {args.pairs} rounds of {args.duration} s of El Centro, {args.clock} clock: {', '.join(kinds)}",
          flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        drivers = {"plain": None, "console": None, "console + browser": browser(0, Path(tmp))}
        try:
            if args.browser_nice:
                drivers[kinds[-1]] = browser(args.browser_nice, Path(tmp))
            for i in range(args.pairs):
                for j, kind in enumerate(kinds):
                    r = one_run(Path(tmp) / f"run-{i}-{j}", args.duration, kind, drivers[kind], args.timeout, args.clock)
                    rows.append((i, kind, r))
                    share = r["cpu_share"]
                    print(f"{kind:26s} {r['status']:9s} {_f(r['ticks_per_s'])} servo ticks/s (test phase "
                          f"{_f(r['test_phase'], '.0f')}), wall {_f(r['wall_s'], '.1f')} s; cpu share plant "
                          f"{_f(share.get('plant'), '.2f')} recorder {_f(share.get('recorder'), '.2f')}"
                          + (f"; console process {_f(r['console_cpu_s'], '.1f')} s CPU, recorder republished "
                             f"{r['republished']} live samples" if kind != "plain" else "")
                          + (f"; browser {sum(r['browser_cpu_s'].values()):.1f} s CPU ("
                             + ", ".join(f"{k} {v:.1f}" for k, v in sorted(r["browser_cpu_s"].items(),
                                                                           key=lambda kv: -kv[1]) if v >= 0.05)
                             + f"), page {_f(r['frames_per_s'], '.1f')} frames/s"
                             + (f", {r['page'][0]} redraws of {r['page'][1]:.1f} ms of script" if r["page"] else "")
                             if drivers[kind] is not None else "")
                          + f"; load average {r['load'][0]:.1f} -> {r['load'][1]:.1f}", flush=True)
                    if args.clock == "real":
                        print(f"{'':26s} {timing_line(r)}", flush=True)
        finally:
            for d in drivers.values():
                if d is not None:
                    d.quit()
    mean = lambda xs: sum(xs) / len(xs)  # noqa: E731
    if args.clock == "real":
        print("servo loop timing, mean per kind:")
        for k in kinds:
            runs = [r for _i, kk, r in rows if kk == k]
            means = {key: mean([r.get(key, float('nan')) for r in runs]) for key in TIMING}
            print(f"  {k:26s} {timing_line(means)}")
            for key in TIMING:
                figs.add(f"real clock, {k}: {key} (mean)", means[key], "s" if "closure" in key else "")
    for key, what in (("ticks_per_s", "servo ticks/s over the whole run"), ("test_phase", "servo ticks/s in the test phase")):
        per_kind = {k: [r[key] or float("nan") for _i, kk, r in rows if kk == k] for k in kinds}
        plain = per_kind["plain"]
        print(f"{what}: plain mean {mean(plain):.0f}, spread {min(plain):.0f}-{max(plain):.0f} "
              f"({(max(plain) - min(plain)) / mean(plain):.1%} of the mean: the noise)")
        for k in kinds[1:]:
            ratios = [b / a for a, b in zip(plain, per_kind[k])]
            print(f"  {k}: mean {mean(per_kind[k]):.0f} ({mean(per_kind[k]) / mean(plain):.3f} of plain); "
                  f"round ratios {', '.join(f'{x:.3f}' for x in ratios)}")
        figs.add(f"{what}, plain", mean(plain), "ticks/s")
        for k in kinds[1:]:
            figs.add(f"{what}, {k}", mean(per_kind[k]), "ticks/s", ("plain", mean(plain)))
    figs.write(args.json)


if __name__ == "__main__":
    main()
