"""One validation layer for qhil's inputs: small bound-checking helpers and the physical bounds they use.

Every check raises :class:`BoundsError` (a ``ValueError``) whose message names the
key, the value given and the accepted range, e.g.
``imu.rate_hz = 1e+09: must be in [2.452, 5896] Hz (the CAN FD bus at 5 Mbit/s carries no more)``.
The scenario loader (:mod:`hil.scenario`), the fault configuration
(:mod:`services.emulators.faults`) and the command line (:mod:`services.cli.commands`,
:mod:`services.cli.app`) call these; nothing here imports numpy, so the command
line can check its options before anything heavy is imported.

Where a bound comes from physics or a wire format it is derived below, not typed in.
"""
from __future__ import annotations

import math

# -- bounds from the wire formats (protocols/IMU_CAN_ICD.md), written out to keep this import-light -------------
TIME_TAG_MAX_S = ((1 << 48) - 1) * 1e-9
"""The IMU frame's time tag is uint48 ns of scenario time: no run can be longer (78.19 h)."""
DV_FIELD_MAX_MPS = (2 ** 31 - 1) * 2.0 ** -29
"""Largest velocity increment one int32 Δv field carries (LSB 2^-29 m/s): about 4 m/s."""
STANDARD_GRAVITY = 9.80665
IMU_RATE_MIN_HZ = STANDARD_GRAVITY / DV_FIELD_MAX_MPS
"""Below this rate even a sensor at rest (1 g of specific force) overflows the Δv field in one sample (2.45 Hz)."""
_FD_BITS_NOMINAL, _FD_BITS_DATA = 34, 678
"""Bits of one 64-byte CAN FD IMU frame, worst-case stuffing, at the nominal / data bit rate (ICD section 5)."""
IMU_RATE_MAX_HZ = 1.0 / (_FD_BITS_NOMINAL / 1e6 + _FD_BITS_DATA / 5e6)
"""The most samples a second the fastest framing carries: CAN FD, 1 Mbit/s arbitration, 5 Mbit/s data (5896 Hz)."""
GYRO_RANGE_DEG_S = 500.0
"""The sensor's declared rate range (ICD): a turn faster than this cannot be measured."""

# -- bounds from the Earth and from flight --------------------------------------------------------------------
ALTITUDE_MIN_M, ALTITUDE_MAX_M = -500.0, 50_000.0
"""Heights above the WGS-84 ellipsoid a flight may have: the lowest dry land (Dead Sea shore, -430 m, geoid
included) to the stratopause (no aircraft flies higher)."""
SPEED_MAX_MPS = 3_000.0
"""Airspeed: about Mach 9 at sea level, beyond any aircraft."""
TURN_MAX_DEG = 3600.0
"""A manoeuvre turns at most ten full circles (a holding pattern), so its geometry stays bounded."""
ROUTE_MIN_M = 1.0
"""Start and destination must differ (a zero-length route has no heading: the route solve is singular)."""
EARTH_MEAN_RADIUS_M = 6_371_008.8


def read_toml(path, error, what: str) -> tuple[dict, str]:
    """The parsed TOML of file ``path`` and its text; ``error`` (an exception class) with one line
    naming ``what`` and the file when it cannot be read or is not TOML."""
    import tomllib
    from pathlib import Path
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise error(f"cannot read {what} {path}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise error(f"{path}: not a text file (a {what} is TOML)") from None
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML: {exc}") from None


def reject_unknown(given, known, where: str, what: str, error) -> None:
    """``error`` naming the unknown ``what`` (keys, sections) of ``given`` and the ``known`` ones."""
    unknown = set(given) - set(known)
    if unknown:
        raise error(f"{where}: unknown {what} {', '.join(sorted(unknown))}; known: {', '.join(known)}")


class BoundsError(ValueError):
    """A value outside what qhil accepts; the message names the key and the accepted range."""


def _fmt(x: float) -> str:
    return f"{x:.4g}" if isinstance(x, float) else str(x)


def number(key: str, value, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
           hi_open: bool = False, unit: str = "", why: str = "", allow_inf: bool = False) -> float:
    """``value`` as a float, finite (unless ``allow_inf``) and within [lo, hi] (or open ends); else BoundsError."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise BoundsError(f"{key} = {value!r}: expected a number") from None
    v = float(value)
    left = "(" if lo_open or lo is None else "["
    right = ")" if hi_open or hi is None else "]"
    rng = f"{left}{_fmt(lo) if lo is not None else '-inf'}, {_fmt(hi) if hi is not None else 'inf'}{right}"
    tail = (f" {unit}" if unit else "") + (f" ({why})" if why else "")
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise BoundsError(f"{key} = {value!r}: must be a finite number in {rng}{tail}")
    bad = (lo is not None and (v < lo or (lo_open and v == lo))) or \
          (hi is not None and (v > hi or (hi_open and v == hi)))
    if bad:
        raise BoundsError(f"{key} = {value!r}: must be in {rng}{tail}")
    return v


def positive(key: str, value, unit: str = "", why: str = "", hi: float | None = None) -> float:
    """A finite number > 0 (and <= hi)."""
    return number(key, value, 0.0, hi, lo_open=True, unit=unit, why=why)


def non_negative(key: str, value, unit: str = "", why: str = "", hi: float | None = None) -> float:
    """A finite number >= 0 (and <= hi)."""
    return number(key, value, 0.0, hi, unit=unit, why=why)


def integer(key: str, value, lo: int | None = None, hi: int | None = None, why: str = "") -> int:
    """An integer (not a float with a fraction, not a bool) within [lo, hi]."""
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise BoundsError(f"{key} = {value!r}: expected an integer"
                              + (f" in [{lo}, {hi if hi is not None else 'inf'}]" if lo is not None else ""))
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise BoundsError(f"{key} = {value!r}: must be an integer in [{lo if lo is not None else '-inf'}, "
                          f"{hi if hi is not None else 'inf'}]" + (f" ({why})" if why else ""))
    return value


def duration(key: str, value, imu_rate_hz: float | None = None) -> float:
    """A run's duration in s: > 0, at least one IMU sample, at most the 48-bit time tag's 78.19 h."""
    lo = 1.0 / imu_rate_hz if imu_rate_hz else 0.0
    return number(key, value, lo, TIME_TAG_MAX_S, lo_open=not imu_rate_hz, unit="s",
                  why=f"at least one IMU sample; at most {TIME_TAG_MAX_S / 3600:.2f} h, what the IMU frame's "
                      "48-bit ns time tag holds")


def imu_rate(key: str, value) -> float:
    return number(key, value, IMU_RATE_MIN_HZ, IMU_RATE_MAX_HZ, unit="Hz",
                  why="1 g must fit one sample's int32 delta-v field; CAN FD at 5 Mbit/s carries no more samples")


def route_length_m(lat1_deg: float, lon1_deg: float, lat2_deg: float, lon2_deg: float) -> float:
    """Great-circle distance on the mean sphere (m): enough to tell a zero-length route."""
    p1, p2 = math.radians(lat1_deg), math.radians(lat2_deg)
    dl = math.radians(lon2_deg - lon1_deg)
    h = math.sin((p2 - p1) / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * EARTH_MEAN_RADIUS_M * math.asin(min(1.0, math.sqrt(h)))


# -- the scenario ------------------------------------------------------------------------------------------------
def check_scenario(s) -> None:
    """Every physical bound of a :class:`hil.scenario.Scenario`; BoundsError naming the first key outside."""
    integer("scenario.seed", s.seed, 0, 2 ** 63 - 1, why="numpy seeds are non-negative")
    if s.duration_s != 0:
        duration("scenario.duration_s (0 = fly to the destination)", s.duration_s, s.imu.rate_hz)
    r = s.route
    for k in ("start_lat_deg", "end_lat_deg"):
        number(f"route.{k}", getattr(r, k), -90.0, 90.0, unit="deg")
    for k in ("start_lon_deg", "end_lon_deg"):
        number(f"route.{k}", getattr(r, k), -180.0, 180.0, unit="deg")
    number("route.altitude_m", r.altitude_m, ALTITUDE_MIN_M, ALTITUDE_MAX_M, unit="m",
           why="lowest dry land to the stratopause")
    positive("route.speed_mps", r.speed_mps, "m/s", hi=SPEED_MAX_MPS)
    if route_length_m(r.start_lat_deg, r.start_lon_deg, r.end_lat_deg, r.end_lon_deg) < ROUTE_MIN_M:
        raise BoundsError("route: start and end are the same point; a route needs a destination at least "
                          f"{ROUTE_MIN_M:g} m from its start")
    height = r.altitude_m
    for i, m in enumerate(r.manoeuvres):
        where = f"route.manoeuvres[{i + 1}]"
        number(f"{where}.start_s", m.start_s, 0.0, TIME_TAG_MAX_S, unit="s", why="scenario time starts at 0")
        positive(f"{where}.duration_s", m.duration_s, "s", hi=TIME_TAG_MAX_S)
        if m.kind == "turn":
            number(f"{where}.change", m.change, -TURN_MAX_DEG, TURN_MAX_DEG, unit="deg",
                   why="at most ten full circles")
            number(f"{where}.change / duration_s", abs(m.change) / m.duration_s, 0.0, GYRO_RANGE_DEG_S,
                   unit="deg/s", why="the IMU's declared rate range")
        else:
            height += number(f"{where}.change", m.change, ALTITUDE_MIN_M - ALTITUDE_MAX_M,
                             ALTITUDE_MAX_M - ALTITUDE_MIN_M, unit="m")
            number(f"{where}: route.altitude_m + climbs so far", height, ALTITUDE_MIN_M, ALTITUDE_MAX_M, unit="m",
                   why="lowest dry land to the stratopause")
    imu_rate("imu.rate_hz", s.imu.rate_hz)
    ca = s.cold_atom
    positive("cold_atom.frequency_hz", ca.frequency_hz, "Hz", hi=s.imu.rate_hz,
             why="a window spans at least one IMU sample")
    number("cold_atom.duty_cycle", ca.duty_cycle, 0.0, 1.0, lo_open=True)
    for k, unit in (("gyro_noise", "rad/s"), ("accel_noise", "m/s^2")):
        non_negative(f"cold_atom.{k}", getattr(ca, k), unit)
    number("cold_atom.misalignment_deg", ca.misalignment_deg, 0.0, 90.0, unit="deg")
    positive("cold_atom.gyro_range", ca.gyro_range, "rad/s", why="a sensor with no range measures nothing")
    positive("cold_atom.accel_range", ca.accel_range, "m/s^2", why="a sensor with no range measures nothing")
    non_negative("cold_atom.offset_s", ca.offset_s, "s", hi=TIME_TAG_MAX_S)
    positive("altimeter.rate_hz", s.altimeter.rate_hz, "Hz", hi=s.imu.rate_hz,
             why="at most one fix per IMU sample")
    non_negative("altimeter.noise_m", s.altimeter.noise_m, "m", hi=ALTITUDE_MAX_M - ALTITUDE_MIN_M)
    check_navigator(s.navigator, s.imu.rate_hz)


def check_navigator(n, imu_rate_hz: float | None = None, prefix: str = "navigator.") -> None:
    """The navigator configuration's numbers: bias walks finite >= 0, output rate in (0, IMU rate]."""
    non_negative(f"{prefix}gyro_bias_walk", n.gyro_bias_walk, "rad/s/sqrt(s)")
    non_negative(f"{prefix}accel_bias_walk", n.accel_bias_walk, "m/s^2/sqrt(s)")
    positive(f"{prefix}output_rate_hz", n.output_rate_hz, "Hz", hi=imu_rate_hz or n.imu_rate_hz,
             why="at most one solution per IMU sample")
