"""Scenario files: one TOML file per experiment, read with ``tomllib``.

Sections and keys (SI units throughout, names as in the dataclasses they fill):

    [scenario]   name, seed (int), duration_s (0 or absent = fly to the destination)
    [route]      start_lat_deg, start_lon_deg, end_lat_deg, end_lon_deg, altitude_m,
                 speed_mps, path ("geodesic" | "rhumb")
    [[route.manoeuvres]]  kind ("turn" | "climb"), start_s, duration_s, change (deg | m)
    [imu]        grade ("aviation" | "marine" | "tactical"), rate_hz, noise_convention
    [cold_atom]  frequency_hz, duty_cycle, gyro_noise (rad/s), accel_noise (m/s^2),
                 misalignment_deg, gyro_range (rad/s), accel_range (m/s^2), offset_s
    [altimeter]  rate_hz, noise_m (white noise, m), accuracy_m (the 1-sigma it states with each fix, m;
                 >= noise_m: a barometric altimeter's error is mostly not white)
    [navigator]  mechanisation, calibration ("none" | "running" | "window" | "both" | "ekf" |
                 "bound"), calibrate, gyro_bias_walk, accel_bias_walk,
                 output_rate_hz (the batch navigator's solution rows per second: qhil reproduce,
                 qhil sweep; the navigator service publishes at its --rate instead),
                 misalignment_sigma_deg (the ekf filter's prior, deg; unset: cold_atom.misalignment_deg),
                 initial_position_sigma_m, initial_velocity_sigma_mps, initial_tilt_sigma_rad (the
                 initial state's 1-sigma per axis, where the reported covariance starts)

Any unknown section or key, a value of the wrong type, or one outside its physical
range (:func:`hil.validation.check_scenario`), fails with one line naming the file,
the key and what is allowed.  A file must give the route's start and end.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from hil import validation
from hil.cold_atom import ColdAtomConfig
from hil.imu_model import NOISE_CONVENTIONS, grade
from hil.navigator import NavigatorConfig
from hil.trajectory import Manoeuvre, Route


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message says what to fix."""


@dataclass(frozen=True)
class ImuConfig:
    """Classical IMU: grade name, increment rate (Hz), noise convention ("density" | "per-sample")."""
    grade: str = "aviation"
    rate_hz: float = 200.0
    noise_convention: str = "density"

    def __post_init__(self):
        grade(self.grade)
        if self.noise_convention not in NOISE_CONVENTIONS:
            raise ValueError(f"imu.noise_convention must be one of {', '.join(NOISE_CONVENTIONS)}")
        if not self.rate_hz > 0:
            raise ValueError("imu.rate_hz must be > 0")


@dataclass(frozen=True)
class AltimeterConfig:
    """Altimeter: fixes per second (Hz), 1-sigma white noise (m) and the 1-sigma accuracy it states with each
    fix (m, ``sigma_m`` on the bus: at least its noise; the floor of the navigator's vertical accuracy)."""
    rate_hz: float = 10.0
    noise_m: float = 0.0
    accuracy_m: float = 1.0

    def __post_init__(self):
        if not self.rate_hz > 0 or self.noise_m < 0:
            raise ValueError("altimeter.rate_hz must be > 0 and altimeter.noise_m >= 0")
        if not self.noise_m <= self.accuracy_m < float("inf"):
            raise ValueError(f"altimeter.accuracy_m must be finite and >= altimeter.noise_m ({self.noise_m:g}): "
                             f"an altimeter states at least its own noise; got {self.accuracy_m!r}")


@dataclass(frozen=True)
class Scenario:
    """One experiment: the flight, the sensors and the navigator."""
    name: str = "brighton-edinburgh"
    seed: int = 1
    duration_s: float = 0.0
    route: Route = field(default_factory=Route)
    imu: ImuConfig = field(default_factory=ImuConfig)
    cold_atom: ColdAtomConfig = field(default_factory=ColdAtomConfig)
    altimeter: AltimeterConfig = field(default_factory=AltimeterConfig)
    navigator: NavigatorConfig = field(default_factory=NavigatorConfig)

    def navigator_config(self, **changes) -> NavigatorConfig:
        """The navigator configuration with the IMU's datasheet filled in, plus ``changes``."""
        fill = {"imu_grade": self.imu.grade, "noise_convention": self.imu.noise_convention,
                "imu_rate_hz": self.imu.rate_hz}
        if self.navigator.misalignment_sigma_deg is None:
            fill["misalignment_sigma_deg"] = self.cold_atom.misalignment_deg
        return dataclasses.replace(self.navigator, **{**fill, **changes})


_SECTIONS = {"route": Route, "imu": ImuConfig, "cold_atom": ColdAtomConfig,
             "altimeter": AltimeterConfig, "navigator": NavigatorConfig}


def _build(cls, table: dict, where: str, skip=()):
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in skip}
    validation.reject_unknown(table, list(fields), where, "key(s)", ScenarioError)
    kwargs = {}
    for key, value in table.items():
        default = fields[key].default
        if isinstance(default, bool) or isinstance(default, str):
            ok = isinstance(value, type(default))
        elif isinstance(default, int):  # an integer key (seed) takes no fraction: 1.5 is not silently 1
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(default, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            value = float(value) if ok else value
        else:
            ok = True
        if not ok:
            raise ScenarioError(f"{where}.{key}: expected {type(default).__name__}, got {value!r}")
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        raise ScenarioError(f"{where}: {exc}") from None


def parse(data: dict, source: str = "<scenario>") -> Scenario:
    """A :class:`Scenario` from a parsed TOML table."""
    data = dict(data)
    top = data.pop("scenario", {})
    validation.reject_unknown(data, ["scenario", *_SECTIONS], source, "section(s)", ScenarioError)
    parts = {}
    for name, cls in _SECTIONS.items():
        table = dict(data.get(name, {}))
        if name == "route":
            mans = table.pop("manoeuvres", [])
            route = _build(cls, table, f"{source} [route]", skip=("manoeuvres",))
            parts[name] = dataclasses.replace(route, manoeuvres=tuple(
                _build(Manoeuvre, m, f"{source} [[route.manoeuvres]] #{i + 1}") for i, m in enumerate(mans)))
        else:
            parts[name] = _build(cls, table, f"{source} [{name}]")
    head = _build(Scenario, top, f"{source} [scenario]", skip=tuple(_SECTIONS))
    scn = dataclasses.replace(head, **parts)
    try:
        validation.check_scenario(scn)
    except ValueError as exc:
        raise ScenarioError(f"{source}: {exc}") from None
    return scn


ROUTE_REQUIRED = ("start_lat_deg", "start_lon_deg", "end_lat_deg", "end_lon_deg")
"""Keys a scenario file must give: a flight has no default start or destination."""


def load(path: str | Path | None = None) -> Scenario:
    """Load a scenario file; None or a bare name loads one shipped in ``hil/scenarios``."""
    if path is None:
        path = "brighton-edinburgh"
    p = Path(path)
    if not p.suffix and not p.exists():
        shipped = resources.files("hil") / "scenarios" / f"{path}.toml"
        if not shipped.is_file():
            raise ScenarioError(f"no scenario file {path!r} and no shipped scenario of that name; shipped: "
                                + ", ".join(sorted(f.name[:-5] for f in (resources.files('hil') / 'scenarios').iterdir()
                                                   if f.name.endswith('.toml'))))
        p, source = shipped, f"{path}.toml"
    else:
        source = str(p)
    data, _ = validation.read_toml(p, ScenarioError, "scenario file")
    scn = parse(data, source)
    missing = [k for k in ROUTE_REQUIRED if k not in data.get("route", {})]
    if missing:
        raise ScenarioError(f"{source}: [route] must give {', '.join(missing)} (a flight has no default start or "
                            "destination)" + ("; the file is empty" if not data else ""))
    return scn


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise TypeError(f"cannot write {v!r} to TOML")


def dumps(s: Scenario) -> str:
    """TOML text of a scenario, every field written (but those left unset, None, which TOML cannot
    hold and the parser takes as unset), such that ``parse(tomllib.loads(dumps(s))) == s``.

    Floats are written with ``repr`` (shortest round-trip form), so no value
    changes on the way.  Recordings store this text in their metadata.
    """
    lines = ["[scenario]"]
    lines += [f"{f.name} = {_toml_value(getattr(s, f.name))}" for f in dataclasses.fields(Scenario)
              if f.name not in _SECTIONS]
    for name in _SECTIONS:
        part = getattr(s, name)
        lines += ["", f"[{name}]"]
        lines += [f"{f.name} = {_toml_value(getattr(part, f.name))}" for f in dataclasses.fields(part)
                  if f.name != "manoeuvres" and getattr(part, f.name) is not None]
        for m in getattr(part, "manoeuvres", ()):
            lines += ["", "[[route.manoeuvres]]"]
            lines += [f"{f.name} = {_toml_value(getattr(m, f.name))}" for f in dataclasses.fields(m)]
    return "\n".join(lines) + "\n"
