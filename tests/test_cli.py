"""The qhil command: reproduce writes a valid results.json, report and figures; bad input fails cleanly."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from hil import scenario

CASES = ["uncalibrated", "calibrated_perfect", "gyro_only", "accel_only", "misalign_0.005deg", "misalign_0.01deg",
         "misalign_0.02deg", "gyro_noise_0.05urad", "gyro_noise_0.10urad", "gyro_noise_0.20urad", "duty_0.3",
         "duty_0.4", "duty_0.5", "freq_0.5hz", "freq_1hz", "freq_2hz", "freq_4hz", "freq_5hz"]
QHIL = [sys.executable, "-m", "hil.cli"]


def test_reproduce_small_run_writes_results_report_and_figures(tmp_path):
    out = tmp_path / "study"
    r = subprocess.run(QHIL + ["reproduce", "--out", str(out), "--realisations", "2", "--duration", "120",
                               "--noise-convention", "per-sample", "--calibration", "window"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    doc = json.loads((out / "results.json").read_text())
    by_name = {c["name"]: c for c in doc["cases"]}
    assert set(CASES) <= set(by_name)
    for name in CASES:
        c = by_name[name]
        assert c["realisations"] == 2 and c["duration_s"] == pytest.approx(120.0)
        assert 0 < c["final_mean_horizontal_error_m"] <= c["max_mean_horizontal_error_m"]
        assert c["config"]["navigator"]["noise_convention"] == "per-sample"
    assert by_name["uncalibrated"]["config"]["cold_atom"] is None
    assert by_name["duty_0.3"]["config"]["cold_atom"]["duty_cycle"] == 0.3
    assert by_name["freq_5hz"]["config"]["cold_atom"]["frequency_hz"] == 5.0
    assert by_name["misalign_0.02deg"]["config"]["cold_atom"]["misalignment_deg"] == 0.02
    assert by_name["gyro_noise_0.20urad"]["config"]["cold_atom"]["gyro_noise"] == pytest.approx(0.2e-6)
    assert by_name["gyro_only"]["config"]["navigator"]["calibrate"] == "gyro"
    assert any(n.startswith("matrix/density/running/") for n in by_name)
    report = (out / "REPORT.md").read_text()
    assert "| claim | measured here | rule | verdict |" in report
    for png in ("fig1_trajectory.png", "fig2_calibration.png", "fig3_misalignment.png", "fig4_gyro_noise.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "uncalibrated" in r.stdout and "factor" in r.stdout


def test_bad_scenario_fails_with_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[cold_atom]\nduty = 0.5\n")
    r = subprocess.run(QHIL + ["reproduce", "--out", str(tmp_path / "x"), "--scenario", str(bad)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("qhil:")]
    assert len(lines) == 1 and "unknown key(s) duty" in lines[0] and "duty_cycle" in lines[0]


@pytest.mark.parametrize("text,needle", [
    ("[route]\nspeed_mps = 'fast'\n", "route].speed_mps: expected float"),
    ("[imu]\ngrade = 'toy'\n", "unknown IMU grade 'toy'"),
    ("[wind]\nspeed = 3\n", "unknown section(s) wind"),
    ("[route\n", "not valid TOML"),
    ("[[route.manoeuvres]]\nkind = 'loop'\nstart_s = 1.0\nduration_s = 2.0\nchange = 3.0\n", "'turn' or 'climb'"),
])
def test_scenario_errors_say_what_to_fix(tmp_path, text, needle):
    p = tmp_path / "s.toml"
    p.write_text(text)
    with pytest.raises(scenario.ScenarioError, match=None) as e:
        scenario.load(p)
    assert needle in str(e.value)


def test_shipped_scenarios_load():
    for name in ("brighton-edinburgh", "manoeuvres"):
        s = scenario.load(name)
        assert s.imu.rate_hz == 200.0
    with pytest.raises(scenario.ScenarioError, match="shipped"):
        scenario.load("nowhere")
