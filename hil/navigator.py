"""The navigator: strapdown INS with online cold-atom calibration, behind one API.

:class:`Navigator` is what the Monte Carlo runner, the navigator service and
replay all call.  Data go in with their own time tags (``add_imu``,
``add_cold_atom``, ``add_altitude``); ``advance(until_ns)`` integrates everything
up to that data time and returns the solutions it produced.  The caller decides
how far the data are final (the service: up to the cold-atom and altimeter
streams' watermarks; a batch run: the end of the flight), so the solution never
depends on arrival order or timing, only on the data.

All numerics happen in :func:`hil.kernel.run_block`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hil import estimator as est
from hil import kernel as kn
from hil import strapdown as sd
from hil.imu_model import NOISE_CONVENTIONS, grade, increment_sigma


HISTORY_NS = 10_000_000_000
"""Data time (ns) of integrated increments kept for windows that arrive late (RUNNING mode): a
window is applied exactly if its start is at most this old when it arrives, else counted missed."""


@dataclass(frozen=True)
class NavigatorConfig:
    """How the navigator integrates and calibrates.

    mechanisation: "quaternion" (default, coning/sculling) or "euler" (the paper's eqs. 5-11);
    calibration: "none", "running", "window" or "both" (see :mod:`hil.kernel`), "ekf" (the
    Kalman filter of the IMU's errors and the cold-atom sensor's misalignment, :mod:`hil.estimator`)
    or "bound" (the same filter told the realisation's true errors, :meth:`Navigator.know_errors`:
    the bound no estimator beats but by noise);
    calibrate: which sensors the cold-atom data calibrate: "gyro", "accel" or "both";
    imu_grade / noise_convention: the classical IMU's datasheet, which sets the
    filter's prior (bias sigma^2) and the noise it expects in a window;
    imu_rate_hz: nominal increment rate; gyro_bias_walk rad/s/sqrt(s) and
    accel_bias_walk m/s^2/sqrt(s): random-walk process noise of the bias filter
    (0 = constant biases, the paper's model); output_rate_hz: solution rows per second;
    misalignment_sigma_deg: the ``ekf`` filter's prior 1-sigma of each angle of the cold-atom
    sensor's misalignment (deg: the installation's tolerance; 0 = known to be aligned; None = the
    scenario's ``cold_atom.misalignment_deg``, the tolerance its realisations are drawn with, which
    :meth:`hil.scenario.Scenario.navigator_config` fills in; 0 where no scenario does);
    initial_position_sigma_m (m, each of north, east, down), initial_velocity_sigma_mps (m/s, each axis) and
    initial_tilt_sigma_rad (rad, roll and pitch): the 1-sigma uncertainty of the initial state the navigator is
    given (a GNSS fix and a levelling at the hand-over), where the covariance it reports starts
    (:mod:`hil.error_budget`); they do not change the solution.
    """
    mechanisation: str = "quaternion"
    calibration: str = "running"
    calibrate: str = "both"
    imu_grade: str = "aviation"
    noise_convention: str = "density"
    imu_rate_hz: float = 200.0
    gyro_bias_walk: float = 0.0
    accel_bias_walk: float = 0.0
    output_rate_hz: float = 1.0
    misalignment_sigma_deg: float | None = None
    initial_position_sigma_m: float = 3.0
    initial_velocity_sigma_mps: float = 0.05
    initial_tilt_sigma_rad: float = 5e-5

    def __post_init__(self):
        checks = (("mechanisation", sd.MECHANISATIONS), ("calibration", kn.CAL_MODES),
                  ("calibrate", kn.CAL_SENSORS), ("noise_convention", NOISE_CONVENTIONS))
        for name, allowed in checks:
            if getattr(self, name) not in allowed:
                raise ValueError(f"navigator.{name} must be one of {', '.join(allowed)}; got {getattr(self, name)!r}")
        grade(self.imu_grade)
        if not self.output_rate_hz > 0 or not self.imu_rate_hz > 0:
            raise ValueError("navigator.output_rate_hz and imu_rate_hz must be > 0")
        m = self.misalignment_sigma_deg
        if m is not None and (isinstance(m, bool) or not isinstance(m, (int, float)) or not m >= 0):
            raise ValueError(f"navigator.misalignment_sigma_deg must be >= 0; got {self.misalignment_sigma_deg!r}")
        for name in ("initial_position_sigma_m", "initial_velocity_sigma_mps", "initial_tilt_sigma_rad"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v < float("inf"):
                raise ValueError(f"navigator.{name} must be finite and >= 0; got {v!r}")

    @property
    def uses_estimator(self) -> bool:
        """Whether the calibration is the Kalman filter of :mod:`hil.estimator` (``ekf``, ``bound``)."""
        return bool(kn.CAL_MODES[self.calibration] & kn.EKF)


@dataclass
class Solutions:
    """Solution rows: t_ns int64 (n,), and per row lat, lon (rad), h (m), vel_ned (m/s),
    quat_nb (w, x, y, z), gyro_bias (rad/s), accel_bias (m/s^2)."""
    t_ns: np.ndarray
    rows: np.ndarray

    @property
    def lat(self):
        return self.rows[:, kn.O_LAT]

    @property
    def lon(self):
        return self.rows[:, kn.O_LON]

    @property
    def h(self):
        return self.rows[:, kn.O_H]

    @property
    def vel_ned(self):
        return self.rows[:, kn.O_VEL:kn.O_VEL + 3]

    @property
    def quat_nb(self):
        return self.rows[:, kn.O_QUAT:kn.O_QUAT + 4]

    @property
    def gyro_bias(self):
        return self.rows[:, kn.O_BIAS:kn.O_BIAS + 3]

    @property
    def accel_bias(self):
        return self.rows[:, kn.O_BIAS + 3:kn.O_BIAS + 6]

    @staticmethod
    def concat(parts: list["Solutions"]) -> "Solutions":
        if not parts:
            return Solutions(np.zeros(0, np.int64), np.zeros((0, kn.OUT_SIZE)))
        return Solutions(np.concatenate([p.t_ns for p in parts]), np.vstack([p.rows for p in parts]))


@dataclass
class InitialState:
    """Initial condition at time t_ns (ns): lat, lon (rad), h (m), vel_ned (m/s), euler (roll, pitch, yaw rad)."""
    t_ns: int
    lat: float
    lon: float
    h: float
    vel_ned: np.ndarray
    euler: np.ndarray


@dataclass
class _Pending:
    imu_t: list = field(default_factory=list)
    imu: list = field(default_factory=list)
    windows: dict = field(default_factory=dict)
    alt: list = field(default_factory=list)


class Navigator:
    """Strapdown INS with cold-atom calibration; see the module docstring for the data flow."""

    def __init__(self, config: NavigatorConfig, initial: InitialState):
        self.config = config
        self.mech = sd.MECHANISATIONS[config.mechanisation]
        self.nav = sd.initial_state(initial.lat, initial.lon, initial.h, initial.vel_ned, *initial.euler)
        self.clock = np.zeros(kn.CLOCK_SIZE, dtype=np.int64)
        self.clock[kn.T_NS] = initial.t_ns
        g = grade(config.imu_grade)
        dt = 1.0 / config.imu_rate_hz
        s_th, s_dv = increment_sigma(g, config.noise_convention, dt)
        self.cal = np.zeros(kn.CAL_SIZE)
        self.cal[kn.PVAR:kn.PVAR + 3] = g.gyro_bias ** 2
        self.cal[kn.PVAR + 3:kn.PVAR + 6] = g.accel_bias ** 2
        self.cal[kn.T_LAST] = initial.t_ns * 1e-9
        if config.uses_estimator:
            sigma = est.prior_sigma(g.gyro_bias, g.accel_bias, np.radians(config.misalignment_sigma_deg or 0.0),
                                    g.gyro_scale, g.gyro_nonorthogonality, g.accel_scale, g.accel_nonorthogonality)
            self.cal[kn.EKF0:] = est.new_state(np.zeros(est.NX), sigma)
        self.calp = np.zeros(kn.CALP_SIZE)
        self.calp[kn.P_MODE] = kn.CAL_MODES[config.calibration]
        self.calp[kn.P_SENSORS] = kn.CAL_SENSORS[config.calibrate]
        self.calp[kn.P_VAR_INC:kn.P_VAR_INC + 3] = s_th ** 2
        self.calp[kn.P_VAR_INC + 3:kn.P_VAR_INC + 6] = s_dv ** 2
        self.calp[kn.P_Q:kn.P_Q + 3] = config.gyro_bias_walk ** 2
        self.calp[kn.P_Q + 3:kn.P_Q + 6] = config.accel_bias_walk ** 2
        self.out_period_ns = int(round(1e9 / config.output_rate_hz))
        self.clock[kn.NEXT_OUT_NS] = (initial.t_ns // self.out_period_ns + 1) * self.out_period_ns
        self._pending = _Pending()
        self._history: list[tuple[np.ndarray, np.ndarray]] = []  # blocks of integrated raw increments
        self._history_start = initial.t_ns  # state time (ns) before the history's first increment
        self._history_cut = initial.t_ns  # end (ns) of the last consumed window

    # -- state ------------------------------------------------------------
    @property
    def t_ns(self) -> int:
        """Data time (ns) up to which the navigator has integrated."""
        return int(self.clock[kn.T_NS])

    @property
    def bias_estimate(self) -> np.ndarray:
        """Current bias estimates: gyro (rad/s) x3, accel (m/s^2) x3."""
        return self.cal[kn.BIAS:kn.BIAS + 6].copy()

    @property
    def bias_variance(self) -> np.ndarray:
        """Variances of the bias estimates: gyro ((rad/s)^2) x3, accel ((m/s^2)^2) x3."""
        return self.cal[kn.PVAR:kn.PVAR + 6].copy()

    @property
    def estimator_state(self) -> np.ndarray:
        """The ``ekf`` filter's state (27,; :mod:`hil.estimator`: biases, misalignment rad, M)."""
        return self.cal[kn.EKF0 + est.X:kn.EKF0 + est.X + est.NX].copy()

    @property
    def estimator_covariance(self) -> np.ndarray:
        """The ``ekf`` filter's covariance (27, 27), in the state's units squared."""
        return self.cal[kn.EKF0 + est.P:kn.EKF0 + est.P + est.NX * est.NX].reshape(est.NX, est.NX).copy()

    @property
    def misalignment_estimate(self) -> np.ndarray:
        """Estimated misalignment of the cold-atom sensor (roll, pitch, yaw of eq. 14, rad); zeros
        unless the calibration is ``ekf`` or ``bound``."""
        return self.estimator_state[est.MIS:est.MIS + 3]

    @property
    def misalignment_variance(self) -> np.ndarray:
        """Variances (rad^2) of :attr:`misalignment_estimate`."""
        return np.diag(self.estimator_covariance)[est.MIS:est.MIS + 3].copy()

    def residual_error_variances(self, duty: float, f_body=(0.0, 0.0, -9.81), w_body=(0.0, 0.0, 0.0)):
        """(accelerometer (m/s^2)^2, gyro (rad/s)^2) variance of what calibration leaves of the IMU's
        error on a horizontal axis: the ``ekf`` filter's joint covariance through
        :func:`hil.estimator.horizontal_error_variances` (cold-atom ``duty`` cycle, body specific force
        m/s^2 and rate rad/s, level flight by default); other modes: the mean bias variance."""
        if self.config.uses_estimator:
            return est.horizontal_error_variances(self.estimator_state, self.estimator_covariance, duty,
                                                  f_body, w_body)
        var = self.bias_variance
        return float(np.mean(var[3:])), float(np.mean(var[:3]))

    def know_errors(self, truth: np.ndarray) -> None:
        """Give the ``ekf``/``bound`` filter a realisation's true errors (27,: :func:`hil.estimator.state_of_errors`)
        with no uncertainty: it then only removes them, so the result is limited by noise alone."""
        if not self.config.uses_estimator:
            raise ValueError("know_errors needs calibration 'ekf' or 'bound'")
        self.cal[kn.EKF0:] = est.new_state(np.asarray(truth, float), np.zeros(est.NX))
        self.cal[kn.BIAS:kn.BIAS + 6] = truth[:6]
        self.cal[kn.PVAR:kn.PVAR + 6] = 0.0

    @property
    def counters(self) -> dict[str, int]:
        """Calibration counters: windows applied / null per sensor, windows missed, altimeter fixes."""
        c = self.cal
        return {"windows_applied_gyro": int(c[kn.N_APPLIED_G]), "windows_applied_accel": int(c[kn.N_APPLIED_A]),
                "windows_null_gyro": int(c[kn.N_NULL_G]), "windows_null_accel": int(c[kn.N_NULL_A]),
                "windows_missed": int(c[kn.N_MISSED]), "altitude_fixes": int(c[kn.N_ALT])}

    # -- batch ------------------------------------------------------------
    def run(self, imu_t, imu, cold_atom=None, alt_t=None, alt_h=None) -> Solutions:
        """Integrate a whole recording at once: increments (int64 ns, (n, 6)), optional cold-atom
        windows (:class:`hil.cold_atom.ColdAtomMeasurements`, or window rows keyed (t0, t1) as
        :func:`set_window_row` builds them) and altimeter fixes (ns, m)."""
        win_t0, win_t1, win = windows_from_rows(cold_atom) if isinstance(cold_atom, dict) else windows_array(cold_atom)
        alt_t = np.zeros(0, np.int64) if alt_t is None else np.asarray(alt_t, np.int64)
        alt_h = np.zeros(0) if alt_h is None else np.asarray(alt_h, float)
        return self._run(np.asarray(imu_t, np.int64), np.asarray(imu, float), win_t0, win_t1, win, alt_t, alt_h)

    def _run(self, imu_t, imu, win_t0, win_t1, win, alt_t, alt_h, hist_t=None, hist=None):
        n_out = int(np.count_nonzero(np.diff(np.concatenate([[self.t_ns], imu_t]) // self.out_period_ns) > 0))
        out_t = np.zeros(n_out, np.int64)
        out = np.zeros((n_out, kn.OUT_SIZE))
        if hist_t is None:
            hist_t, hist = np.array([self.t_ns], np.int64), np.zeros((0, 6))
        k, ja, o = kn.run_block(self.mech, self.nav, self.clock, self.cal, self.calp, imu_t, imu,
                                win_t0, win_t1, win, alt_t, alt_h, self.out_period_ns, out_t, out,
                                hist_t, hist)
        self._consumed = (k, ja)
        return Solutions(out_t[:o], out[:o])

    # -- streaming --------------------------------------------------------
    def add_imu(self, t_ns: int, increments) -> None:
        """Queue one increment row (dtheta rad x3, dv m/s x3) ending at ``t_ns``."""
        self._pending.imu_t.append(int(t_ns))
        self._pending.imu.append(np.asarray(increments, float))

    def add_cold_atom(self, sensor: str, t0_ns: int, t1_ns: int, integral, sigma, valid: bool) -> None:
        """Queue one cold-atom measurement: ``sensor`` "gyro" (integral rad, sigma rad/s) or
        "accel" (m/s, m/s^2) over the window [t0_ns, t1_ns]."""
        set_window_row(self._pending.windows, sensor, t0_ns, t1_ns, integral, sigma, valid)

    def add_altitude(self, t_ns: int, h: float) -> None:
        """Queue one altimeter fix: ellipsoidal height ``h`` (m) at ``t_ns``."""
        self._pending.alt.append((int(t_ns), float(h)))

    @property
    def late_windows(self) -> bool:
        """Whether a window may arrive after the navigator has integrated into it (RUNNING mode:
        the running estimate changes only at the window's end, so integrating the window's
        increments needs nothing from its measurement; see :func:`hil.kernel.late_window_ok`)."""
        return int(self.calp[kn.P_MODE]) == kn.RUNNING

    def accepts_window(self, t0_ns: int, t1_ns: int) -> bool:
        """Whether a window [t0_ns, t1_ns] queued now will be applied (not counted missed):
        it starts at or after the state's time, or it can be applied late from the history."""
        if t0_ns >= self.t_ns:
            return True
        hist_t, _ = self._history_arrays()
        return bool(kn.late_window_ok(int(self.calp[kn.P_MODE]), t0_ns, t1_ns, hist_t)
                    or kn.starts_in_last_increment(t0_ns, hist_t))

    def window_horizon(self, t0_next_ns: int) -> int:
        """How far (data time, ns) increments may be integrated before the cold-atom window that starts
        at ``t0_next_ns`` is known, in the WINDOW modes (which re-integrate a window, so stop at its start):
        ``t0_next_ns``, or the end of the increment queued across it if that increment also closes a
        queued window (less dead time than one increment): it is integrated as that window's last, and
        the next window takes its share from the history (:func:`hil.kernel.starts_in_last_increment`)."""
        ts = self.t_ns
        for te in self._pending.imu_t:  # in the kernel's order, skipping those that do not advance the time
            if te <= ts:
                continue
            if te > t0_next_ns:
                closes = any(ts < t1 <= t0_next_ns for _, t1 in self._pending.windows)
                return te if closes else t0_next_ns
            ts = te
        return t0_next_ns

    def pending_window_ends(self) -> list[int]:
        """The end times (ns) of the cold-atom windows queued and not yet applied, in time order."""
        return sorted(t1 for _, t1 in self._pending.windows)

    def advance(self, until_ns: int) -> Solutions:
        """Integrate every queued datum up to data time ``until_ns``; return the new solutions.

        Without late windows (WINDOW modes), the block stops short of any queued window that has
        not ended by ``until_ns``, or whose end the increments queued up to ``until_ns`` do not reach,
        so a window is always integrated whole.  In RUNNING mode a
        window may be queued after the state has passed its start (the service's horizon is the
        next window's end), and is applied from the history of raw increments kept here
        (:data:`HISTORY_NS`), which gives the same result as a batch run to the last bit.
        """
        p = self._pending
        imu_t = np.asarray(p.imu_t, np.int64)
        if not self.late_windows:
            for (t0, t1) in p.windows:
                if t0 < until_ns < t1:
                    until_ns = t0
            # a window ended by until_ns whose closing increment ends after it: not this time (and
            # then perhaps not the one before it either, if the two share that increment)
            while True:
                reach = max(self.t_ns, int(imu_t[imu_t <= until_ns].max(initial=self.t_ns)))
                short = [t0 for (t0, t1) in p.windows if reach < t1 <= until_ns]
                if not short:
                    break
                until_ns = min(short)
        take = imu_t <= until_ns
        if not take.any():
            return Solutions.concat([])
        imu = np.vstack([p.imu[i] for i in np.flatnonzero(take)])
        keys = sorted(w for w in p.windows if w[1] <= until_ns)
        win_t0 = np.array([w[0] for w in keys], np.int64)
        win_t1 = np.array([w[1] for w in keys], np.int64)
        win = np.array([p.windows[w] for w in keys]).reshape(-1, kn.WIN_SIZE)
        alts = sorted(a for a in p.alt if a[0] <= until_ns)
        hist_t = hist = None
        if len(keys) and keys[0][0] < self.t_ns:
            hist_t, hist = self._history_arrays()
        t_before = self.t_ns
        sol = self._run(imu_t[take], imu, win_t0, win_t1, win,
                        np.array([a[0] for a in alts], np.int64), np.array([a[1] for a in alts], float),
                        hist_t, hist)
        k = self._consumed[0]
        self._remember(t_before, imu_t[take], imu, keys[k - 1][1] if k else None)
        p.imu_t = [t for t, keep in zip(p.imu_t, take) if not keep]
        p.imu = [x for x, keep in zip(p.imu, take) if not keep]
        for w in keys[:k]:
            del p.windows[w]
        p.alt = [a for a in p.alt if a[0] > until_ns]
        return sol

    # -- the history of integrated increments (late windows) ---------------
    def _remember(self, t_before: int, imu_t, imu, last_window_t1: int | None) -> None:
        """Keep the raw increments just integrated (from ``t_before``) for late windows (RUNNING), and
        for a window that starts inside the increment closing the one before (every mode), and drop
        what no window can need: blocks ending at or before the last consumed window's end
        (windows do not overlap) or more than HISTORY_NS before the state's time."""
        if not len(imu_t):
            return
        h = self._history
        if not h:
            self._history_start = t_before
        # the increments the kernel integrated: time tags strictly after the state's time, increasing
        keep = imu_t > np.maximum.accumulate(np.concatenate([[t_before], imu_t[:-1]]))
        h.append((imu_t[keep], imu[keep]))
        cut = self.t_ns - HISTORY_NS
        if last_window_t1 is not None:
            self._history_cut = max(self._history_cut, last_window_t1)
        cut = max(cut, self._history_cut)
        while h and (not len(h[0][0]) or h[0][0][-1] <= cut):
            if len(h[0][0]):
                self._history_start = int(h[0][0][-1])
            h.pop(0)

    @property
    def history_cut_ns(self) -> int:
        """End (ns) of the last consumed window: no later window needs increments before it."""
        return self._history_cut

    def history(self) -> tuple[np.ndarray, np.ndarray]:
        """The integrated raw increments kept for late windows: start time then end times
        (int64 ns, n + 1) and rows (n, 6: dtheta rad, dv m/s), as a checkpoint saves them."""
        return self._history_arrays()

    def restore_history(self, hist_t, hist, cut_ns: int) -> None:
        """Put back what :meth:`history` and :attr:`history_cut_ns` returned (checkpoint restore)."""
        hist_t = np.asarray(hist_t, np.int64)
        hist = np.asarray(hist, float).reshape(-1, 6)
        if len(hist_t) != len(hist) + 1:
            raise ValueError(f"history: {len(hist_t)} times for {len(hist)} rows (expected one more)")
        self._history = [(hist_t[1:].copy(), hist.copy())] if len(hist) else []
        self._history_start = int(hist_t[0])
        self._history_cut = int(cut_ns)

    def state(self) -> dict:
        """Everything later solutions depend on, as arrays (a checkpoint's core part): the
        strapdown state ``nav`` (:mod:`hil.strapdown`), ``clock`` (int64 ns), ``cal`` (bias estimates
        rad/s, m/s^2, variances, counters), ``calp`` (the configuration's parameters, to check
        against), the queued inputs (IMU ns + rows, window rows, altimeter fixes ns, m) and the
        history of raw increments kept for late windows."""
        p = self._pending
        keys = sorted(p.windows)
        hist_t, hist = self.history()
        return {"nav": self.nav.copy(), "clock": self.clock.copy(), "cal": self.cal.copy(), "calp": self.calp.copy(),
                "imu_t": np.asarray(p.imu_t, np.int64), "imu": np.asarray(p.imu, float).reshape(-1, 6),
                "win_t": np.asarray(keys, np.int64).reshape(-1, 2),
                "win": np.array([p.windows[k] for k in keys], float).reshape(-1, kn.WIN_SIZE),
                "alt_t": np.asarray([a[0] for a in p.alt], np.int64), "alt_h": np.asarray([a[1] for a in p.alt], float),
                "hist_t": hist_t, "hist": hist, "history_cut_ns": np.int64(self._history_cut)}

    def restore(self, state: dict) -> None:
        """Put back what :meth:`state` returned.  Raises ValueError if it does not fit this navigator
        (another shape, or calibration parameters from another configuration)."""
        for name in ("nav", "clock", "cal"):
            a = getattr(self, name)
            if state[name].shape != a.shape:
                raise ValueError(f"{name} has shape {state[name].shape}, expected {a.shape}")
        if not np.array_equal(state["calp"], self.calp):
            raise ValueError("calibration parameters differ from this configuration")
        for name in ("nav", "clock", "cal"):
            getattr(self, name)[:] = state[name]
        p = self._pending
        p.imu_t = [int(t) for t in state["imu_t"]]
        p.imu = [row.copy() for row in np.asarray(state["imu"], float).reshape(-1, 6)]
        p.windows = {(int(t0), int(t1)): row.copy() for (t0, t1), row in zip(state["win_t"], state["win"])}
        p.alt = [(int(t), float(h)) for t, h in zip(state["alt_t"], state["alt_h"])]
        self.restore_history(state["hist_t"], state["hist"], int(state["history_cut_ns"]))

    @property
    def queued_imu(self) -> int:
        """IMU rows queued but not yet integrated."""
        return len(self._pending.imu_t)

    def _history_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(hist_t, hist) for :func:`hil.kernel.run_block`: start time then end times (ns), rows."""
        h = self._history
        if not h:
            return np.array([self.t_ns], np.int64), np.zeros((0, 6))
        return (np.concatenate([[self._history_start]] + [b[0] for b in h]).astype(np.int64),
                np.vstack([b[1] for b in h]))


def set_window_row(rows: dict, sensor: str, t0_ns: int, t1_ns: int, integral, sigma, valid: bool) -> None:
    """Put one cold-atom measurement into ``rows`` ((t0_ns, t1_ns) -> kernel window row, created on
    first use): ``sensor`` "gyro" (integral rad, sigma rad/s) or "accel" (integral m/s, sigma m/s^2);
    an invalid (null) measurement keeps its sigma and a zero integral, flagged not valid."""
    row = rows.setdefault((int(t0_ns), int(t1_ns)), np.zeros(kn.WIN_SIZE))
    s = 0 if sensor == "gyro" else 1
    row[kn.W_VALID_G + s] = 1.0 if valid else 0.0
    row[kn.W_GYRO + 3 * s:kn.W_GYRO + 3 * s + 3] = integral if valid else 0.0
    row[kn.W_SIG_G + 3 * s:kn.W_SIG_G + 3 * s + 3] = sigma


def windows_from_rows(rows: dict):
    """Kernel arrays (t0 int64, t1 int64, rows (m, WIN_SIZE)) from rows keyed (t0, t1), in time order."""
    keys = sorted(rows)
    return (np.array([k[0] for k in keys], np.int64), np.array([k[1] for k in keys], np.int64),
            np.array([rows[k] for k in keys], float).reshape(-1, kn.WIN_SIZE))


def windows_array(cold_atom):
    """Kernel arrays (t0 int64, t1 int64, rows (m, WIN_SIZE)) from ColdAtomMeasurements or None."""
    if cold_atom is None:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, kn.WIN_SIZE))
    m = len(cold_atom.t0)
    win = np.zeros((m, kn.WIN_SIZE))
    win[:, kn.W_VALID_G] = cold_atom.gyro_valid
    win[:, kn.W_VALID_A] = cold_atom.accel_valid
    win[:, kn.W_GYRO:kn.W_GYRO + 3] = cold_atom.gyro
    win[:, kn.W_ACCEL:kn.W_ACCEL + 3] = cold_atom.accel
    win[:, kn.W_SIG_G:kn.W_SIG_G + 3] = cold_atom.gyro_sigma
    win[:, kn.W_SIG_A:kn.W_SIG_A + 3] = cold_atom.accel_sigma
    return np.asarray(cold_atom.t0, np.int64), np.asarray(cold_atom.t1, np.int64), win
