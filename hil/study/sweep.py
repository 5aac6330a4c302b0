"""Sweep files: a study as data (``qhil sweep SWEEP.toml --out DIR``).

A sweep file names a base scenario, changes to it, the axes to sweep and the
number of realisations; every case it defines is a full scenario (route, IMU,
cold-atom sensor, altimeter, navigator), and each realisation's result is a pure
function of (case, seed) (:func:`hil.study.montecarlo.realisation`).  Format::

    [sweep]
    name = "duty-and-frequency"        # default: the file's stem
    scenario = "brighton-edinburgh"    # base scenario: a shipped name or a file (relative to this one)
    realisations = 50                  # per case (>= 1)
    seed = 1
    description = "..."                # optional, copied to summary.md

    [base]                             # changes to the base scenario, for every case
    navigator.mechanisation = "euler"
    duration_s = 1200.0

    [grid]                             # axes: every combination is a case
    cold_atom.duty_cycle = [0.3, 0.4, 0.5]
    cold_atom.frequency_hz = [0.5, 1.0, 2.0]

    [[cases]]                          # and/or an explicit list of cases
    name = "uncalibrated"
    label = "uncalibrated"             # optional, for figures
    navigator.calibration = "none"

With both ``[[cases]]`` and ``[grid]``, every case is crossed with every grid
point.  A key is ``SECTION.FIELD`` of a scenario file (:mod:`hil.scenario`):
``route.*`` (not manoeuvres: give them in a scenario file and sweep
``scenario``), ``imu.*`` (grade, rate_hz, noise_convention: the navigator is
told the IMU's datasheet), ``cold_atom.*``, ``altimeter.*``, ``navigator.*``
(mechanisation, calibration: "none" is the uncalibrated case, "ekf" the Kalman filter of
:mod:`hil.estimator` and "bound" that filter told each realisation's true errors, calibrate,
gyro_bias_walk, accel_bias_walk, output_rate_hz, misalignment_sigma_deg); plus ``scenario`` (the base
scenario, e.g. to sweep the route) and ``duration_s`` (s; 0 = to the
destination).  Keys may be written as TOML dotted keys or quoted.

An unknown section or key, a value of the wrong type, an empty axis or a value
the scenario refuses is a :class:`SweepError` whose one line names the file, the
place and the key.  Shipped sweeps live in ``hil/scenarios/NAME.sweep.toml``
(``paper-study``: Wright et al. 2022, Sections 5.1-5.4 and the convention matrix;
``estimator-study``: issue 12's misalignment study, with every case's ratio to its bound).
"""
from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from hil import scenario as scn_mod
from hil.cold_atom import ColdAtomConfig
from hil.study.montecarlo import Case
from hil.navigator import NavigatorConfig
from hil.scenario import AltimeterConfig, ImuConfig, Scenario, ScenarioError
from hil.trajectory import Route
from hil.validation import read_toml

SUFFIX = ".sweep.toml"
_TOP = {"sweep", "base", "grid", "cases"}
_HEAD = {"name": str, "scenario": str, "realisations": int, "seed": int, "description": str}
_SECTIONS = {"route": Route, "imu": ImuConfig, "cold_atom": ColdAtomConfig, "altimeter": AltimeterConfig,
             "navigator": NavigatorConfig}
_NOT_SWEPT = {"route.manoeuvres": "give manoeuvres in a scenario file and sweep `scenario`",
              "navigator.imu_grade": "set imu.grade", "navigator.noise_convention": "set imu.noise_convention",
              "navigator.imu_rate_hz": "set imu.rate_hz"}


class SweepError(ValueError):
    """A sweep file that cannot be used; the one-line message says where and what to fix."""


def _key_types() -> dict[str, type]:
    types = {"scenario": str, "duration_s": float}
    for sec, cls in _SECTIONS.items():
        for f in dataclasses.fields(cls):
            key = f"{sec}.{f.name}"
            if key not in _NOT_SWEPT:
                types[key] = type(f.default)
    return types


KEYS = _key_types()
"""Every key a sweep can set, with its value type."""


@dataclass
class SweepCase:
    """One case: its name and label, the keys it sets (base, case, grid merged), its full scenario
    and the :class:`hil.study.montecarlo.Case` that runs it."""
    name: str
    label: str
    params: dict
    scenario: Scenario
    case: Case
    scenario_name: str


@dataclass
class Sweep:
    """A parsed sweep file: cases in order, realisations, seed, the swept keys (table columns)."""
    name: str
    source: str
    description: str
    realisations: int
    seed: int
    cases: list[SweepCase]
    swept: list[str]
    axes: dict

    @property
    def digest(self) -> str:
        """Identity of the work (cases and seed, not the realisation count): results files carry it."""
        doc = {"seed": self.seed, "cases": [[c.name, c.scenario_name, scn_mod.dumps(c.scenario), repr(c.case)]
                                            for c in self.cases]}
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _flatten(table: dict, where: str, prefix: str = "") -> dict:
    out = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, where, key + "."))
        else:
            out[key] = v
    return out


def _check_value(key: str, value, where: str, source: str):
    """``value`` as the type of ``key``; SweepError naming the key otherwise."""
    if key in _NOT_SWEPT:
        raise SweepError(f"{source}: {where}: {key} cannot be swept: {_NOT_SWEPT[key]}")
    if key not in KEYS:
        near = sorted(k for k in KEYS if k.split(".")[-1] == key.split(".")[-1] or k.startswith(key.split(".")[0] + "."))
        raise SweepError(f"{source}: {where}: unknown key {key!r}; "
                         + (f"did you mean one of {', '.join(near[:8])}?" if near else
                            "keys are scenario, duration_s and SECTION.FIELD of route, imu, cold_atom, altimeter, navigator"))
    want = KEYS[key]
    if want is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SweepError(f"{source}: {where}: {key}: expected a number, got {value!r}")
        return float(value)
    if not isinstance(value, want) or isinstance(value, bool) != (want is bool):
        raise SweepError(f"{source}: {where}: {key}: expected {want.__name__}, got {value!r}")
    return value


def _settings(table: dict, where: str, source: str, reserved=()) -> dict:
    flat = _flatten({k: v for k, v in table.items() if k not in reserved}, where)
    return {k: _check_value(k, v, where, source) for k, v in flat.items()}


def _base_scenario(name: str, base_dir: Path | None, cache: dict) -> Scenario:
    if name not in cache:
        p = Path(name)
        if base_dir is not None and (p.suffix or "/" in name) and not p.is_absolute():
            p = base_dir / p
        try:
            cache[name] = scn_mod.load(p if (p.suffix or "/" in name) else name)
        except ScenarioError as exc:
            raise SweepError(f"scenario {name!r}: {exc}") from None
    return cache[name]


def resolve(base: Scenario, settings: dict, where: str, source: str) -> Scenario:
    """``base`` with ``settings`` (KEY -> value, ``scenario`` excluded) applied, checked by the scenario rules."""
    data = tomllib.loads(scn_mod.dumps(base))
    for key, value in settings.items():
        if key == "scenario":
            continue
        if key == "duration_s":
            data["scenario"]["duration_s"] = value
        else:
            sec, fld = key.split(".", 1)
            data.setdefault(sec, {})[fld] = value
    try:
        return scn_mod.parse(data, f"{source}: {where}")
    except ScenarioError as exc:
        raise SweepError(str(exc)) from None


def _value_text(v) -> str:
    return repr(v) if isinstance(v, float) else str(v)


def make_case(name: str, label: str, scn: Scenario) -> Case:
    """The :class:`hil.study.montecarlo.Case` of a resolved scenario: its navigator (told the IMU's datasheet),
    its cold-atom sensor (None when uncalibrated) and altimeter noise."""
    nav = scn.navigator_config()
    ca = scn.cold_atom if nav.calibration != "none" else None
    return Case(name, nav, ca, label, scn.altimeter.noise_m)


def value_of(sc: SweepCase, key: str):
    """The value of ``key`` in a case's resolved configuration (the table's parameter columns)."""
    if key == "scenario":
        return sc.scenario_name
    if key == "duration_s":
        return float(sc.scenario.duration_s)
    sec, fld = key.split(".", 1)
    if sec == "navigator":
        return getattr(sc.case.navigator if sc.case.navigator is not None else sc.scenario.navigator, fld)
    return getattr(getattr(sc.scenario, sec), fld)


def parse(data: dict, source: str = "<sweep>", base_dir: Path | None = None, changes: dict | None = None,
          realisations: int | None = None, seed: int | None = None, keep=None) -> Sweep:
    """A :class:`Sweep` from a parsed TOML table.

    ``changes`` (KEY -> value) are applied after the file's ``[base]``; ``realisations`` and ``seed``
    replace the file's; ``keep(name)`` selects cases (``qhil reproduce`` uses these three).
    """
    unknown = set(data) - _TOP
    if unknown:
        raise SweepError(f"{source}: unknown section(s) {', '.join(sorted(unknown))}; known: sweep, base, grid, cases")
    head = data.get("sweep", {})
    if not isinstance(head, dict):
        raise SweepError(f"{source}: sweep must be a table [sweep]")
    for k, v in head.items():
        if k not in _HEAD:
            raise SweepError(f"{source}: [sweep]: unknown key {k!r}; known: {', '.join(_HEAD)}")
        if not isinstance(v, _HEAD[k]) or isinstance(v, bool):
            raise SweepError(f"{source}: [sweep]: {k}: expected {_HEAD[k].__name__}, got {v!r}")
    name = head.get("name", Path(source).name.removesuffix(SUFFIX).removesuffix(".toml"))
    reals = head.get("realisations", 50) if realisations is None else realisations
    if reals < 1:
        raise SweepError(f"{source}: [sweep]: realisations: must be at least 1, got {reals}")
    seed = head.get("seed", 1) if seed is None else seed
    base_name = head.get("scenario", "brighton-edinburgh")
    if not isinstance(data.get("base", {}), dict):
        raise SweepError(f"{source}: base must be a table [base]")
    base = _settings(data.get("base", {}), "[base]", source)
    if changes:
        base.update({k: _check_value(k, v, "changes", source) for k, v in changes.items()})
    grid_t = data.get("grid", {})
    if not isinstance(grid_t, dict):
        raise SweepError(f"{source}: grid must be a table [grid] of KEY = [values]")
    axes = {}
    for key, values in _flatten(grid_t, "[grid]").items():
        if not isinstance(values, list):
            raise SweepError(f"{source}: [grid]: {key}: expected a list of values, got {values!r}")
        if not values:
            raise SweepError(f"{source}: [grid]: {key}: empty axis (give at least one value)")
        vals = [_check_value(key, v, "[grid]", source) for v in values]
        if len(set(vals)) != len(vals):
            raise SweepError(f"{source}: [grid]: {key}: repeated value in {values!r}")
        axes[key] = vals
    listed = data.get("cases", [])
    if not isinstance(listed, list) or not all(isinstance(c, dict) for c in listed):
        raise SweepError(f"{source}: cases must be an array of tables [[cases]]")
    if "cases" in data and not listed:
        raise SweepError(f"{source}: cases: empty list of cases")
    explicit = []
    for i, c in enumerate(listed):
        where = f"[[cases]] #{i + 1}"
        for k in ("name", "label"):
            if k in c and not isinstance(c[k], str):
                raise SweepError(f"{source}: {where}: {k}: expected str, got {c[k]!r}")
        cname = c.get("name", f"case{i + 1}")
        explicit.append((cname, c.get("label", ""), _settings(c, f"{where} ({cname})", source, ("name", "label"))))
    if not explicit:
        explicit = [("", "", {})]
    grid = [dict(zip(axes, combo)) for combo in itertools.product(*axes.values())] if axes else [{}]
    cache: dict = {}
    cases, names = [], set()
    swept: list[str] = []
    for cname, label, settings in explicit:
        for point in grid:
            gname = ",".join(f"{k}={_value_text(v)}" for k, v in point.items())
            full = cname + ("/" if cname and gname else "") + gname or name
            if keep is not None and not keep(full):
                continue
            if full in names:
                raise SweepError(f"{source}: case name {full!r} used twice; names must be unique")
            names.add(full)
            own = {**settings, **point}
            for k in own:
                if k not in swept:
                    swept.append(k)
            merged = {**base, **own}
            sname = merged.get("scenario", base_name)
            where = f"case {full!r}"
            try:
                scn = resolve(_base_scenario(sname, base_dir, cache), merged, where, source)
            except SweepError as exc:
                msg = str(exc)
                raise SweepError(msg if msg.startswith(source) else f"{source}: {where}: {msg}") from None
            lab = label or full
            if label and gname:
                lab = f"{label}, {gname}"
            cases.append(SweepCase(full, lab, own, scn, make_case(full, lab, scn), sname))
    if not cases:
        raise SweepError(f"{source}: no cases to run")
    return Sweep(name, source, head.get("description", ""), reals, seed, cases, swept, axes)


def path_of(name_or_path: str | Path) -> Path | None:
    """The file of a sweep: a path, or the shipped ``hil/scenarios/NAME.sweep.toml``; None if neither."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    shipped = resources.files("hil") / "scenarios" / f"{name_or_path}{SUFFIX}"
    if not p.suffix and shipped.is_file():
        return Path(str(shipped))
    return None


def load(name_or_path: str | Path, **kwargs) -> Sweep:
    """Load a sweep file (a path or a shipped name); keyword arguments as for :func:`parse`."""
    p = path_of(name_or_path)
    if p is None:
        raise SweepError(f"no sweep file {str(name_or_path)!r} (and no shipped sweep of that name)")
    data, _ = read_toml(p, SweepError, "sweep file")
    return parse(data, str(p) if p.parent != Path(str(resources.files('hil') / 'scenarios')) else p.name,
                 p.parent, **kwargs)
