"""Bounds shared by tests, each derived from the physics of what it guards."""
from __future__ import annotations

import numpy as np

from hil.imu_model import grade


def bridging_sigma_m(imu_t: np.ndarray, missing: np.ndarray, t_end_s: float) -> float:
    """1-sigma (m, per horizontal axis) of the change in final position that bridging the
    ``missing`` samples with the last accepted row should make, by linear error propagation.

    A bridged row is the last accepted row, so its error against the sample it replaces is the
    difference of two white-noise draws (cruise: the true increments change negligibly in 5 ms);
    within one gap the last row's draw is common to every bridged row.  A velocity increment error
    e at t moves the final position by e (T - t); an angle increment error tilts the platform and
    moves it by g e (T - t)^2 / 2 (over 60 s, far below the Schuler period).  Per-increment noise:
    the scenario's aviation grade, density reading (Table 1: sigma = noise x sqrt(dt)).
    """
    g = grade("aviation")
    s_dv, s_th = g.accel_noise * np.sqrt(0.005), g.gyro_noise * np.sqrt(0.005)
    var = 0.0
    idx = np.flatnonzero(missing)
    for run in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1):
        if not len(run):
            continue
        tau = t_end_s - imu_t[run] * 1e-9
        for s, w in ((s_dv, tau), (s_th, 9.81 * tau ** 2 / 2)):
            var += s ** 2 * (w.sum() ** 2 + (w ** 2).sum())  # common last-row draw + each own draw
    return float(np.sqrt(var))


CROSS_MACHINE_ROUNDOFF = (1e-9, 1e-12, 1e-13)
"""Largest position (m, ECEF distance), velocity (m/s) and attitude (rad) difference a golden recording's replay
may show against its recorded solutions on a machine other than the one that recorded it.

The navigator is deterministic, but its last bits depend on the CPU (the likely cause, not isolated: numpy picks
its float64 kernels for sin, cos, exp and the like at run time, for AVX-512 or AVX2, and these differ in the
last bit).  On the machine type that recorded them the
goldens replay exactly; on an AVX2-only AMD EPYC every one of the five differed, by at most 9.1e-12 m,
2.8e-14 m/s and 1.7e-15 rad (``replayer.check(path, tolerances=(0, 0, 0))`` on each).  Those are a few
units in the last place: the ULP of a 3000 m height is 4.5e-13 m, of a 100 m/s velocity 1.4e-14 m/s, of
a unit quaternion's component 1.1e-16.  The bounds are about 100 times the largest seen, so roundoff that
grows over a longer golden still passes, and 1000 times below the smallest real change a test must catch
(1e-6 m, issue 16: the replayer's default tolerance of 1e-4 m would let that pass)."""
