"""Flight trajectories and the true IMU output along them.

The truth is one smooth function of time, built so that it satisfies the same
NED navigation equations the navigator integrates (Groves 2013, eqs. 5.44-5.56;
Wright et al. 2022, eqs. 5-11):

- Horizontal path: a geodesic of the surface at constant height h above the
  WGS-84 ellipsoid (Clairaut: (R_E + h) cos(lat) sin(psi) is constant), or a
  rhumb line (constant heading), plus commanded turns.  The ODE
      dlat/dt = V_h cos(psi) / (R_N + h),
      dlon/dt = V_h sin(psi) / ((R_E + h) cos(lat)),
      dpsi/dt = [V_h sin(psi) tan(lat) / (R_E + h)]  (geodesic only)  + r_cmd(t)
  is solved once to 1e-12 relative tolerance with a dense (7th-order) output,
  piecewise: every manoeuvre's start and end is a breakpoint (the solver starts
  a new piece there), and inside a manoeuvre the step is at most an eighth of
  the shortest manoeuvre flying then.  An adaptive solver left to itself can
  step over a whole turn whose profile is zero at every stage it happens to
  evaluate (seen: one step from 30 s to 295 s over a 60 s turn); the pieces
  make that impossible, and :meth:`Trajectory._check_turns` verifies at
  construction that every turn changed the heading as commanded.
- Height h(t) and commanded turn rate r_cmd(t) are analytic, C2-smooth
  ("smootherstep") manoeuvre profiles; airspeed V is constant, V_h = sqrt(V^2 - h'^2).
- Attitude: heading psi, pitch = flight-path angle asin(h'/V), roll = the
  coordinated-turn bank atan(V_h r_cmd / g0).
- True body rates w_ib^b = w_nb^b (from the analytic Euler rates) + C_n^b (w_ie^n + w_en^n);
  true specific force f^b = C_n^b [dv^n/dt + (2 w_ie^n + w_en^n) x v^n - g^n].
- The IMU increments are the integrals of w_ib^b and f^b over each interval
  (composite 3-point Gauss-Legendre quadrature), as a real IMU reports them,
  not samples at the interval's end.

Units: rad, m, s, m/s, rad/s, m/s^2; NED and body (x fwd, y right, z down) axes.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import solve_ivp

from hil import earth
from hil.rotation import euler_to_dcm_v

G0 = 9.80665
"""Standard gravity, m/s^2, used only to size the coordinated-turn bank angle."""

TURN_CHECK_RAD = 1e-7
"""How far (rad) a flown turn's heading change may differ from the commanded change plus the geodesic
drift over it before the truth is refused: 1e5 times the solver's tolerance, and 1e-6 of the smallest
turn anyone commands."""

_STEPS_PER_MANOEUVRE = 8
"""Inside a manoeuvre the ODE's step is at most its duration over this."""

_GL_NODES = np.array([-np.sqrt(0.6), 0.0, np.sqrt(0.6)])
_GL_WEIGHTS = np.array([5.0, 8.0, 5.0]) / 9.0


@dataclass(frozen=True)
class Manoeuvre:
    """A smooth turn or climb.

    kind: "turn" (``change`` = heading change, deg, positive to the right) or
    "climb" (``change`` = height change, m, positive up); ``start_s`` and
    ``duration_s`` in s of scenario time.
    """
    kind: str
    start_s: float
    duration_s: float
    change: float

    def __post_init__(self):
        if self.kind not in ("turn", "climb"):
            raise ValueError(f"manoeuvre kind must be 'turn' or 'climb', not {self.kind!r}")
        if not self.duration_s > 0:
            raise ValueError(f"manoeuvre duration_s must be > 0, got {self.duration_s}")


@dataclass(frozen=True)
class Route:
    """A flight: start and destination (deg), height (m), airspeed (m/s), path kind and manoeuvres."""
    start_lat_deg: float = 50.8374669
    start_lon_deg: float = -0.1412091
    end_lat_deg: float = 55.9412846
    end_lon_deg: float = -3.2753782
    altitude_m: float = 3000.0
    speed_mps: float = 100.0
    path: str = "geodesic"
    manoeuvres: tuple[Manoeuvre, ...] = field(default_factory=tuple)

    def __post_init__(self):
        if self.path not in ("geodesic", "rhumb"):
            raise ValueError(f"route path must be 'geodesic' or 'rhumb', not {self.path!r}")
        if not self.speed_mps > 0:
            raise ValueError(f"route speed_mps must be > 0, got {self.speed_mps}")


def _smootherstep(tau):
    """s, s', s'' of the C2 step 6t^5 - 15t^4 + 10t^3 on [0, 1] (0 before, 1 after)."""
    t = np.clip(tau, 0.0, 1.0)
    inside = (tau > 0.0) & (tau < 1.0)
    s = t ** 3 * (10.0 + t * (-15.0 + 6.0 * t))
    ds = np.where(inside, 30.0 * t ** 2 * (1.0 - t) ** 2, 0.0)
    dds = np.where(inside, 60.0 * t * (1.0 - t) * (1.0 - 2.0 * t), 0.0)
    return s, ds, dds


class PiecewiseSolution:
    """Dense output of the route ODE solved piece by piece between breakpoints.

    ``edges`` (s) are the pieces' ends, increasing; ``pieces`` the scipy dense outputs (or None when
    only the end was asked for); ``y_end`` the state (lat rad, lon rad, psi rad) at the last edge.
    """

    def __init__(self, edges: np.ndarray, pieces: list, y_end: np.ndarray):
        self.edges = edges
        self.pieces = pieces
        self.y_end = y_end

    def __call__(self, t) -> np.ndarray:
        """(lat, lon, psi) at times ``t`` (s), shape (3, n); times outside [0, end] use the end pieces."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        which = np.clip(np.searchsorted(self.edges, t, side="right") - 1, 0, len(self.pieces) - 1)
        out = np.empty((3, t.size))
        for k in np.unique(which):
            sel = which == k
            out[:, sel] = self.pieces[k](t[sel])
        return out


class Trajectory:
    """The true motion along a :class:`Route`, at any time from 0 to ``duration_s``."""

    def __init__(self, route: Route, duration_s: float | None = None):
        self.route = route
        self.lat0 = np.radians(route.start_lat_deg)
        self.lon0 = np.radians(route.start_lon_deg)
        self._turns = [m for m in route.manoeuvres if m.kind == "turn"]
        self._climbs = [m for m in route.manoeuvres if m.kind == "climb"]
        self.heading0, self.time_to_destination_s = self._shoot()
        self.duration_s = float(duration_s if duration_s is not None else self.time_to_destination_s)
        self._sol = self._solve(self.heading0, self.duration_s, dense=True, turns=True)
        self._check_turns()

    # -- analytic profiles ------------------------------------------------
    def height(self, t):
        """Height h (m), dh/dt (m/s), d2h/dt2 (m/s^2) at times ``t`` (s)."""
        t = np.asarray(t, dtype=float)
        h = np.full(t.shape, self.route.altitude_m)
        hd = np.zeros(t.shape)
        hdd = np.zeros(t.shape)
        for m in self._climbs:
            s, ds, dds = _smootherstep((t - m.start_s) / m.duration_s)
            h = h + m.change * s
            hd = hd + m.change * ds / m.duration_s
            hdd = hdd + m.change * dds / m.duration_s ** 2
        return h, hd, hdd

    def turn_rate(self, t):
        """Commanded turn rate r (rad/s) and its rate dr/dt (rad/s^2) at times ``t`` (s)."""
        t = np.asarray(t, dtype=float)
        r = np.zeros(t.shape)
        rd = np.zeros(t.shape)
        for m in self._turns:
            _, ds, dds = _smootherstep((t - m.start_s) / m.duration_s)
            r = r + np.radians(m.change) * ds / m.duration_s
            rd = rd + np.radians(m.change) * dds / m.duration_s ** 2
        return r, rd

    # -- the horizontal ODE -----------------------------------------------
    def _rhs(self, t, y, turns):
        lat, psi = y[0], y[2]
        h, hd, _ = self.height(t)
        vh = np.sqrt(self.route.speed_mps ** 2 - hd ** 2)
        rn, re = earth.radii(lat)
        dpsi = vh * np.sin(psi) * np.tan(lat) / (re + h) if self.route.path == "geodesic" else 0.0 * lat
        if turns:
            dpsi = dpsi + self.turn_rate(t)[0]
        return np.array([vh * np.cos(psi) / (rn + h), vh * np.sin(psi) / ((re + h) * np.cos(lat)), dpsi])

    def _pieces(self, t_end):
        """Breakpoints (s) from 0 to ``t_end``: every manoeuvre's start and end inside, and each piece's step limit."""
        edges = {0.0, float(t_end)}
        for m in self.route.manoeuvres:
            for e in (m.start_s, m.start_s + m.duration_s):
                if 0.0 < e < t_end:
                    edges.add(float(e))
        edges = np.array(sorted(edges))
        limits = []
        for a, b in zip(edges[:-1], edges[1:]):
            flying = [m.duration_s for m in self.route.manoeuvres
                      if m.start_s < b and m.start_s + m.duration_s > a]
            limits.append(min(flying) / _STEPS_PER_MANOEUVRE if flying else np.inf)
        return edges, limits

    def _solve(self, heading, t_end, dense, turns) -> PiecewiseSolution:
        edges, limits = self._pieces(t_end)
        y = np.array([self.lat0, self.lon0, heading], dtype=float)
        pieces = []
        for a, b, max_step in zip(edges[:-1], edges[1:], limits):
            sol = solve_ivp(lambda t, yy: self._rhs(t, yy, turns), (a, b), y, method="DOP853",
                            rtol=1e-12, atol=1e-14, dense_output=dense, max_step=max_step)
            if sol.status != 0:
                raise RuntimeError(f"route ODE failed on [{a}, {b}] s: {sol.message}")
            y = sol.y[:, -1]
            pieces.append(sol.sol if dense else None)
        return PiecewiseSolution(edges, pieces, y)

    def turn_changes(self):
        """Each turn's flown heading change against what it should be, rad: list of (manoeuvre, flown, expected).

        Expected = the commanded turn rate integrated analytically over the turn's interval (every turn
        overlapping it included) + the geodesic heading drift dpsi_geo/dt = V_h sin(psi) tan(lat) / (R_E + h)
        integrated over the flown path by 64-panel Gauss-Legendre quadrature.  Turns beyond the duration are
        left out; a turn cut by the duration is compared over the part flown.
        """
        out = []
        for m in self._turns:
            t0, t1 = max(m.start_s, 0.0), min(m.start_s + m.duration_s, self.duration_s)
            if not t1 > t0:
                continue
            psi0 = self._sol([t0])[2, 0]
            psi1 = self._sol([t1])[2, 0]
            flown = (psi1 - psi0 + np.pi) % (2 * np.pi) - np.pi
            commanded = 0.0
            for k in self._turns:
                s0 = _smootherstep(np.array([(t0 - k.start_s) / k.duration_s]))[0][0]
                s1 = _smootherstep(np.array([(t1 - k.start_s) / k.duration_s]))[0][0]
                commanded += np.radians(k.change) * (s1 - s0)
            drift = 0.0
            if self.route.path == "geodesic":
                edges = np.linspace(t0, t1, 65)
                mid, half = 0.5 * (edges[:-1] + edges[1:]), 0.5 * np.diff(edges)
                nodes = (mid[:, None] + half[:, None] * _GL_NODES).reshape(-1)
                lat, _, psi = self._sol(nodes)
                h, hd, _ = self.height(nodes)
                vh = np.sqrt(self.route.speed_mps ** 2 - hd ** 2)
                _, re = earth.radii(lat)
                rate = vh * np.sin(psi) * np.tan(lat) / (re + h)
                drift = float(np.sum((half[:, None] * _GL_WEIGHTS).reshape(-1) * rate))
            # Wrap the expectation like the flown change (a turn of more than 180 deg is compared modulo 2 pi).
            expected = (commanded + drift + np.pi) % (2 * np.pi) - np.pi
            out.append((m, float(flown), float(expected)))
        return out

    def _check_turns(self):
        """Refuse a truth in which any turn was not flown as commanded (see :data:`TURN_CHECK_RAD`)."""
        for m, flown, expected in self.turn_changes():
            miss = (flown - expected + np.pi) % (2 * np.pi) - np.pi
            if abs(miss) > TURN_CHECK_RAD:
                raise RuntimeError(
                    f"truth integration failed: the turn at {m.start_s} s ({m.change} deg in {m.duration_s} s) "
                    f"changed the heading by {np.degrees(flown):.6f} deg where {np.degrees(expected):.6f} deg "
                    f"is commanded plus geodesic drift")

    def _shoot(self):
        """Initial heading (rad) and flight time (s) that reach the destination, without manoeuvres."""
        lat1, lon1 = np.radians(self.route.end_lat_deg), np.radians(self.route.end_lon_deg)
        d = earth.geodetic_to_ned(lat1, lon1, 0.0, self.lat0, self.lon0, 0.0)
        heading = np.arctan2(d[1], d[0])
        t_end = np.hypot(d[0], d[1]) / self.route.speed_mps
        for _ in range(12):
            def miss(hd, te):
                y = self._solve(hd, te, dense=False, turns=False).y_end
                return np.array([y[0] - lat1, (y[1] - lon1) * np.cos(lat1)])
            r = miss(heading, t_end)
            jac = np.column_stack([(miss(heading + 1e-7, t_end) - r) / 1e-7, (miss(heading, t_end + 1e-2) - r) / 1e-2])
            delta = np.linalg.solve(jac, -r)
            heading, t_end = heading + delta[0], t_end + delta[1]
            if np.max(np.abs(r)) < 1e-13:
                break
        return float(heading), float(t_end)

    # -- the truth at any time --------------------------------------------
    def state(self, t):
        """True state at times ``t`` (s): dict of lat, lon (rad), h (m), vel_ned (.., 3) m/s, euler (.., 3) rad."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        lat, lon, psi = self._sol(t)
        h, hd, _ = self.height(t)
        r, _ = self.turn_rate(t)
        vh = np.sqrt(self.route.speed_mps ** 2 - hd ** 2)
        vel = np.stack([vh * np.cos(psi), vh * np.sin(psi), -hd], axis=-1)
        euler = np.stack([np.arctan(vh * r / G0), np.arcsin(hd / self.route.speed_mps),
                          (psi + np.pi) % (2 * np.pi) - np.pi], axis=-1)
        return {"lat": lat, "lon": lon, "h": h, "vel_ned": vel, "euler": euler}

    def body_rates(self, t):
        """True angular rate w_ib^b (rad/s) and specific force f^b (m/s^2) at times ``t``, shape (.., 3)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        lat, _, psi = self._sol(t)
        h, hd, hdd = self.height(t)
        r, rd = self.turn_rate(t)
        v = self.route.speed_mps
        vh = np.sqrt(v ** 2 - hd ** 2)
        vhd = -hd * hdd / vh
        rn, re = earth.radii(lat)
        tl = np.tan(lat)
        # Heading, pitch and roll with their time derivatives.
        dpsi = r + (vh * np.sin(psi) * tl / (re + h) if self.route.path == "geodesic" else 0.0)
        pitch = np.arcsin(hd / v)
        dpitch = hdd / vh
        k = vh * r / G0
        roll = np.arctan(k)
        droll = (vhd * r + vh * rd) / G0 / (1.0 + k * k)
        # Body rate relative to NED from the Euler rates (inverse of paper eqs. 9-11).
        sr, cr = np.sin(roll), np.cos(roll)
        sp, cp = np.sin(pitch), np.cos(pitch)
        w_nb = np.stack([droll - dpsi * sp, dpitch * cr + dpsi * sr * cp, -dpitch * sr + dpsi * cr * cp], axis=-1)
        cbn = euler_to_dcm_v(roll, pitch, psi)
        vel = np.stack([vh * np.cos(psi), vh * np.sin(psi), -hd], axis=-1)
        w_ie = np.stack([earth.OMEGA_IE * np.cos(lat), np.zeros_like(lat), -earth.OMEGA_IE * np.sin(lat)], axis=-1)
        w_en = np.stack([vel[:, 1] / (re + h), -vel[:, 0] / (rn + h), -vel[:, 1] * tl / (re + h)], axis=-1)
        w_ib = w_nb + np.einsum("nji,nj->ni", cbn, w_ie + w_en)
        dvel = np.stack([vhd * np.cos(psi) - vh * dpsi * np.sin(psi),
                         vhd * np.sin(psi) + vh * dpsi * np.cos(psi), -hdd], axis=-1)
        g = np.stack([np.zeros_like(lat), np.zeros_like(lat), earth.gravity(lat, h)], axis=-1)
        f_n = dvel + np.cross(2.0 * w_ie + w_en, vel) - g
        f_b = np.einsum("nji,nj->ni", cbn, f_n)
        return w_ib, f_b

    def integrate(self, t_start, t_end, subintervals: int = 1):
        """Integrals of w_ib^b (rad) and f^b (m/s) over [t_start, t_end] (s), arrays, shape (n, 3) each."""
        t_start = np.atleast_1d(np.asarray(t_start, dtype=float))
        t_end = np.atleast_1d(np.asarray(t_end, dtype=float))
        edges = t_start[:, None] + (t_end - t_start)[:, None] * np.linspace(0.0, 1.0, subintervals + 1)[None, :]
        a, b = edges[:, :-1], edges[:, 1:]
        mid, half = 0.5 * (a + b), 0.5 * (b - a)
        nodes = (mid[..., None] + half[..., None] * _GL_NODES).reshape(-1)
        w, f = self.body_rates(nodes)
        weights = (half[..., None] * _GL_WEIGHTS).reshape(len(t_start), -1)
        w = w.reshape(len(t_start), -1, 3)
        f = f.reshape(len(t_start), -1, 3)
        return np.einsum("nk,nkj->nj", weights, w), np.einsum("nk,nkj->nj", weights, f)

    def imu_increments(self, rate_hz: float = 200.0, chunk: int = 100_000):
        """True IMU output over the whole flight: end times (int64 ns) and increments (n, 6).

        Row i holds (dtheta_x, dtheta_y, dtheta_z [rad], dv_x, dv_y, dv_z [m/s]) over
        ((i) / rate, (i + 1) / rate] s, body axes.
        """
        period_ns = int(round(1e9 / rate_hz))
        n = int(round(self.duration_s * 1e9)) // period_ns
        t_ns = (np.arange(1, n + 1, dtype=np.int64) * period_ns)
        out = np.empty((n, 6))
        for i in range(0, n, chunk):
            te = t_ns[i:i + chunk] * 1e-9
            dth, dv = self.integrate(te - period_ns * 1e-9, te)
            out[i:i + chunk, :3] = dth
            out[i:i + chunk, 3:] = dv
        return t_ns, out
