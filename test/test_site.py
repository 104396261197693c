"""`pdtm site`: the lab as an experimental site for OpenSees's genericClient.

Fast tests of the ROS-free protocol (pdtm_ros/hil/generic_client_site.py) first; then the rig with the
site_server node driven by the real OpenSees (openseespy, examples/opensees_hybrid.py as the client) and
by raw-socket clients that break the protocol.  The rig runs are sim-clock batch jobs (conftest).
"""
from __future__ import annotations

import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import CONFIG, ROOT, SHORT, batch_scenario, pdtm, reset_after_the_hold_ramp, stall_tolerant
from pdtm_ros.hil.generic_client_site import (ID_BYTES, ClientIntegrator, GenericClientProtocol, Refused,
                                              SiteConnection, expected_id, min_data_size)
from pdtm_ros.io.bag import custom_data
from pdtm_ros.params import assembly
from pdtm_ros.params.config import load_config

EXAMPLE = ROOT / "examples" / "opensees_hybrid.py"
K = np.array([[42e6, -18e6], [-18e6, 18e6]])
LIMIT = 0.2


def proto(n=2):
    return GenericClientProtocol(n, K if n == 2 else np.eye(n), LIMIT)


def msg(p, code, d=(0.0, 0.0), v=(0.0, 0.0), a=(0.0, 0.0), t=0.0) -> bytes:
    out = np.zeros(p.data_size)
    out[0] = code
    n = p.n
    out[1:1 + n], out[1 + n:1 + 2 * n], out[1 + 2 * n:1 + 3 * n], out[1 + 3 * n] = d, v, a, t
    return out.tobytes()


def client_id(n=2, size=None) -> bytes:
    return expected_id(n, size or min_data_size(n)).tobytes()


# ----------------------------------------------------------------------------------------- protocol
def test_handshake_takes_a_generic_clients_id():
    p = proto()
    assert p.handshake(client_id(2, 256)) == 256 and p.message_bytes == 2048
    assert p.handshake(client_id(2)) == 8  # 1 + 3n + 1


@pytest.mark.parametrize("raw, why", [
    (b"GET / HTTP/1.1\r\nHost: x\r\n\r\n\0\0\0\0\0\0\0\0\0\0\0\0\0\0\0\0\0", "malformed ID"),
    (client_id(2)[:40], "malformed ID: 40 bytes"),
    (client_id(2, 3), "malformed ID"),  # dataSize below 1 + 3n + 1
    (client_id(1), "the client has 1 DOF(s), this site's building has 2 floor(s)"),
    (client_id(3), "the client has 3 DOF(s)"),
])
def test_handshake_refuses(raw, why):
    with pytest.raises(Refused, match=re.escape(why)):
        proto().handshake(raw)


def test_one_step_per_new_displacement_not_per_message():
    p = proto()
    p.handshake(client_id())
    assert not p.decode(msg(p, 3)).step  # the domain's first update at t = 0, d = 0: the start, no step
    first = p.decode(msg(p, 3, t=0.01))  # step 1: d = 0 still (at rest), but a new analysis step
    assert first.step
    assert not p.decode(msg(p, 3, v=(1.0, 2.0), a=(3.0, 4.0), t=0.01)).step  # its update: same (t, d)
    assert p.decode(msg(p, 3, d=(1e-4, 2e-4), t=0.02)).step
    assert not p.decode(msg(p, 3, d=(1e-4, 2e-4), t=0.02)).step
    assert p.decode(msg(p, 3, d=(1.1e-4, 2e-4), t=0.02)).step  # an iteration's new displacement: a step
    assert p.counts == {"setTrialResponse": 6}


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("slot", [1, 3, 6, 7])  # d, v, a, time
def test_non_finite_values_are_refused(bad, slot):
    p = proto()
    p.handshake(client_id())
    raw = np.frombuffer(msg(p, 3, t=0.01), float).copy()
    raw[slot] = bad
    with pytest.raises(Refused, match=f"slot {slot} is .*NaN/inf refused"):
        p.decode(raw.tobytes())


def test_displacement_past_the_interlock_limit_is_refused_before_it_is_commanded():
    p = proto()
    p.handshake(client_id())
    assert p.decode(msg(p, 3, d=(0.2, -0.2), t=0.01)).step  # at the limit: allowed
    with pytest.raises(Refused, match=r"trial displacement -0.2001 m on floor 2 is beyond the interlock limit 0.2"):
        p.decode(msg(p, 3, d=(0.0, -0.2001), t=0.02))


@pytest.mark.parametrize("code", [0, 1, 4, 11, 98, 3.5, float("nan")])
def test_unknown_codes_are_refused(code):
    p = proto()
    p.handshake(client_id())
    raw = np.frombuffer(msg(p, 3), float).copy()
    raw[0] = code
    with pytest.raises(Refused, match="is not one this site serves"):
        p.decode(raw.tobytes())


def test_answers():
    p = GenericClientProtocol(2, np.array([[1.0, 2.0], [3.0, 4.0]]), LIMIT)
    p.handshake(client_id(2, 16))
    assert np.frombuffer(p.force_reply([5.0, 6.0]), float).tolist() == [5.0, 6.0] + [0.0] * 14
    stiff = np.frombuffer(p.matrix_reply(12), float)
    assert stiff[:4].tolist() == [1.0, 3.0, 2.0, 4.0] and not stiff[4:].any()  # column-major
    assert np.array_equal(p.matrix_reply(13), p.matrix_reply(12))
    for code in (14, 15):  # damping and mass live in the OpenSees model
        assert not np.frombuffer(p.matrix_reply(code), float).any()
    for code in (5, 10, 12, 13, 14, 15, 99):
        assert p.decode(msg(p, code)).code == code
    with pytest.raises(Refused, match="short message"):
        p.decode(msg(p, 5)[:-8])


def test_client_integrator_state_is_what_the_client_sent():
    ci = ClientIntegrator(2, 0.01)
    s0 = ci.start(np.array([1.0, 2.0]), 0.3)
    assert s0.n == 0 and not s0.d.any() and s0.r.tolist() == [1.0, 2.0]
    ci.trial([1e-3, 2e-3], [0.1, 0.2], [0.0, 0.0])  # predictor
    s1 = ci.correct(np.array([7.0, 8.0]))
    assert s1.n == 1 and s1.d.tolist() == [1e-3, 2e-3] and s1.v.tolist() == [0.1, 0.2]
    ci.trial([1e-3, 2e-3], [0.15, 0.25], [3.0, 4.0])  # the client's update: corrected v, a
    ci.update_rates(s1)
    assert s1.v.tolist() == [0.15, 0.25] and s1.a.tolist() == [3.0, 4.0]
    ci.trial([2e-3, 2e-3], [9.0, 9.0], [9.0, 9.0])  # the next step's: not for s1
    ci.update_rates(s1)
    assert s1.v.tolist() == [0.15, 0.25]


def _pair(on_id):
    lis = socket.socket()
    lis.bind(("127.0.0.1", 0))
    lis.listen(1)
    cli = socket.create_connection(lis.getsockname())
    conn = SiteConnection(lis, on_id)
    return conn, cli


def _poll_until(conn, pred, timeout=5.0):
    got = []
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        got += conn.poll()
        if pred(got):
            return got
        time.sleep(0.005)
    raise AssertionError(f"only {got}")


def test_connection_frames_messages_split_anyhow_and_sees_eof():
    p = proto()
    conn, cli = _pair(p.handshake)
    data = client_id(2, 16) + np.arange(16.0).tobytes() + np.arange(16.0, 32.0).tobytes()
    for i in range(0, len(data), 37):  # in odd pieces
        cli.sendall(data[i:i + 37])
        time.sleep(0.002)
    got = _poll_until(conn, lambda g: len(g) == 2)
    assert [np.frombuffer(m, float)[0] for _k, m in got] == [0.0, 16.0]
    conn.send(b"x" * 8)
    assert cli.recv(8) == b"x" * 8
    cli.sendall(np.zeros(3).tobytes())  # a torn message, then the client goes
    cli.close()
    got = _poll_until(conn, lambda g: any(k == "eof" for k, _ in g))
    assert got == [("eof", "the client closed the connection in the middle of a message (24 of 128 bytes)")]
    assert conn.closed and conn.poll() == []


def test_connection_lets_a_refused_id_through():
    conn, cli = _pair(proto().handshake)
    cli.sendall(client_id(1))
    with pytest.raises(Refused, match="1 DOF"):
        _poll_until(conn, lambda g: False)
    conn.close()
    cli.close()


# ----------------------------------------------------------------------------------------- the rig
try:
    import openseespy.opensees  # noqa: F401
    OPENSEES = None
except Exception as exc:  # pragma: no cover - depends on the machine
    OPENSEES = f"openseespy cannot be loaded ({type(exc).__name__}: {exc})"

needs_opensees = pytest.mark.skipif(OPENSEES is not None, reason=str(OPENSEES))
LINE = re.compile(r"pdtm site: listening on 127\.0\.0\.1:(\d+)\n")


def site_run(d: Path, env: dict, ac: str, client, duration: str = SHORT, config=CONFIG, clock="sim") -> dict:
    """`pdtm site` in the background; once it prints its line, ``client(port, d)``; then the site's end."""
    out = d / "out"
    site = subprocess.Popen([sys.executable, "-m", "pdtm_ros.cli", "site", str(config), "--ac", ac, "--clock", clock,
                             "--port", "0", "--duration", duration, "--out", str(out), "--quiet", "--timeout", "600"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = site.stdout.readline()
    m = LINE.fullmatch(line)
    if m is None:
        site.kill()
        so, se = site.communicate()
        raise AssertionError(f"pdtm site did not print its line: {line!r}\n{so}\n{se}")
    try:
        got = client(int(m.group(1)), d, env)
        so, se = site.communicate(timeout=700)
    finally:
        if site.poll() is None:
            site.kill()
            site.communicate()
    result = json.loads((out / "result.json").read_text()) if (out / "result.json").exists() else None
    return {"code": site.returncode, "stdout": line + so, "stderr": se, "out": out, "client": got, "result": result}


def opensees_client(integrator="newmark", duration=SHORT, alpha=1.0, kill_at_step=None):
    """The OpenSees client (examples/opensees_hybrid.py); with ``kill_at_step``, SIGKILLed once `pdtm status`
    shows the site past that step."""
    def run(port, d, env):
        args = [sys.executable, str(EXAMPLE), "--port", str(port), "--duration", duration, "--integrator", integrator,
                "--alpha", repr(alpha), "--out", str(d / "client.json")]
        proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        if kill_at_step is not None:
            try:
                _wait_for(env, d / "out", lambda t: int((re.search(r"step (\d+)/", t) or [0, 0])[1]) >= kill_at_step,
                          f"past step {kill_at_step}")
            finally:
                proc.send_signal(signal.SIGKILL)
        log, _ = proc.communicate(timeout=700)
        if kill_at_step is None:
            assert proc.returncode == 0, log
            return json.loads((d / "client.json").read_text())
        return {"returncode": proc.returncode, "log": log}
    return run


def raw_client(*parts: bytes):
    """A client that sends ``parts`` and then waits for the site to close the connection."""
    def run(port, _d, _env):
        with socket.create_connection(("127.0.0.1", port)) as s:
            for part in parts:
                s.sendall(part)
            s.settimeout(120)
            got = b""
            while chunk := s.recv(4096):
                got += chunk
        return got
    return run


def _msg(code, d=(0.0, 0.0), t=0.0, size=8):
    out = np.zeros(size)
    out[0], out[1:3], out[7] = code, d, t
    return out.tobytes()


def _status(env, out) -> str:
    return pdtm("status", out, env=env, timeout=60).stdout


def _wait_for(env, out, pred, what, timeout=120.0) -> str:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        text = _status(env, out)
        if pred(text):
            return text
        time.sleep(0.5)
    raise AssertionError(f"never {what}: {text}")


OPERATOR_RUN = "1.0"  # s of El Centro: 100 PsD steps, long enough to pause mid-test


def operated_client(operator):
    """The OpenSees client; meanwhile, once the site is at step 5, ``operator(env, out)`` acts (its answers
    and the client's output are the outcome)."""
    def run(port, d, env):
        out = d / "out"
        proc = subprocess.Popen([sys.executable, str(EXAMPLE), "--port", str(port), "--duration", OPERATOR_RUN,
                                 "--out", str(d / "client.json")], cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
        try:
            _wait_for(env, out, lambda t: re.search(r"step ([5-9]|\d\d)/", t), "at step 5")
            got = operator(env, out)
            log, _ = proc.communicate(timeout=700)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 0, log
        return {**got, "client": json.loads((d / "client.json").read_text())}
    return run


def pause_and_resume(env, out) -> dict:
    pause = pdtm("pause", out, env=env, timeout=60)
    held = _wait_for(env, out, lambda t: "pdtc: paused" in t, "paused")
    # a later request the PDTC answers (it still holds after the same step: checked by the test)
    again = pdtm("pause", out, env=env, timeout=60).stdout + _status(env, out)
    resume = pdtm("resume", out, env=env, timeout=60)
    return {"pause": pause.stdout + pause.stderr, "held": held, "again": again, "resume": resume.stdout + resume.stderr}


def estop_and_reset(env, out) -> dict:
    estop = pdtm("estop", out, "--reason", "site rehearsal", env=env, timeout=60)
    held = _wait_for(env, out, lambda t: "pdtc: paused" in t, "paused")
    resume = pdtm("resume", out, env=env, timeout=60)
    reset = reset_after_the_hold_ramp(out, env=env)
    return {"estop": estop.stdout + estop.stderr, "held": held, "resume": (resume.returncode, resume.stderr),
            "reset": (reset.returncode, reset.stdout + reset.stderr)}


batch_scenario("site-estop", cost=3.0)(
    lambda d, env: site_run(d, env, "realistic", operated_client(estop_and_reset), OPERATOR_RUN))
batch_scenario("site-paused", cost=3.0)(
    lambda d, env: site_run(d, env, "realistic", operated_client(pause_and_resume), OPERATOR_RUN))
ALPHA = 2.0 / 3.0
KILL_AT_STEP = 10  # the killed client's: of the 200 steps of 2 s of El Centro
for _name, _ac, _client in (
        ("site-ideal", "ideal", opensees_client()),
        ("site-realistic", "realistic", opensees_client()),
        ("site-alphaos", "ideal", opensees_client("alphaos", alpha=ALPHA)),
        ("site-garbage", "ideal", raw_client(b"\x17\x03\x03garbage, not a genericClient ID" + bytes(20))),
        ("site-dofs", "ideal", raw_client(client_id(1))),
        ("site-nan", "ideal", raw_client(client_id(2), _msg(3), _msg(3, (float("nan"), 0.0), 0.01))),
        ("site-limit", "ideal", raw_client(client_id(2), _msg(3), _msg(3, (0.0, 0.25), 0.01))),
        ("site-killed", "realistic", opensees_client(duration="2.0", kill_at_step=KILL_AT_STEP))):
    if OPENSEES is None or _name in ("site-garbage", "site-dofs", "site-nan", "site-limit"):
        batch_scenario(_name, cost=1.5)(lambda d, env, ac=_ac, c=_client: site_run(d, env, ac, c))


@needs_opensees
@pytest.mark.batch_runs("site-ideal")
def test_opensees_newmark_explicit_through_the_ideal_site_equals_pdtm_simulate(batch_runs, reference):
    run = batch_runs["site-ideal"]
    assert run["code"] == 0, run["stderr"]
    hist, ref, _out = reference(SHORT, "ideal")
    ops = np.asarray(run["client"]["peak_displacement"])
    np.testing.assert_allclose(ops, ref["peak_displacement"], rtol=1e-5)
    # the site's own record of the test (its bag) is the same test, step by step
    res = run["result"]
    assert res["status"] == "completed" and res["bag_status"] == "completed" and res["steps"] == ref["steps"]
    np.testing.assert_allclose(res["peak_displacement"], ref["peak_displacement"], rtol=1e-5)
    assert np.max(np.abs(np.asarray(run["client"]["d"]) - hist["d"])) <= 1e-9 * np.abs(hist["d"]).max()
    site = res["site"]
    assert site["client_end"] == f"the client sent code 99 (die) after step {ref['steps']}"
    m = site["messages"]
    assert m["setTrialResponse"] == 2 * ref["steps"] + 1 and m["commitState"] == ref["steps"]
    assert m["getInitialStiff"] == 1 and m["die"] == 1
    assert f"{ref['steps']} steps" in run["stdout"]


@needs_opensees
@pytest.mark.batch_runs("site-realistic")
def test_opensees_through_the_realistic_site_equals_pdtm_simulate_realistic(batch_runs, reference, tmp_path):
    run = batch_runs["site-realistic"]
    assert run["code"] == 0, run["stderr"]
    hist, ref, _out = reference(SHORT, "realistic")
    np.testing.assert_allclose(run["client"]["peak_displacement"], ref["peak_displacement"], rtol=1e-5)
    res = run["result"]
    assert res["status"] == "completed" and res["bag_status"] == "completed"
    assert res["servo_ticks"] == ref["servo_ticks"]
    # what the client got is the load cell at the end of the hold, as the AC verified it: the same
    # measured forces as the reference's, step by step
    from pdtm_ros.records.history import history_from_bag

    site_hist = history_from_bag(res["bag"] and Path(res["bag"]), 2, ref["servo_rate_hz"])
    scale = np.abs(hist["f_meas"]).max()
    print("site realistic: max |f_meas - reference| / peak", np.abs(site_hist.f_meas - hist["f_meas"]).max() / scale,
          "max |d - reference| / peak", np.abs(site_hist.d - hist["d"]).max() / np.abs(hist["d"]).max())
    assert np.abs(site_hist.f_meas - hist["f_meas"]).max() <= 1e-5 * scale
    # pdtm analyze works on it
    done = pdtm("analyze", run["out"], "--out", tmp_path / "analysis", timeout=300)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "analysis" / "metrics.json").is_file()


@needs_opensees
@pytest.mark.batch_runs("site-alphaos")
def test_opensees_alpha_os_with_linear_initial_completes_and_is_near_the_projects_alpha_os(batch_runs, tmp_path):
    run = batch_runs["site-alphaos"]
    assert run["code"] == 0, run["stderr"]
    assert run["result"]["status"] == "completed"
    assert run["result"]["site"]["messages"]["getInitialStiff"] == 1
    text = CONFIG.read_text().replace("integrator: explicit_newmark", "integrator: alpha_os")
    cfg_path = tmp_path / "alpha_os.yaml"
    cfg_path.write_text(text)
    done = pdtm("simulate", cfg_path, "--duration", SHORT, "--ac", "ideal", "--out", tmp_path / "ref", "--quiet")
    assert done.returncode == 0, done.stderr
    ours = np.asarray(json.loads((tmp_path / "ref" / "result.json").read_text())["peak_displacement"])
    theirs = np.asarray(run["client"]["peak_displacement"])
    rel = np.abs(theirs - ours) / ours
    print(f"OpenSees AlphaOS({ALPHA:.4f}) vs the project's alpha_os (alpha {ALPHA:.4f}), peak floor displacement: "
          f"{theirs} vs {ours} m, relative difference {rel}")
    np.testing.assert_allclose(theirs, ours, rtol=1e-5)  # the same integrator on the same measured forces


@pytest.mark.parametrize("name, why", [
    ("site-garbage", "refused the client: malformed ID"),
    ("site-dofs", "refused the client: the client has 1 DOF(s), this site's building has 2 floor(s)"),
    ("site-nan", "refused the client: setTrialResponse (code 3): slot 1 is nan: NaN/inf refused"),
    ("site-limit", "refused the client: trial displacement 0.25 m on floor 2 is beyond the interlock limit 0.2 m"),
])
@pytest.mark.batch_runs("site-garbage", "site-dofs", "site-nan", "site-limit")
def test_a_client_that_breaks_the_protocol_is_refused(batch_runs, name, why):
    run = batch_runs[name]
    assert run["code"] == 2, (run["stdout"], run["stderr"])
    assert f"pdtm site: ABORTED: {why}" in run["stderr"]
    res = run["result"]
    assert res["status"] == "aborted" and res["reason"].startswith(why) and "\n" not in res["reason"]
    assert run["client"] == b""  # the connection was closed, nothing answered
    log = (run["out"] / "logs" / "site_server.log").read_text()
    assert sum(why in line for line in log.splitlines() if "[ERROR]" in line) == 1, log  # one line, on the log
    # nothing half-written: the bag is finalised (aborted), every file complete under its own name
    assert custom_data(run["out"] / "bag")["pdtm.status"] == "aborted"
    assert not [p for p in run["out"].rglob("*") if ".tmp" in p.name or p.name.endswith(".partial")]


@needs_opensees
@pytest.mark.batch_runs("site-killed")
def test_a_killed_client_ends_the_test_and_the_site_finalises_its_bag(batch_runs):
    run = batch_runs["site-killed"]
    assert run["client"]["returncode"] == -signal.SIGKILL, run["client"]["log"]
    assert run["code"] == 0, run["stderr"]
    res = run["result"]
    assert res["status"] == "completed" and res["bag_status"] == "completed"
    assert KILL_AT_STEP <= res["steps"] < 200  # killed mid-test: the steps it ran, not the motion's 200
    end = res["site"]["client_end"]
    assert re.fullmatch(r"(the client closed the connection|connection lost \(.*\)).* after step \d+", end), end
    assert end.endswith(f"after step {res['steps']}")
    assert f"the client: {end}" in run["stdout"]


def test_site_refuses_bad_arguments_and_writes_nothing(tmp_path):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    for args, why in ((["--port", "70000"], "pdtm site: error: argument --port: '70000' is no TCP port"),
                      (["--port", str(busy.getsockname()[1])],
                       f"pdtm: error: --port {busy.getsockname()[1]}: cannot listen on 127.0.0.1:{busy.getsockname()[1]}")):
        res = pdtm("site", CONFIG, *args, "--out", tmp_path / "x", timeout=60)
        assert res.returncode == 2 and why in res.stderr, res.stderr
        assert not (tmp_path / "x").exists()
    busy.close()
    bad = tmp_path / "bad.yaml"
    bad.write_text(CONFIG.read_text().replace("gd: [30.0, 30.0]", "gd: [3000.0, 3000.0]"))
    ac = load_config(str(bad)).sections["actuator_controller"]
    assert not all(k * f > g for k, f, g in zip(ac["kh"], ac["gf"], ac["gd"]))  # (5) Kh Gf > Gd broken
    res = pdtm("site", bad, "--ac", "realistic", "--out", tmp_path / "y", timeout=60)
    assert res.returncode == 2 and "(5)" in res.stderr, res.stderr
    assert not (tmp_path / "y").exists()


def _operated(batch_runs, name):
    """An operated scenario's run (the site completed) and what the operator saw."""
    run = batch_runs[name]
    assert run["code"] == 0, run["stderr"]
    return run, run["client"]


@needs_opensees
@pytest.mark.batch_runs("site-paused")
def test_pause_and_resume_of_the_site_end_exactly_as_an_uninterrupted_test(batch_runs, reference):
    run, op = _operated(batch_runs, "site-paused")
    assert "operator pause" in op["held"] and "holding after step" in op["held"], op
    held = int(op["held"].split("holding after step ")[1].split("/")[0])
    assert 5 <= held < 99 and f"holding after step {held}/" in op["again"]  # no step taken while held:
    assert f"paused after step {held}/" in op["again"]  # the PDTC's answer to a later pause says the same
    assert f"resumed after step {held}/" in op["resume"], op["resume"]
    hist, ref, _out = reference(OPERATOR_RUN, "realistic")
    np.testing.assert_allclose(op["client"]["peak_displacement"], ref["peak_displacement"], rtol=1e-5)
    from pdtm_ros.records.history import history_from_bag

    site_hist = history_from_bag(run["out"] / "bag", 2, ref["servo_rate_hz"])
    assert np.abs(site_hist.f_meas - hist["f_meas"]).max() <= 1e-9 * np.abs(hist["f_meas"]).max()
    assert run["result"]["status"] == "completed" and run["result"]["steps"] == ref["steps"]


@needs_opensees
@pytest.mark.batch_runs("site-estop")
def test_an_estop_trips_the_site_holds_and_a_reset_lets_it_go_on(batch_runs, reference):
    run, op = _operated(batch_runs, "site-estop")
    assert "interlock tripped: e-stop: site rehearsal" in op["estop"], op["estop"]
    assert "interlock: TRIPPED, 1 trip(s): e-stop: site rehearsal" in op["held"], op["held"]
    assert op["resume"][0] == 1 and "pdtm reset first" in op["resume"][1]  # nothing goes on without a reset
    assert op["reset"][0] == 0 and "interlock reset" in op["reset"][1], op["reset"]
    res = run["result"]
    _hist, ref, _out = reference(OPERATOR_RUN, "realistic")
    assert res["status"] == "completed" and res["steps"] == ref["steps"]  # the abandoned step ran again, once
    assert res["node_reports"]["actuator_controller"]["trips"] == "1"
    from pdtm_ros.io.bag import deserialize, read_messages

    steps = [int(deserialize(raw, "std_msgs/msg/Float64MultiArray").data[0])
             for _t, _s, raw in read_messages(run["out"] / "bag", ["/pdtc/state"])]
    assert sorted(steps) == list(range(ref["steps"] + 1))
    # a trip changes the test: the specimen went part of a step and back, and the instruments' noise draws
    # of the hold's ticks shift every later reading, so its peaks are not the uninterrupted test's: what the
    # client computed is checked against the site's own record of the same test
    peaks = np.asarray(op["client"]["peak_displacement"])
    np.testing.assert_allclose(peaks, res["peak_displacement"], rtol=1e-5)
    print("site e-stop: OpenSees peaks", peaks, "reference", ref["peak_displacement"])


@needs_opensees
def test_real_clock_site_completes(tmp_path, ros_env):
    """Real clock: the next command follows the newest DAQ sample when the client's displacement arrives
    (time goes on while OpenSees computes).  No operator: the rig's watchdogs ride out this machine's stalls
    (conftest.stall_tolerant), so nothing trips."""
    def client(port, d, env):
        proc = subprocess.run([sys.executable, str(EXAMPLE), "--port", str(port), "--duration", SHORT,
                               "--out", str(d / "client.json")], cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, timeout=700)
        assert proc.returncode == 0, proc.stdout
        return json.loads((d / "client.json").read_text())

    run = site_run(tmp_path, ros_env, "realistic", client, config=stall_tolerant(tmp_path), clock="real")
    assert run["code"] == 0, run["stderr"]
    res = run["result"]
    assert res["status"] == "completed" and res["clock"] == "real" and res["steps"] == 29
    assert res["node_reports"]["actuator_controller"]["trips"] == "0"
    assert res["site"]["client_end"] == "the client sent code 99 (die) after step 29"
