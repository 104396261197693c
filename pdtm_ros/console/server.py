"""`pdtm console RUN`: the operator console in a browser (aiohttp), live on a running rig or on a record.

| route | what |
|---|---|
| ``GET /`` | the page (``?token=T``: the operator token, kept in an HttpOnly SameSite=Strict cookie, then a redirect to ``/``) |
| ``GET /ws`` | WebSocket: a ``hello`` (mode, floors, whether this client may act), then live ``frame`` s (~30/s) or one ``record`` |
| ``GET /api/state`` | the newest frame (live) or the record's summary, JSON |
| ``POST /api/pause`` ``/api/resume`` ``/api/estop`` ``/api/reset`` | the operator commands, as `pdtm pause` etc. do them (:meth:`~pdtm_ros.launch.operator.Operator.act`); JSON ``{ok, message}``: 200 done, 409 refused by the rig (the reason) or a record, 504 no answer, 403 without the token (cookie, or ``Authorization: Bearer T`` for scripts) or from another origin |

Every WebSocket and POST request must come from the console's own origin: a browser's ``Origin`` must be
``http://`` + the ``Host`` it asked for, and ``Host`` one of the console's own addresses (no DNS rebinding);
a request without ``Origin`` (a script) passes that check, not the token's.  The server binds 127.0.0.1
unless ``--bind`` says otherwise.  Static files only, from the package: nothing comes from a CDN.
"""
from __future__ import annotations

import asyncio
import hmac
import json
import os
import sys
import threading
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from aiohttp import WSMsgType, web

from pdtm_ros.console.paths import URL_FILE, add_arguments

STATIC = Path(__file__).resolve().parent / "static"
COOKIE = "pdtm_console_token"
ACTIONS = ("pause", "resume", "estop", "reset")
BACKLOG_SAMPLES = 12000  # shown servo samples (the page keeps as many) a browser that joins late gets first


class Console:
    """The web side; ``source`` is a :class:`~.live.LiveRig` (live) or a record dict."""

    def __init__(self, mode: str, token: str | None, domain: str | None = None, record: dict | None = None,
                 floors: int = 0):
        self.mode, self.token, self.domain, self.record, self.floors = mode, token, domain, record, floors
        self.clients: set[web.WebSocketResponse] = set()
        self.latest: dict | None = None
        self.backlog: deque = deque()  # servo series of the newest frames, BACKLOG_SAMPLES samples at most
        self.backlog_samples = 0
        self.loop: asyncio.AbstractEventLoop | None = None
        self.hosts: set[str] = set()
        self.any_host = False
        self.worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="console-operator")
        self.operator = None
        self.frames_sent = 0
        self.lock = threading.Lock()

    # -- frames from the ROS thread ------------------------------------------------------------------
    def on_frame(self, frame: dict) -> None:
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self._broadcast, frame)

    def _broadcast(self, frame: dict) -> None:
        self.latest = frame
        series = frame.get("servo")
        if series:
            self.backlog.append(series)
            self.backlog_samples += len(series["t"])
            while self.backlog_samples > BACKLOG_SAMPLES:
                self.backlog_samples -= len(self.backlog.popleft()["t"])
        if not self.clients:
            return
        text = json.dumps(frame)
        for ws in list(self.clients):
            if ws.closed:
                self.clients.discard(ws)
                continue
            asyncio.ensure_future(self._send(ws, text))

    async def _send(self, ws, text: str) -> None:
        try:
            await ws.send_str(text)
            self.frames_sent += 1
        except (ConnectionError, RuntimeError):
            self.clients.discard(ws)

    # -- checks -------------------------------------------------------------------------------------
    def authorized(self, request: web.Request) -> bool:
        if self.token is None:
            return False
        given = request.cookies.get(COOKIE, "")
        auth = request.headers.get("Authorization", "")
        if auth.startswith("Bearer "):
            given = auth[7:].strip()
        return bool(given) and hmac.compare_digest(given.encode(), self.token.encode())

    def same_origin(self, request: web.Request) -> str | None:
        """None if the request may come in, else why not."""
        host = request.headers.get("Host", "")
        if not self.any_host and host not in self.hosts:
            return f"Host {host!r} is not this console's address ({', '.join(sorted(self.hosts))})"
        origin = request.headers.get("Origin")
        if origin is not None and origin != f"http://{host}":
            return f"cross-origin request refused (Origin {origin!r}, this console is http://{host})"
        return None

    # -- routes -------------------------------------------------------------------------------------
    async def index(self, request: web.Request) -> web.StreamResponse:
        token = request.query.get("token")
        if token is not None:
            resp = web.HTTPSeeOther("/")
            if self.token is not None and hmac.compare_digest(token.encode(), self.token.encode()):
                resp.set_cookie(COOKIE, token, httponly=True, samesite="Strict", path="/")
            raise resp
        return web.FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    async def state(self, request: web.Request) -> web.Response:
        if self.mode == "record":
            rec = self.record
            return web.json_response({"mode": "record", "name": rec["name"], "steps": rec["steps"],
                                      "duration": rec["duration"], "events": len(rec["events"])})
        return web.json_response({"mode": "live", "control": self.authorized(request), **(self.latest or {})})

    async def websocket(self, request: web.Request) -> web.StreamResponse:
        why = self.same_origin(request)
        if why:
            return web.json_response({"ok": False, "message": why}, status=403)
        ws = web.WebSocketResponse(heartbeat=20.0, compress=False)  # (local frames: deflating them costs CPU both ends)
        await ws.prepare(request)
        control = self.authorized(request) and self.mode == "live"
        await ws.send_str(json.dumps({"type": "hello", "mode": self.mode, "control": control,
                                      "floors": self.floors}))
        if self.mode == "record":
            await ws.send_str(json.dumps(self.record))
        else:
            if self.backlog:
                await ws.send_str(json.dumps({"type": "backlog", "servo": _joined(list(self.backlog))}))
            self.clients.add(ws)
        async for msg in ws:  # the page sends nothing; read until it closes
            if msg.type in (WSMsgType.ERROR, WSMsgType.CLOSE):
                break
        self.clients.discard(ws)
        return ws

    async def action(self, request: web.Request) -> web.Response:
        command = request.match_info["action"]
        why = self.same_origin(request)
        if why:
            return web.json_response({"ok": False, "command": command, "message": why}, status=403)
        if not self.authorized(request):
            return web.json_response({"ok": False, "command": command, "message":
                                      "not authorized: this view is read-only; open the console with the URL it "
                                      "printed (it carries the rig's operator token)"}, status=403)
        if self.mode != "live":
            return web.json_response({"ok": False, "command": command,
                                      "message": "a record: nothing to control"}, status=409)
        reason = "console e-stop"
        if request.can_read_body:
            try:
                body = await request.json()
                reason = str(body.get("reason") or reason)
            except (json.JSONDecodeError, ValueError, AttributeError):
                pass
        loop = asyncio.get_running_loop()
        ok, message, status = await loop.run_in_executor(self.worker, self._act, command, reason)
        return web.json_response({"ok": ok, "command": command, "message": message}, status=status)

    def _act(self, command: str, reason: str) -> tuple[bool, str, int]:
        """In the operator thread: the command through the one Operator of `pdtm pause` etc."""
        from pdtm_ros.launch.operator import Operator, OperatorError

        try:
            if self.operator is None:
                self.operator = Operator(self.domain, 10.0)
            ok, message = self.operator.act(command, self.token, reason)
        except OperatorError as exc:
            return False, str(exc), 504
        return ok, message, 200 if ok else 409

    def close(self) -> None:
        if self.operator is not None:
            self.worker.submit(self.operator.close).result(10)
        self.worker.shutdown(wait=True)

    def app(self) -> web.Application:
        app = web.Application()
        app.router.add_get("/", self.index)
        app.router.add_get("/ws", self.websocket)
        app.router.add_get("/api/state", self.state)
        app.router.add_post(r"/api/{action:pause|resume|estop|reset}", self.action)
        app.router.add_static("/static/", STATIC, show_index=False)
        return app


def _joined(parts: list[dict]) -> dict:
    """Servo series of several frames as one."""
    out = {"t": [], "d": [], "x": [], "f": [], "u": []}
    for p in parts:
        out["t"].extend(p["t"])
        for key in ("d", "x", "f", "u"):
            if not out[key]:
                out[key] = [[] for _ in p[key]]
            for col, vals in zip(out[key], p[key]):
                col.extend(vals)
    return out


def _write_private(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".partial")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def open_console(path: Path) -> tuple[Console, object]:
    """The console of ``path``: live when it is the output directory of a running rig, else its record
    (a finished rig run, a bag, a `pdtm simulate` output).  (console, live source or None)"""
    from pdtm_ros.launch.operator import DOMAIN_FILE, operator_token
    from pdtm_ros.launch.resume import launcher_of as _launcher_of
    from pdtm_ros.params.config import ConfigError

    path = Path(path)
    if not path.exists():
        raise ConfigError(f"{path}: no such directory; give a `pdtm rig` output (running or finished), a bag "
                          "or a `pdtm simulate` output")
    if (path / DOMAIN_FILE).is_file() and _launcher_of(path) is not None:
        from pdtm_ros.console.live import LiveRig

        token = operator_token(str(path))
        console = Console("live", token, domain=(path / DOMAIN_FILE).read_text().strip())
        live = LiveRig(path, console.domain, console.on_frame, watched=lambda: bool(console.clients))
        console.floors = live.n
        return console, live
    from pdtm_ros.console.record import load_record

    record = load_record(path)
    return Console("record", None, record=record, floors=record["floors"]), None


def serve(path: Path, bind: str = "127.0.0.1", port: int = 0, token_on_stdout: bool = True) -> int:
    """Run the console until SIGINT / SIGTERM (live: also a while after its rig has ended)."""
    import signal

    console, live = open_console(path)

    async def main() -> None:
        console.loop = asyncio.get_running_loop()
        runner = web.AppRunner(console.app(), access_log=None, shutdown_timeout=1.0)
        await runner.setup()
        site = web.TCPSite(runner, bind, port)
        try:
            await site.start()
        except OSError as exc:
            from pdtm_ros.params.config import ConfigError
            await runner.cleanup()
            raise ConfigError(f"--bind {bind} --port {port}: cannot serve there ({exc.strerror}); choose another "
                              "port (or leave --port out: any free one)") from None
        real_port = site._server.sockets[0].getsockname()[1]
        console.any_host = bind in ("0.0.0.0", "::", "")
        console.hosts = {f"{h}:{real_port}" for h in ("127.0.0.1", "localhost", bind)}
        shown = bind if not console.any_host else "127.0.0.1"
        base = f"http://{shown}:{real_port}/"
        if console.mode == "live":
            live.start()
            url = f"{base}?token={console.token}"
            _write_private(Path(path) / URL_FILE, url + "\n")
            shown_url = url if token_on_stdout else f"{base} (with the operator token: {Path(path) / URL_FILE})"
            print(f"pdtm console: {shown_url}  (control: open once, the token is kept in a cookie; read-only view: "
                  f"{base})", flush=True)
        else:
            print(f"pdtm console: {base}  (the record of {path}: read-only, with a time slider)", flush=True)
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            console.loop.add_signal_handler(sig, stop.set)
        await stop.wait()
        for ws in list(console.clients):
            await ws.close()
        await runner.cleanup()

    try:
        asyncio.run(main())
    finally:
        if live is not None:
            live.stop()
        console.close()
    return 0


def main(argv=None) -> int:
    import argparse

    from pdtm_ros.params.config import ConfigError

    p = argparse.ArgumentParser(prog="pdtm console")
    add_arguments(p)
    p.add_argument("--no-token-on-stdout", action="store_true",
                   help="print the URL without the token (it is in RUN/console.url; for pdtm rig --console)")
    args = p.parse_args(argv)
    try:
        return serve(Path(args.run), args.bind, args.port, not args.no_token_on_stdout)
    except ConfigError as exc:
        print(f"pdtm: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
