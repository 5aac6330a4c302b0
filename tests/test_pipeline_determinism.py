"""Same input, same output: repeated embedded runs of one scenario and seed are bit-identical.

The navigator's output depends on the data alone (its horizon waits for every stream that can
still change the solution), so wall-clock timing, thread scheduling and how far the navigator
lags its emulators must not show.  The runs go at 400x, where the emulators finish long before
the navigator has drained their data: a navigator that took a finished peer for an exhausted one
skipped the last windows and altimeter fixes still queued, and one that took its own backlog for
a peer's dropout skipped minutes of altimeter fixes.  A lockstep run (``--speed max``, the embedded
default), whose emulators wait on the navigator's backlog instead of the wall clock, gives the same.
"""
import numpy as np

from hil import scenario
from hil.study.montecarlo import Flight
from services.bus.common import LOCKSTEP, RunOptions
from services.cli.pipeline import run_embedded


def test_repeated_embedded_runs_are_identical(tmp_path):
    scn = scenario.load()
    opts = RunOptions(speed=400.0, duration_s=300.0)
    flight = Flight(scn, 300.0)
    # recording every bus loads the machine further, so the navigator lags its emulators by seconds
    runs = [run_embedded(scn, opts, None, flight=flight, record=str(tmp_path / f"run{i}.mcap")) for i in range(3)]
    # lockstep (--speed max): the emulators paced by the navigator's backlog instead of the wall clock
    runs.append(run_embedded(scn, RunOptions(speed=LOCKSTEP, duration_s=300.0), None, flight=flight,
                             record=str(tmp_path / "lockstep.mcap")))
    ref = runs[0]
    n_alt = int(300.0 * scn.altimeter.rate_hz)
    n_win = int(300.0 * scn.cold_atom.frequency_hz)
    for r in runs:
        assert r.counters["imu.received"] == 300.0 * scn.navigator_config().imu_rate_hz  # nothing lost
        assert r.nav_counters["altitude_fixes"] == n_alt
        assert r.nav_counters["windows_applied_gyro"] == r.nav_counters["windows_applied_accel"] == n_win
        assert np.array_equal(r.calibrated.t_ns, ref.calibrated.t_ns)
        assert np.array_equal(r.calibrated.rows, ref.calibrated.rows)
        assert np.array_equal(r.uncalibrated.rows, ref.uncalibrated.rows)


def test_the_service_applies_every_window_with_no_dead_time_between_them():
    """Cold-atom windows with no dead time (duty cycle 1), their edges 2.5 ms off the IMU's 5 ms grid: each
    window starts inside the increment that closes the one before.  On the buses, lockstep, every window
    that ends in the run is applied, none missed (the WINDOW modes' horizon takes that shared increment:
    hil.navigator.Navigator.window_horizon), and a paced run gives the same solutions to the last bit."""
    import dataclasses
    base = scenario.load()
    duration = 20.0
    for mode in ("both", "running"):
        scn = dataclasses.replace(base, cold_atom=dataclasses.replace(base.cold_atom, duty_cycle=1.0, offset_s=0.0025),
                                  navigator=dataclasses.replace(base.navigator, calibration=mode))
        flight = Flight(scn, duration)
        n_win = 39  # windows [0.0025 + k/2, 0.0025 + (k + 1)/2] s ending by 20 s
        runs = [run_embedded(scn, RunOptions(speed=s, duration_s=duration), None, flight=flight)
                for s in (LOCKSTEP, 50.0)]
        for r in runs:
            c = r.nav_counters
            assert c["windows_missed"] == 0, mode
            assert c["windows_applied_gyro"] == c["windows_applied_accel"] == n_win, mode
            assert np.array_equal(r.calibrated.rows, runs[0].calibrated.rows), mode
