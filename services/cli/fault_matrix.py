"""``qhil faults``: every fault kind in turn through the embedded pipeline, and a table of how it went.

Each row is one short embedded run (virtual CAN, in-process Zenoh, recorded to MCAP)
with one :class:`services.emulators.faults.FaultConfig` from :data:`MATRIX`, the same seed as the
fault-free baseline.  Columns:

- injected: what the emulators' plans say they did (samples, frames or windows);
- detected: the navigator's own counters for that fault (a seq gap counts ``imu.lost``,
  a CRC failure ``imu.rejected.crc``, ...; for a dropout the solutions whose
  COLD_ATOM_OK flag was clear); "-" where the fault has no signature on the bus
  (a bias step is a good frame from a changed sensor);
- wrong: accepted IMU samples (:meth:`NavigatorService.received_imu`) that are not
  exactly a healthy sensor's sample at that time tag (``plan.reference``): corrupted,
  stuck, clipped, duplicated or out-of-order samples that got in (target 0);
- bridged: synthetic held increments the navigator put in the gaps;
- d_err: final horizontal error minus the baseline's (m);
- crash: runs that raised (target 0);
- rec_lost: messages sent on the buses (CAN frames, cold-atom and altimeter samples)
  missing from the MCAP recording (target 0).
"""
from __future__ import annotations

import tempfile
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocols import imu_can
from protocols.nav_flags import NavFlags
from services.emulators.faults import FaultConfig

MATRIX: dict[str, dict] = {
    "none": {},
    "imu-loss": {"imu_loss_rate": 0.01},
    "imu-burst": {"imu_burst_rate": 0.1, "imu_burst_len": 20},
    "imu-flip-1": {"imu_flip_rate": 0.01, "imu_flip_bits": 1},
    "imu-flip-3": {"imu_flip_rate": 0.01, "imu_flip_bits": 3},
    "imu-duplicate": {"imu_duplicate_rate": 0.01},
    "imu-reorder": {"imu_reorder_rate": 0.01},
    "imu-stuck": {"imu_stuck_at_s": 40.0, "imu_stuck_s": 2.0},
    "imu-bias-step": {"imu_bias_step_at_s": 30.0, "imu_bias_step_gyro": 5e-7, "imu_bias_step_accel": 5e-4},
    "imu-saturate": {"imu_saturate_at_s": 50.0, "imu_saturate_s": 2.0, "imu_saturate_accel": 9.0},
    "imu-bus-down": {"imu_bus_down_at_s": 60.0, "imu_bus_down_s": 0.5},
    "ca-late": {"ca_late_s": 2.0},
    "ca-stale": {"ca_stale_rate": 0.1},
    "ca-dropout": {"ca_dropout_at_s": 30.0, "ca_dropout_s": 60.0},
    "ca-sigma": {"ca_sigma_at_s": 20.0, "ca_sigma_gyro": 1e-7, "ca_sigma_accel": 1e-5},
}
"""Fault name -> ``[faults]`` table, sized for a 120 s flight."""
START_S = 5.0
"""Solutions before this scenario time are not counted as a cold-atom dropout: in a healthy run too,
COLD_ATOM_OK is clear until the first windows have been applied."""


@dataclass
class Row:
    name: str
    injected: int | str
    detected: int | str
    wrong: int | str
    bridged: int | str
    final_err_m: float
    crash: int
    rec_lost: int | str
    note: str = ""


def wrongly_accepted(t_acc: np.ndarray, rows: np.ndarray, t_ref: np.ndarray, reference: np.ndarray) -> int:
    """Accepted samples that are not exactly the healthy sample (counts ``reference`` (n, 6)) at their
    time tag: unknown time, repeated time, or any count different."""
    if not len(t_acc):
        return 0
    k = np.searchsorted(t_ref, t_acc)
    known = (k < len(t_ref)) & (t_ref[np.minimum(k, len(t_ref) - 1)] == t_acc)
    lsb = np.array(imu_can.LSB_AXES)
    counts = np.rint(rows / lsb).astype(np.int64)
    same = np.zeros(len(t_acc), bool)
    same[known] = (counts[known] == reference[k[known]]).all(axis=1)
    repeated = np.concatenate([[False], np.diff(t_acc) <= 0])
    return int((~same | repeated).sum())


def _detected(name: str, c: dict, flags: np.ndarray, t_sol: np.ndarray, cfg: FaultConfig) -> int | str:
    rej = lambda r: c.get(f"imu.rejected.{r}", 0)  # noqa: E731
    if name in ("imu-loss", "imu-burst", "imu-bus-down"):
        return c.get("imu.lost", 0)
    if name.startswith("imu-flip"):
        return rej("crc")
    if name == "imu-reorder":  # put back in time-tag order by the reorder buffer (services/navigator/input_gate.py)
        return c.get("imu.reordered", 0)
    table = {"imu-duplicate": "duplicate", "imu-stuck": "stuck", "imu-saturate": "saturated"}
    if name in table:
        return rej(table[name])
    if name == "ca-stale":
        return c.get("cold_atom_gyro.rejected.stale", 0) + c.get("cold_atom_accel.rejected.stale", 0)
    if name == "ca-sigma":
        return c.get("cold_atom_gyro.rejected.sigma", 0) + c.get("cold_atom_accel.rejected.sigma", 0)
    if name == "ca-dropout":
        return int((~(flags & int(NavFlags.COLD_ATOM_GYRO_OK)).astype(bool) & (t_sol > START_S * 1e9)).sum())
    return "-"


def _injected(name: str, emu_imu, emu_ca) -> int | str:
    p, q = emu_imu.plan, emu_ca.plan
    m = {"imu-loss": p.lost.sum(), "imu-burst": p.lost.sum(), "imu-bus-down": p.bus_down.sum(),
         "imu-flip-1": p.corrupted.sum(), "imu-flip-3": p.corrupted.sum(), "imu-duplicate": p.duplicated.sum(),
         "imu-reorder": p.reordered.sum(), "imu-stuck": p.stuck.sum(), "imu-saturate": p.saturated.sum(),
         "ca-stale": 2 * q.stale.sum(), "ca-dropout": 2 * q.dropped.sum(),
         "ca-sigma": 2 * (q.sigma_faulted & emu_ca.m.gyro_valid).sum(), "ca-late": 2 * len(q.window),
         "imu-bias-step": 1}
    return int(m[name]) if name in m else 0


def run_matrix(duration_s: float = 120.0, speed: float = 100.0, seed: int = 1, names=None, framing: str = "fd",
               scenario_name: str | None = None, out_dir: Path | None = None, log=print) -> list[Row]:
    """Run the baseline and each fault of :data:`MATRIX` (or ``names``); one :class:`Row` each."""
    from hil import scenario
    from hil.flight import Flight
    from services.recording import store as recording
    from services.bus.common import DEFAULT_RATE_HZ, RunOptions
    from services.cli.pipeline import horizontal_errors, run_embedded
    scn = scenario.load(scenario_name)
    options = RunOptions(speed=speed, duration_s=duration_s, seed=seed)
    flight = Flight(scn, duration_s)
    names = list(names or MATRIX)
    if "none" not in names:
        names = ["none"] + names
    tmp = tempfile.TemporaryDirectory() if out_dir is None else None
    out = Path(tmp.name if tmp else out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, base_err = [], None
    try:
        for name in names:
            cfg = FaultConfig.from_mapping(MATRIX[name])
            path = out / f"faults-{name}.mcap"
            try:
                res = run_embedded(scn, options, None, framing, DEFAULT_RATE_HZ, str(path), flight=flight,
                                   faults=cfg)
            except Exception:  # a crash is a result of the matrix, not the end of it
                log(f"{name}: crashed\n{traceback.format_exc()}")
                rows.append(Row(name, "?", "?", "?", "?", float("nan"), 1, "?", "crashed"))
                continue
            nav, emu_imu, emu_ca = (res.services[k] for k in ("navigator", "imu-emulator", "cold-atom-emulator"))
            emu_alt = res.services["altimeter-emulator"]
            err = float(horizontal_errors(flight, res.calibrated)[-1])
            if name == "none":
                base_err = err
            t_acc, acc = nav.received_imu()
            wrong = wrongly_accepted(t_acc, acc, emu_imu.t_ns, emu_imu.plan.reference)
            rec = recording.read(path)
            from protocols import mcap_schemas as ms
            sols = [ms.from_mcap_json("qhil.NavSolution", d) for _, _, _, d in rec.of_schema("qhil.NavSolution")]
            flags = np.array([s.flags for s in sols], np.int64)
            t_sol = np.array([s.t_ns for s in sols], np.int64)
            frames_per = 1 if framing == "fd" else 6
            sent = {"qhil.CanFrame": emu_imu.sent * frames_per,
                    "qhil.ColdAtomMeasurement": 2 * len(emu_ca.plan.window),
                    "qhil.AltimeterSample": len(emu_alt.t_ns)}
            lost = sum(max(0, n - len(rec.of_schema(s))) for s, n in sent.items())
            c = res.counters
            rows.append(Row(name, _injected(name, emu_imu, emu_ca), _detected(name, c, flags, t_sol, cfg), wrong,
                            c.get("imu.bridged", 0), err - (base_err if base_err is not None else err), 0, lost))
    finally:
        if tmp is not None:
            tmp.cleanup()
    return rows


def table(rows: list[Row], base_err_m: float | None = None) -> str:
    """The matrix as fixed-width text."""
    head = f"{'fault':<15}{'injected':>9}{'detected':>9}{'wrong':>7}{'bridged':>9}{'d_err_m':>10}{'crash':>6}{'rec_lost':>9}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r.name:<15}{r.injected!s:>9}{r.detected!s:>9}{r.wrong!s:>7}{r.bridged!s:>9}"
                     f"{r.final_err_m:>10.3f}{r.crash:>6}{r.rec_lost!s:>9}")
    return "\n".join(lines)
