"""Operator authorization (the operator token), the browser console (`pdtm console`) and the Foxglove bridge.

Each test runs a real sim-clock rig in its own DDS domain (``ros_env``).  The operator token: a DDS
request without it is refused, counted and logged, and changes nothing; with it (`pdtm reset RUN`) the
test goes on.
"""
import json
import stat
import subprocess
import sys
import time

import pytest

from conftest import OPERATOR_RUN, ROOT, batch_scenario, pdtm, reset_after_the_hold_ramp, start_rig, wait_for_tick0
from pdtm_ros.interfaces import live_decimation

_CALL = """
import sys
from pdtm_ros.launch.operator import Operator
op = Operator(sys.argv[1], 60.0)
try:
    ok, message = op.call(sys.argv[2], sys.argv[3])
finally:
    op.close()
print(("OK " if ok else "REFUSED ") + message)
"""


def _raw_call(env, service: str, token: str) -> str:
    """One operator service request over DDS carrying ``token`` (any string), as any process in the
    rig's domain could send it: what it answered."""
    res = subprocess.run([sys.executable, "-c", _CALL, env["ROS_DOMAIN_ID"], service, token], env=env, cwd=ROOT,
                         capture_output=True, text=True, timeout=90)
    assert res.returncode == 0, res.stdout + res.stderr
    return res.stdout.strip()


def _status(env, out) -> str:
    res = pdtm("status", out, "--timeout", 60, env=env, timeout=120)  # (a loaded machine joins DDS slowly)
    assert res.returncode == 0, res.stderr
    return res.stdout


def _wait_status(env, out, needle, timeout=120.0) -> str:
    deadline = time.monotonic() + timeout
    while True:
        text = _status(env, out)
        if needle in text:
            return text
        if time.monotonic() > deadline:
            pytest.fail(f"{needle!r} never showed in pdtm status: {text}")
        time.sleep(0.5)


def _finish(proc, out) -> dict:
    _stdout, stderr = proc.communicate(timeout=900)
    assert proc.returncode == 0, stderr
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "completed", result
    return result


@batch_scenario("operator-token", cost=2.0)
def _operator_requests_without_the_token(tmp_path, ros_env):
    """(A sim-clock rig and the operator's requests: load-independent, so in the session's batch.)"""
    from pdtm_ros.interfaces import S_PAUSE, S_RESET, S_RESUME

    out = tmp_path / "auth"
    proc = start_rig(out, ros_env, OPERATOR_RUN, timeout=900)
    try:
        wait_for_tick0(out, proc)
        token_file = out / "operator_token"
        assert stat.S_IMODE(token_file.stat().st_mode) == 0o600
        token = token_file.read_text().strip()
        assert len(token) >= 40
        # e-stop: no token needed
        res = pdtm("estop", out, "--reason", "auth test", env=ros_env, timeout=60)
        assert res.returncode == 0 and "interlock tripped: e-stop: auth test" in res.stdout, res.stdout + res.stderr
        _wait_status(ros_env, out, "pdtc: paused")
        # no token, a wrong one: "not authorized", and the interlock stays tripped (the token is checked before
        # the service's handler runs, ros/safety.operator_service: refused so whether or not the hold ramp is over)
        for token_sent in ("", "x" * len(token)):
            answer = _raw_call(ros_env, S_RESET, token_sent)
            assert answer.startswith("REFUSED /pdtm/reset not authorized:"), answer
            assert token not in answer
        answer = _raw_call(ros_env, S_PAUSE, "")
        assert answer.startswith("REFUSED /pdtm/pause not authorized: the request carries no operator token"), answer
        assert "TRIPPED" in _status(ros_env, out)
        # with the token the operator holds the PDTC first, so that the reset does not let a short test run
        # to its end before the resume below (the PDTC would be gone: nothing would answer /pdtm/resume)
        answer = _raw_call(ros_env, S_PAUSE, token)
        assert answer.startswith("OK "), answer
        # pdtm reads the token from RUN: reset and resume go through (a reset before the end of the hold ramp,
        # 128 ticks, is refused "hold ramp in progress": given again until it is over)
        res = reset_after_the_hold_ramp(out, env=ros_env)
        assert res.returncode == 0 and "interlock reset" in res.stdout, res.stdout + res.stderr
        answer = _raw_call(ros_env, S_RESUME, token)
        assert answer.startswith("OK "), answer
        result = _finish(proc, out)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    reports = result["node_reports"]
    assert reports["actuator_controller"]["operator requests refused"] == "2", reports["actuator_controller"]
    assert reports["pdtc"]["operator requests refused"] == "1", reports["pdtc"]
    assert reports["actuator_controller"]["trips"] == "1"
    assert reports["recorder"]["live samples republished"] == "0"  # no live view read them: none published
    log = (out / "logs" / "actuator_controller.log").read_text()
    assert "refused /pdtm/reset (#2): not authorized" in log and token not in log
    # the token is nowhere in what the rig keeps but its own file
    for path in out.rglob("*"):
        if path.is_file() and path.name != "operator_token":
            assert token.encode() not in path.read_bytes(), path


@pytest.mark.batch_runs("operator-token")
def test_operator_requests_without_the_token_are_refused_counted_and_change_nothing(batch_runs):
    batch_runs["operator-token"]


# -- the browser console ------------------------------------------------------------------------------
import os  # noqa: E402
import shutil  # noqa: E402
import urllib.error  # noqa: E402
import urllib.request  # noqa: E402
from pathlib import Path  # noqa: E402

ARTIFACTS = Path(os.environ.get("PDTM_TEST_ARTIFACTS", ROOT / "bags" / "test-artifacts"))
CONSOLE_RUN = "1.0"  # s of El Centro: 99 PsD steps (the Foxglove bridge's rig, stopped once it has its samples)
# the live console's rig: 299 steps, so that the page's pause lands mid-test (with 99 steps the browser's checks
# once took the whole test phase: the pause came at step 98/99 and the test ended instead of holding)
LIVE_RUN = "3.0"
_finished: dict = {}  # the live test's run, for the record test


def _have_chromium() -> bool:
    return bool(shutil.which("chromium") and shutil.which("chromedriver"))


@pytest.fixture(scope="module")
def browser():
    """A real headless Chromium (Debian's chromium + chromium-driver) driven by selenium; installed here
    (as scripts/bootstrap does) when missing and this is root with apt-get, else the test is skipped."""
    if not _have_chromium() and os.geteuid() == 0 and shutil.which("apt-get"):
        subprocess.run("apt-get update -qq && apt-get install -y -qq chromium chromium-driver", shell=True,
                       capture_output=True, timeout=900)
    if not _have_chromium():
        pytest.skip("Debian's chromium and chromium-driver are not installed and could not be installed here "
                    "(apt-get install chromium chromium-driver, as root)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = shutil.which("chromium")
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu", "--window-size=1400,1900",
                "--no-proxy-server"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=opts)
    driver.set_page_load_timeout(60)
    yield driver
    driver.quit()


def _wait(what, check, timeout=90.0, every=0.25):
    deadline = time.monotonic() + timeout
    while True:
        got = check()
        if got:
            return got
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(every)


def _js(driver, expr):
    return driver.execute_script(f"return {expr};")


def _post(url, token=None, origin=None):
    """POST to the console as a script would: (status, answer)."""
    req = urllib.request.Request(url, data=b"{}", method="POST", headers={"Content-Type": "application/json"})
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    if origin:
        req.add_header("Origin", origin)
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    try:
        with opener.open(req, timeout=60) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def _ws_refused(base, origin) -> int:
    """The HTTP status a WebSocket handshake from ``origin`` gets (101 = accepted)."""
    import asyncio

    import aiohttp

    async def go():
        async with aiohttp.ClientSession(trust_env=False) as s:
            try:
                async with s.ws_connect(base + "ws", headers={"Origin": origin}):
                    return 101
            except aiohttp.WSServerHandshakeError as exc:
                return exc.status
    return asyncio.run(go())


def _shot(driver, name) -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / name
    driver.save_screenshot(str(path))
    return path


def test_live_console_shows_the_rig_and_pauses_and_resumes_it(tmp_path, ros_env, browser):
    out = tmp_path / "console"
    proc = subprocess.Popen([sys.executable, "-m", "pdtm_ros.cli", "rig", "--duration", LIVE_RUN, "--clock", "sim",
                             "--out", str(out), "--quiet", "--timeout", "500", "--console"], cwd=ROOT, env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = _wait("the console's URL", lambda: (out / "console.url").is_file() and (out / "console.url").read_text().strip(),
                    timeout=150)
        assert stat.S_IMODE((out / "console.url").stat().st_mode) == 0o600
        base, token = url.split("?token=")
        origin = base.rstrip("/")
        wait_for_tick0(out, proc)
        # without the token: 403 and no effect; from another origin: refused, token or not
        status, answer = _post(base + "api/pause")
        assert status == 403 and "not authorized" in answer["message"], answer
        status, answer = _post(base + "api/estop")
        assert status == 403, answer
        status, answer = _post(base + "api/pause", token=token, origin="http://evil.example")
        assert status == 403 and "cross-origin request refused" in answer["message"], answer
        assert _ws_refused(base, "http://evil.example") == 403
        assert _ws_refused(base, origin) == 101
        text = _status(ros_env, out)
        assert "pdtc: running" in text and "interlock: armed, 0 trip(s)" in text, text
        # the page, opened with the token once: control, live figures
        browser.get(url)
        _wait("the live page", lambda: _js(browser, "window.pdtmConsole && window.pdtmConsole.mode") == "live")
        assert browser.current_url == base  # the token left the address bar for a cookie
        assert _js(browser, "window.pdtmConsole.control") is True
        assert browser.find_element("id", "btn-pause").is_enabled()
        step0 = int(_wait("a step number", lambda: browser.find_element("id", "step").text.strip().isdigit()
                          and browser.find_element("id", "step").text))
        _wait("servo samples on the page", lambda: _js(browser, "window.pdtmConsole.t.length") > 0)
        newest0 = _js(browser, "window.pdtmConsole.t[window.pdtmConsole.t.length - 1]")
        _wait("the step counter to move", lambda: int(browser.find_element("id", "step").text) > step0 + 3)
        # newer samples come (the live view keeps a window of them: their count stops growing once it is full);
        # they follow the step counter by the recorder's and the page's batches
        _wait("newer samples on the page",
              lambda: _js(browser, "window.pdtmConsole.t[window.pdtmConsole.t.length - 1]") > newest0)
        # and the charts are redrawn from them: the floor chart's newest point is one of those newer samples
        _wait("the charts to draw the newer samples",
              lambda: _js(browser, f"(d => d.length > 0 && d[d.length - 1] > {float(newest0)!r})"
                                   "(window.pdtmConsole.charts.floor[0].data[0])"))
        assert _js(browser, "window.pdtmConsole.charts.hyst.data[1][0].length") > 0  # the hysteresis loop has points
        assert _js(browser, "window.pdtmConsole.charts.current.data[1].filter(v => v !== null).length") > 0
        assert len(browser.find_elements("css selector", "#charts canvas")) >= 5
        assert "ARMED" in browser.find_element("id", "interlock-state").text
        # every lab node on the page (it lists the nodes as their first reports reach it: wait for the last one)
        _wait("every lab node on the page", lambda: all(n in browser.find_element("id", "nodes").text for n in (
            "actuator_controller", "building", "pdtc", "hydraulic_actuators")))
        assert "operator requests refused" in browser.find_element("id", "counts").text
        # Pause: the PDTC holds (pdtm status says so), the page shows it (at once: the steps go on meanwhile)
        browser.find_element("id", "btn-pause").click()
        msg = _wait("the pause answer", lambda: (t := browser.find_element("id", "msg").text).startswith("pause: ") and t)
        assert "REFUSED" not in msg and ("paused after step" in msg or "pausing" in msg), msg
        text = _wait("the PDTC paused", lambda: "pdtc: paused" in (t := _status(ros_env, out)) and t)
        _wait("the page to show the pause", lambda: browser.find_element("id", "pdtc-status").text == "paused")
        held = int(browser.find_element("id", "step").text)
        frames0 = _js(browser, "window.pdtmConsole.frames")
        # frames keep coming while the PDTC holds (their rate is a bench figure: bench/bench_console.py)
        _wait("frames while paused", lambda: _js(browser, "window.pdtmConsole.frames") >= frames0 + 10)
        assert int(browser.find_element("id", "step").text) == held  # no step while paused
        shot = _shot(browser, "console_live_paused.png")
        # a refusal shows its reason: reset with nothing to reset answers, resume goes on
        browser.find_element("id", "btn-resume").click()
        msg = _wait("the resume answer", lambda: (t := browser.find_element("id", "msg").text).startswith("resume: ") and t)
        assert "resumed after step" in msg, msg
        _wait("the test to finish on the page", lambda: browser.find_element("id", "pdtc-status").text == "done", timeout=900)
        _stdout, stderr = proc.communicate(timeout=120)
        assert proc.returncode == 0, stderr
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    result = json.loads((out / "result.json").read_text())
    assert result["status"] == "completed" and result["bag_status"] == "completed", result
    assert result["node_reports"]["pdtc"]["operator requests refused"] == "0"  # the browser's requests had the token
    assert int(result["node_reports"]["recorder"]["live samples republished"]) > 0  # the page's samples
    assert shot.stat().st_size > 20_000
    _finished["out"] = out
    print(f"screenshot: {shot}")


def test_console_of_a_bag_shows_the_record_with_a_time_slider(tmp_path, ros_env, browser):
    out = _finished.get("out")
    if out is None:  # (the live test did not run first)
        out = tmp_path / "rig"
        res = pdtm("rig", "--duration", "0.3", "--clock", "sim", "--out", out, "--quiet", env=ros_env, timeout=300)
        assert res.returncode == 0, res.stderr
    proc = subprocess.Popen([sys.executable, "-m", "pdtm_ros.cli", "console", str(out / "bag")], cwd=ROOT, env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("pdtm console: http://127.0.0.1:"), line + proc.stderr.read()
        base = line.split()[2]
        status, answer = _post(base + "api/pause", token="anything")
        assert status == 403, answer
        browser.get(base)
        _wait("the record", lambda: _js(browser, "window.pdtmConsole && window.pdtmConsole.record !== null"))
        rec = _js(browser, "window.pdtmConsole.record")
        steps = json.loads((out / "result.json").read_text())["steps"]
        assert rec["steps"] == steps and rec["time"] == "lab"
        assert _js(browser, "window.pdtmConsole.t.length") == len(rec["servo"]["t"]) > 1000
        assert not browser.find_element("id", "btn-pause").is_enabled()
        # the slider at the end: the whole test done; half way: about half the steps, the charts end there
        assert browser.find_element("id", "pdtc-status").text == "done"
        assert int(browser.find_element("id", "step").text) == steps
        half = rec["duration"] / 2
        browser.execute_script(f"const s = document.getElementById('slider'); s.value = {half}; "
                               "s.dispatchEvent(new Event('input'));")
        step = int(browser.find_element("id", "step").text)
        assert abs(step - steps / 2) <= 3, (step, steps)
        last_t = _js(browser, "window.pdtmConsole.charts.floor[0].data[0].slice(-1)[0]")
        assert half - 0.05 <= last_t <= half, (last_t, half)
        assert "ARMED" in browser.find_element("id", "interlock-state").text
        shot = _shot(browser, "console_record.png")
        assert shot.stat().st_size > 20_000
    finally:
        proc.send_signal(2)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# -- Foxglove ------------------------------------------------------------------------------------
def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _foxglove_session(port: int, want: list[str], count: int = 5, timeout: float = 60.0):
    """A Foxglove WebSocket client (protocol foxglove.sdk.v1): the channels the server advertised,
    and up to ``count`` messages of each topic in ``want`` (subscribed to), as (topic, log time ns, payload)."""
    import asyncio
    import struct

    import aiohttp

    async def go():
        channels, got = {}, []
        async with aiohttp.ClientSession(trust_env=False) as s:
            async with s.ws_connect(f"ws://127.0.0.1:{port}", protocols=("foxglove.sdk.v1",)) as ws:
                assert ws.protocol == "foxglove.sdk.v1"
                subscribed = {}
                deadline = time.monotonic() + timeout
                while time.monotonic() < deadline:
                    try:
                        msg = await ws.receive(timeout=max(0.1, deadline - time.monotonic()))
                    except asyncio.TimeoutError:
                        break
                    if msg.type == aiohttp.WSMsgType.TEXT:
                        op = json.loads(msg.data)
                        if op["op"] == "advertise":
                            for ch in op["channels"]:
                                channels[ch["topic"]] = ch
                            subs = [{"id": i + 1, "channelId": channels[t]["id"]}
                                    for i, t in enumerate(want) if t in channels and t not in subscribed]
                            for sub in subs:
                                subscribed[want[sub["id"] - 1]] = sub["id"]
                            if subs:
                                await ws.send_str(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    elif msg.type == aiohttp.WSMsgType.BINARY and msg.data[0] == 0x01:
                        sub_id, log_time = struct.unpack_from("<IQ", msg.data, 1)
                        topic = want[sub_id - 1]
                        got.append((topic, log_time, bytes(msg.data[13:])))
                        if all(sum(1 for g in got if g[0] == t) >= count for t in want):
                            break
                    elif msg.type in (aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.ERROR):
                        break
        return channels, got
    return asyncio.run(go())


def test_foxglove_bridge_advertises_the_rig_topics_with_schemas_and_streams_them(tmp_path, ros_env):
    from pdtm_ros.io.bag import deserialize
    from pdtm_ros.ros.qos import rig_topics

    port = _free_port()
    out = tmp_path / "foxglove"
    proc = subprocess.Popen([sys.executable, "-m", "pdtm_ros.cli", "rig", "--duration", CONSOLE_RUN, "--clock", "sim",
                             "--out", str(out), "--quiet", "--timeout", "400", "--foxglove", str(port)], cwd=ROOT,
                            env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        log = out / "logs" / "foxglove.log"
        _wait("the bridge", lambda: log.is_file() and "serving" in log.read_text(), timeout=150)
        want = ["/daq/measurement", "/ac/valve_current", "/pdtc/status", "/pdtm/interlock"]
        channels, got = _foxglove_session(port, want, count=3)
        # what is tested is in; the rest of the test is the rig's own (on a saturated machine a watchdog may
        # hold it for an operator): stop it, the bridge with it
        proc.send_signal(2)
        proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    from pdtm_ros.console.live import console_config
    topics = rig_topics(console_config(out))
    assert set(channels) == set(topics), sorted(channels)
    for topic, (msgtype, _qos) in topics.items():
        ch = channels[topic]
        assert ch["encoding"] == "cdr" and ch["schemaName"] == msgtype and ch["schemaEncoding"] == "ros2msg", ch
        assert ch["schema"].strip(), ch  # the message definition text
    assert "sensor_msgs/JointState" in channels["/daq/measurement"]["schemaName"].replace("/msg/", "/")
    assert "float64[] position" in channels["/daq/measurement"]["schema"]
    by_topic = {t: [g for g in got if g[0] == t] for t in want}
    for topic in ("/pdtc/status", "/pdtm/interlock"):  # latched: what they hold arrives at once
        assert by_topic[topic], topic
        msg = deserialize(by_topic[topic][-1][2], "diagnostic_msgs/msg/DiagnosticArray")
        assert msg.status[0].name in ("pdtc/test", "actuator_controller/interlock"), msg.status[0].name
    for topic in ("/daq/measurement", "/ac/valve_current"):  # the servo streams (every 8th tick), in tick order
        assert len(by_topic[topic]) >= 3, (topic, len(by_topic[topic]))
        msgs = [deserialize(g[2], "sensor_msgs/msg/JointState") for g in by_topic[topic]]
        assert all(list(m.name) == ["floor_1", "floor_2"] for m in msgs)
        ticks = [round((m.header.stamp.sec * 1e9 + m.header.stamp.nanosec) * 1024 / 1e9) for m in msgs]
        assert all(k % live_decimation(1024.0) == 0 for k in ticks) and ticks == sorted(ticks), ticks
        assert [g[1] for g in by_topic[topic]] == [round(k * 1e9 / 1024) for k in ticks]  # log time = tick time
    assert not (out / "logs" / "foxglove.log").read_text().count("Traceback")


def test_foxglove_layout_shows_rig_topics():
    """config/foxglove/pdtm.json: valid JSON whose panels name only topics the rig carries."""
    import re

    from pdtm_ros.ros.qos import rig_topics
    from pdtm_ros.params.config import load_config

    layout = json.loads((ROOT / "config" / "foxglove" / "pdtm.json").read_text())
    topics = rig_topics(load_config(ROOT / "config" / "two_story_qhyst.yaml").with_overrides(
        clock_mode="sim", ac_mode="realistic", record=True))
    named = set(re.findall(r'"(/[a-z_/]+)[.\[]', json.dumps(layout))) | {
        c["topicToRender"] for c in layout["configById"].values() if "topicToRender" in c}
    assert named and named <= set(topics), sorted(named - set(topics))
    panels = set(re.findall(r'"([A-Za-z]+![a-z0-9]+)"', json.dumps(layout["layout"])))
    assert panels == set(layout["configById"]), panels ^ set(layout["configById"])


# -- where the live views take their servo samples (console/feed.py) --------------------------------------
def _feed_subscriptions(cfg, domain: int) -> tuple[set[str], str, list[str]]:
    """The topics a ServoFeed of the DAQ and valve-current streams subscribes to in a real rclpy node
    (the DDS graph), its note and its direct topics."""
    import rclpy
    from sensor_msgs.msg import JointState

    from pdtm_ros.console.feed import ServoFeed
    from pdtm_ros.interfaces import T_CURRENT, T_DAQ

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    try:
        node = rclpy.create_node("feed_probe", context=ctx, start_parameter_services=False)
        feed = ServoFeed(node, cfg, {T_DAQ: JointState, T_CURRENT: JointState})
        deadline, subs = time.monotonic() + 20.0, set()
        while time.monotonic() < deadline and len(subs - {"/rosout", "/parameter_events"}) < 2:
            time.sleep(0.2)
            subs = {t for t, _ in node.get_subscriber_names_and_types_by_node("feed_probe", "/")}
        feed.destroy()
        node.destroy_node()
        return subs - {"/rosout", "/parameter_events"}, feed.note(), feed.direct
    finally:
        ctx.try_shutdown()


def test_live_views_read_the_recorders_copies_not_the_servo_topics_unless_there_is_no_recorder(ros_env):
    from conftest import CONFIG
    from pdtm_ros.interfaces import live_topic
    from pdtm_ros.params.config import load_config

    domain = int(ros_env["ROS_DOMAIN_ID"])
    cfg = load_config(CONFIG).with_overrides(clock_mode="sim", ac_mode="realistic", record=True)
    subs, note, direct = _feed_subscriptions(cfg, domain)
    assert subs == {"/pdtm/live/daq/measurement", "/pdtm/live/ac/valve_current"} and not direct, subs
    assert live_topic("/daq/measurement") == "/pdtm/live/daq/measurement"
    assert "no reader on a servo topic" in note, note
    # no recorder: the servo topics themselves, and the note says it costs the servo loop
    subs, note, direct = _feed_subscriptions(cfg.with_overrides(record=False), domain)
    assert subs == {"/daq/measurement", "/ac/valve_current"} == set(direct), subs
    assert "costs the servo loop" in note, note
    # a recorder that records only the valve currents: the DAQ stream is read directly
    cfg = cfg.replace(recorder={"topics": ["/ac/valve_current", "/pdtc/status"]})
    subs, note, direct = _feed_subscriptions(cfg, domain)
    assert subs == {"/daq/measurement", "/pdtm/live/ac/valve_current"} and direct == ["/daq/measurement"], subs


def test_the_backlog_a_joining_browser_gets_is_bounded_by_samples_and_frames_are_encoded_only_for_browsers():
    from pdtm_ros.console.server import BACKLOG_SAMPLES, Console

    console = Console("live", "token")
    per_frame = 7
    for i in range(3 * BACKLOG_SAMPLES // per_frame):
        t = [i * per_frame + j for j in range(per_frame)]
        console._broadcast({"type": "frame", "servo": {"t": t, "d": [t], "x": [t], "f": [t], "u": [t]}})
    kept = [k for series in console.backlog for k in series["t"]]
    assert console.backlog_samples == len(kept)
    assert BACKLOG_SAMPLES - per_frame < len(kept) <= BACKLOG_SAMPLES  # the newest samples, whole frames
    assert kept == list(range(kept[0], kept[0] + len(kept))) and kept[-1] == 3 * BACKLOG_SAMPLES // per_frame * per_frame - 1
    assert console.latest["servo"]["t"][-1] == kept[-1] and console.frames_sent == 0  # no browser: nothing sent
