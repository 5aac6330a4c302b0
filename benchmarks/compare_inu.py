"""Compare qhil's strapdown navigator with inu (Inertial Navigation Utilities, D. Woodburn).

Both integrate the SAME error-free sensor data over the Brighton-Edinburgh flight
(about 6052 s, 200 Hz); the script prints the final and the largest horizontal
drift from the truth (m, at 1 s epochs) and the wall time of one flight.

Data and conventions (SI units: rad, m, s):

- Truth and sensors come from qhil (``hil.study.montecarlo.Flight``): true IMU
  increments over each 5 ms interval (k T, (k+1) T], body axes x forward,
  y right, z down; NED navigation frame; roll, pitch, yaw (zyx) Euler angles;
  geodetic lat, lon (rad) and ellipsoidal height (m).
- inu uses the same frames and Euler sequence (``r3f.rpy_to_dcm(rpy).T`` equals
  qhil's C_b^n).  ``inu.mech`` wants rates sampled once per step and integrates
  them by forward Euler over T, so it gets rate_k = increment_k / T and its
  stored state k is the state at t = k T.  inu's Earth rate is set to qhil's
  (7.2921159e-5 rad/s, the value the truth was built with; inu's own is
  7.2921151467e-5); both use the same Somigliana normal gravity.
- Vertical channel: qhil resets height and down velocity from the 10 Hz
  altimeter; inu gets the same altimeter heights, linearly interpolated to its
  200 Hz steps, through ``mech(hae_t=...)``, which overrides height and down
  velocity every step.  The "free" rows integrate the vertical channel with no
  aiding at all (both libraries).
- Horizontal drift uses qhil's ``earth.horizontal_error`` at the true height.
- Wall time: qhil after a numba warm-up; inu as shipped (pure Python loop).

Run:  .venv/bin/pip install -e '.[compare]' && .venv/bin/python benchmarks/compare_inu.py
"""
from __future__ import annotations

import os
import sys
import tempfile
import time

# Keep numba's cache and .pyc files out of the source tree.
os.environ.setdefault("NUMBA_CACHE_DIR", os.path.join(tempfile.gettempdir(), "compare_inu_numba"))
sys.dont_write_bytecode = True

import numpy as np  # noqa: E402
import inu  # noqa: E402

from hil import earth, scenario  # noqa: E402
from hil.study import montecarlo
from hil.navigator import Navigator, NavigatorConfig  # noqa: E402

inu.W_EI = earth.OMEGA_IE  # inu.mech_step reads this module constant on every call


def drift(t_s, lat, lon, fl):
    """Horizontal error (m) of a track (lat, lon rad) at times t_s (s) against the truth."""
    tr = fl.trajectory.state(t_s)
    return earth.horizontal_error(lat, lon, tr["h"], tr["lat"], tr["lon"])


def run_qhil(fl, mechanisation, hold_altitude):
    """qhil Navigator on the true increments; returns (epochs s, drift m, wall s)."""
    cfg = NavigatorConfig(mechanisation=mechanisation, calibration="none")
    alt_t, alt_h = (fl.alt_t, fl.alt_h) if hold_altitude else (None, None)
    Navigator(cfg, fl.initial).run(fl.imu_t[:400], fl.imu_truth[:400])  # numba warm-up
    t0 = time.perf_counter()
    sol = Navigator(cfg, fl.initial).run(fl.imu_t, fl.imu_truth, None, alt_t, alt_h)
    wall = time.perf_counter() - t0
    t_s = sol.t_ns * 1e-9
    return t_s, drift(t_s, sol.lat, sol.lon, fl), wall


def run_inu(fl, f_b, w_b, llh0, vne0, rpy0, hae_t):
    """inu.mech on rates f_b (m/s^2), w_b (rad/s), shape (K, 3); returns (epochs s, drift m, wall s)."""
    t0 = time.perf_counter()
    llh, _, _ = inu.mech(f_b, w_b, llh0, vne0, rpy0, fl.dt, hae_t=hae_t, show_progress=False)
    wall = time.perf_counter() - t0
    every = int(round(1.0 / fl.dt))  # stored state k is at t = k T: keep whole seconds
    k = np.arange(every, len(llh), every)
    t_s = k * fl.dt
    return t_s, drift(t_s, llh[k, 0], llh[k, 1], fl), wall


def main():
    fl = montecarlo.Flight(scenario.load("brighton-edinburgh"))
    T, ini = fl.dt, fl.initial
    llh0 = np.array([ini.lat, ini.lon, ini.h])
    vne0, rpy0 = np.asarray(ini.vel_ned, float), np.asarray(ini.euler, float)
    w_b, f_b = fl.imu_truth[:, :3] / T, fl.imu_truth[:, 3:] / T  # mean rates over each interval
    t_step = np.arange(len(fl.imu_truth)) * T  # inu step k starts at k T
    hae_held = np.interp(t_step, np.concatenate([[0.0], fl.alt_t * 1e-9]), np.concatenate([[ini.h], fl.alt_h]))

    rows = []
    for hold in (True, False):
        vert = "altimeter 10 Hz" if hold else "free"
        for mech in ("euler", "quaternion"):
            rows.append(("qhil", mech, vert, "qhil increments", run_qhil(fl, mech, hold)))
        vert_inu = "altimeter (interp. 200 Hz)" if hold else "free"
        rows.append(("inu", "mech (fwd Euler)", vert_inu, "qhil increments / T",
                     run_inu(fl, f_b, w_b, llh0, vne0, rpy0, hae_held if hold else None)))

    t_end = min(r[4][0][-1] for r in rows)  # last 1 s epoch every run reached
    print(f"Brighton-Edinburgh, error-free sensors, {fl.duration_s:.0f} s ({fl.duration_s / 60:.1f} min) at "
          f"{1 / T:.0f} Hz; drift compared at 1 s epochs up to t = {t_end:.0f} s; inu {inu_version()}")
    head = f"{'library':<8}{'mechanisation':<18}{'vertical channel':<28}{'sensor data':<24}" \
           f"{'final m':>12}{'max m':>12}{'wall s/flight':>15}"
    print(head)
    print("-" * len(head))
    for lib, mech, vert, data, (t_s, err, wall) in rows:
        keep = t_s <= t_end + 1e-9
        print(f"{lib:<8}{mech:<18}{vert:<28}{data:<24}{err[keep][-1]:>12.3f}{err[keep].max():>12.3f}{wall:>15.2f}")
    print("command: .venv/bin/python benchmarks/compare_inu.py")


def inu_version():
    from importlib.metadata import version
    return version("inu")


if __name__ == "__main__":
    main()
