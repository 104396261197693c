"""The main job, `pdtm demo`, end to end on a short motion: the reference run, the sim-clock rig of the same
test (the default rig: the plant composed) and the paper's Figure 2; its rig-vs-reference difference must be <= 1e-9."""
import json
import re

import pytest
import yaml
from conftest import CONFIG, SHORT, batch_run

DIFF = re.compile(r"rig vs reference, largest relative difference of d, v, a, x_meas, f_meas: (\S+)")


def _short_config(d):
    """The shipped test cut to SHORT s of El Centro (`pdtm demo` takes no --duration: the config says it)."""
    doc = yaml.safe_load(CONFIG.read_text())
    doc["pdtc"]["ros__parameters"]["motion"]["duration"] = float(SHORT)
    path = d / "short.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


# run with the session's other sim-clock runs (conftest.batch_run): a reference run, a rig, an ideal-AC run
batch_run("demo", timeout=300, cost=1.5)(lambda d: ("demo", _short_config(d), "--out", d / "out", "--quiet"))


@pytest.mark.batch_runs("demo")
def test_demo_rig_equals_reference_and_writes_figure_2(batch_runs):
    proc, out = batch_runs["demo"]
    assert proc.returncode == 0, f"pdtm demo failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    found = DIFF.search(proc.stdout)
    assert found, f"no rig-vs-reference line in the demo's output:\n{proc.stdout}"
    assert float(found.group(1)) <= 1e-9, found.group(0)
    assert found.group(1) == "0.0e+00", f"the sim rig is bit for bit the reference: {found.group(0)}"
    # the rig's outputs and the reference's: the whole short test (29 PsD steps, conftest.SHORT)
    rig = json.loads((out / "rig" / "result.json").read_text())
    ref = json.loads((out / "reference" / "result.json").read_text())
    assert rig["status"] == ref["status"] == "completed" and rig["steps"] == ref["steps"] == 29
    assert "29 PsD steps" in proc.stdout and rig["servo_ticks"] == 29 * 160, proc.stdout
    assert (out / "rig" / "bag" / "metadata.yaml").is_file()
    # Figure 2 (the rig against the ideal-AC test) with its metrics
    analysis = out / "analysis"
    for name in ("figure2.png", "metrics.json", "summary.md"):
        assert (analysis / name).is_file() and (analysis / name).stat().st_size > 0, name
    assert (analysis / "figure2.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    metrics = json.loads((analysis / "metrics.json").read_text())
    errors = metrics["global_errors"]
    assert [g["floor"] for g in errors] == [1, 2]
    for g in errors:  # printed by the demo, as in the metrics
        assert f"floor {g['floor']}: realistic vs ideal AC, RMS error {g['rms_error_pct']:.2f} %" in proc.stdout
    assert (out / "ideal" / "result.json").is_file()
