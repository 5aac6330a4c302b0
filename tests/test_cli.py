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
QHIL = [sys.executable, "-m", "services.cli.app"]
ROOT = Path(__file__).resolve().parents[1]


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
    assert "## Section 5.2 beyond the paper: the estimator, with its bound" in report  # issue 12's cases
    assert by_name["estimator/manoeuvre/ekf/misalign_0.02deg"]["config"]["navigator"]["calibration"] == "ekf"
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
    # an altimeter states at least its own noise; an initial uncertainty is a finite 1-sigma
    ("[altimeter]\nnoise_m = 2.0\naccuracy_m = 1.0\n", "altimeter.accuracy_m must be finite and >= altimeter.noise_m"),
    ("[navigator]\ninitial_position_sigma_m = -1.0\n", "initial_position_sigma_m must be finite and >= 0"),
    ("[navigator]\ninitial_tilt_sigma_rad = inf\n", "initial_tilt_sigma_rad must be finite and >= 0"),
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


# Every subcommand, with an option only it has (checked in its --help).
SUBCOMMANDS = {"reproduce": "--no-matrix", "benchmark": "--full-study", "sweep": "--scheduler",
               "run": "--imu-drop-every", "faults": "--only", "imu": "--framing", "cold-atom": "--fault",
               "altimeter": "--zenoh-listen",
               "router": "--max-wall", "navigator": "--system-id", "record": "--until-done", "recover": "broken",
               "replay": "--tol-position", "export-can": "--timestamps",
               "export-mavlink": "--topic", "export-ros2": "--format", "view": "--foxglove-allow-remote"}


def test_the_entry_point_offers_every_command_and_its_docstring_lists_them():
    from services.cli import app as cli
    parser = cli.build_parser("")
    sub = next(a for a in parser._actions if a.dest == "command")
    assert set(sub.choices) == set(SUBCOMMANDS)
    listed = {line.split()[1] for line in cli.__doc__.splitlines() if line.strip().startswith("qhil ")
              and len(line.split()) > 1 and not line.split()[1].isupper()}
    assert listed == set(SUBCOMMANDS)


@pytest.mark.parametrize("name", sorted(SUBCOMMANDS))
def test_each_command_builds_its_own_options(name, capsys):
    from services.cli import app as cli
    with pytest.raises(SystemExit) as e:
        cli.build_parser(name).parse_args([name, "--help"])
    assert e.value.code == 0
    assert SUBCOMMANDS[name] in capsys.readouterr().out
    # built as a name only (for ``qhil --help``), a command has no options of its own
    stub = next(a for a in cli.build_parser("")._actions if a.dest == "command").choices[name]
    assert [a.dest for a in stub._actions] == ["help"]


HEAVY = ("numba", "scipy", "numpy", "matplotlib", "pymavlink", "zenoh", "foxglove", "can", "cryptography", "pyarrow")


@pytest.mark.parametrize("name", [""] + sorted(SUBCOMMANDS))
def test_help_imports_nothing_heavy(name):
    """``qhil --help`` and ``qhil COMMAND --help`` build their parser without the heavy packages (what makes
    start-up slow; the wall time itself is measured by benchmarks/bench_cli_startup.py, not here)."""
    argv = [name, "--help"] if name else ["--help"]
    code = ("import sys; from services.cli import app as cli\n"
            "try:\n    cli.main(sys.argv[1:])\nexcept SystemExit:\n    pass\n"
            f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code, *argv], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "[]", (argv, r.stdout[-300:])


def test_option_tables_restated_for_a_fast_parser_equal_their_sources():
    """The parser's copies of defaults and choices (kept out of heavy modules) equal what they restate."""
    from hil.study import cli as core_cli
    from hil.kernel import CAL_MODES
    from hil.strapdown import MECHANISATIONS
    from protocols import mavlink_mapping as mm
    from services.bus import defaults
    assert core_cli.CALIBRATIONS == tuple(m for m in CAL_MODES if m != "none")
    assert core_cli.MECHANISATIONS == tuple(MECHANISATIONS)
    assert (defaults.MAVLINK_SYSTEM_ID, defaults.MAVLINK_COMPONENT_ID) == (mm.DEFAULT_SYSTEM_ID, mm.DEFAULT_COMPONENT_ID)
    from protocols import imu_can
    assert defaults.IMU_BASE_ID == imu_can.DEFAULT_BASE_ID


def test_run_fault_options_are_one_fault_config(tmp_path):
    from services.cli.app import build_parser
    from services.cli.commands import _faults
    from services.emulators.faults import FaultConfig
    parse = build_parser("run").parse_args
    assert _faults(parse(["run"])) == FaultConfig()
    assert _faults(parse(["run", "--imu-drop-every", "97", "--imu-corrupt-every", "89"])) == \
        FaultConfig(imu_drop_every=97, imu_corrupt_every=89)
    (tmp_path / "f.toml").write_text("[faults]\nimu_loss_rate = 0.01\n")
    args = parse(["run", "--faults", str(tmp_path / "f.toml"), "--fault", "ca_late_s=2", "--imu-drop-every", "5"])
    assert _faults(args) == FaultConfig(imu_loss_rate=0.01, ca_late_s=2.0, imu_drop_every=5)


def test_a_bad_fault_period_fails_with_one_line():
    p = subprocess.run(QHIL + ["run", "--imu-drop-every", "-1", "--duration", "1"], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == ["qhil: faults: fault imu_drop_every must be >= 0, got -1"]


@pytest.mark.parametrize("argv, line", [
    (["--speed", "max", "--can", "virtual:x"],
     "qhil: --speed max (lockstep) is for the embedded run; with --can give a factor, e.g. --speed 50"),
    (["--speed", "fast"], "qhil run: error: argument --speed: expected a number or max, got 'fast'"),
])
def test_a_speed_that_cannot_be_run_fails_with_one_line(argv, line):
    p = subprocess.run(QHIL + ["run", "--duration", "1"] + argv, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines()[-1] == line


def test_run_without_plot_writes_the_solutions_and_never_imports_matplotlib(tmp_path):
    """``qhil run --no-plot``: the summary and ``run_solutions.npz`` as with a plot, no ``run_error.png``, and
    matplotlib never imported (what the option is for: seconds of a run's end on a slow machine)."""
    out = tmp_path / "run"
    code = ("import sys; from services.cli import app as cli\n"
            f"rc = cli.main(['run', '--duration', '5', '--mavlink', '', '--no-plot', '--out', {str(out)!r}])\n"
            "print('matplotlib' in sys.modules, rc)")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "False 0", r.stdout[-500:]
    assert "horizontal error at 0.1 min" in r.stdout
    assert (out / "run_solutions.npz").is_file() and not (out / "run_error.png").exists()
