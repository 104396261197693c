"""The rig's sidecars: the browser console and the Foxglove bridge, started with it, off the loop (nice 10);
neither one's death stops the test."""
from __future__ import annotations

import signal
import subprocess
import sys

from pdtm_ros.launch.processes import RigRun, child_setup

def start_sidecars(run: RigRun, console: tuple[str, int] | None, foxglove: int | None) -> dict:
    """The rig's console and Foxglove bridge processes (name -> [Popen, what was told]); logs in OUT/logs."""
    procs = {}
    todo = []
    if console is not None:
        todo.append(("console", ["pdtm_ros.console", str(run.out), "--bind", console[0], "--port", str(console[1]),
                                 "--no-token-on-stdout"]))
    if foxglove is not None:
        todo.append(("foxglove", ["pdtm_ros.console.foxglove", str(run.out), "--port", str(foxglove)]))
    for name, args in todo:
        with open(run.out / "logs" / f"{name}.log", "wb") as fh:
            procs[name] = [subprocess.Popen([sys.executable, "-m", *args], stdout=fh, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, env=run.env, preexec_fn=child_setup(name, run.clock)),
                           False]
    return procs


def sidecar_news(run: RigRun, procs: dict) -> list[str]:
    """What to tell about the sidecars: the console's URL once it serves, a sidecar that died."""
    from pdtm_ros.interfaces import CONSOLE_URL_FILE as URL_FILE

    news = []
    for name, entry in procs.items():
        popen, told = entry
        if told == "dead":
            continue
        if popen.poll() is not None:
            entry[1] = "dead"
            tail = (run.out / "logs" / f"{name}.log").read_text(errors="replace").splitlines()[-5:]
            news.append(f"the {name} ended (exit code {popen.returncode}); the test goes on. "
                        f"{run.out / 'logs' / (name + '.log')}:\n" + "\n".join(tail))
        elif not told:
            if name == "console" and (run.out / URL_FILE).is_file():
                news.append(f"console: {(run.out / URL_FILE).read_text().strip()} (the token is kept in a cookie; "
                            "without it: a read-only view)")
                entry[1] = True
            elif name == "foxglove" and "serving" in (run.out / "logs" / "foxglove.log").read_text(errors="replace"):
                news.append((run.out / "logs" / "foxglove.log").read_text(errors="replace").strip().splitlines()[-1])
                entry[1] = True
    return news


def stop_sidecars(procs: dict) -> None:
    for popen, _told in procs.values():
        if popen.poll() is None:
            popen.send_signal(signal.SIGINT)
    for popen, _told in procs.values():
        try:
            popen.wait(8.0)
        except subprocess.TimeoutExpired:
            popen.kill()
            popen.wait()
