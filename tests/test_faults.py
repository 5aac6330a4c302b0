"""Fault injection (services/emulators/faults.py) and the navigator surviving it.

Expected counts are derived here from the documented rules (the generator
``default_rng([seed, 0x51F4, stream])`` and the interval definitions), not by
calling the planner, and compared with what the navigator counted.
"""
from __future__ import annotations

import numpy as np
import pytest

from hil import scenario
from protocols import imu_can, mcap_schemas as ms
from protocols.nav_flags import NavFlags
from services.recording import store as recording
from services.bus.common import LOCKSTEP, RunOptions
from services.cli.fault_matrix import wrongly_accepted
from services.emulators.faults import FaultConfig, imu_plan
from services.cli.pipeline import horizontal_errors, run_embedded

from bounds import bridging_sigma_m

SEED = 1
DUR = 60.0
OPTIONS = RunOptions(speed=LOCKSTEP, duration_s=DUR, seed=SEED)
"""Lockstep: the emulators wait on the navigator's backlog, not the wall clock, so a busy machine that cannot
hold a fixed speed (bursts behind schedule, a starved emulator thread taken for a dropout) cannot fail these."""


def u(stream: int, n: int) -> np.ndarray:
    return np.random.default_rng([SEED, 0x51F4, stream]).random(n)


def edge_trimmed(missing: np.ndarray) -> int:
    """Missing samples a sequence counter can see: not before the first nor after the last received."""
    got = np.flatnonzero(~missing)
    return int(missing[got[0]:got[-1] + 1].sum())



@pytest.fixture(scope="module")
def flight():
    from hil.study.montecarlo import Flight
    return Flight(scenario.load(), DUR)


@pytest.fixture(scope="module")
def baseline(flight):
    return run_embedded(scenario.load(), OPTIONS, None, flight=flight, faults=FaultConfig())


def solution_flags(path):
    rec = recording.read(path)
    sols = [ms.from_mcap_json("qhil.NavSolution", d) for _, _, _, d in rec.of_schema("qhil.NavSolution")]
    return rec, np.array([s.t_ns for s in sols]), np.array([s.flags for s in sols])


def test_config_from_items_and_toml(tmp_path):
    (tmp_path / "f.toml").write_text("[faults]\nimu_loss_rate = 0.02\nimu_burst_len = 5\n")
    cfg = FaultConfig.from_items(["imu_flip_bits=2"], FaultConfig.from_toml(tmp_path / "f.toml"))
    assert (cfg.imu_loss_rate, cfg.imu_burst_len, cfg.imu_flip_bits) == (0.02, 5, 2)
    assert cfg.as_dict(changed_only=True) == {"imu_loss_rate": 0.02, "imu_burst_len": 5, "imu_flip_bits": 2}
    with pytest.raises(ValueError, match="unknown fault"):
        FaultConfig.from_items(["imu_los_rate=0.1"])
    with pytest.raises(ValueError, match="ca_late_s='soon': expected a number"):
        FaultConfig.from_items(["ca_late_s=soon"])
    with pytest.raises(ValueError):
        FaultConfig(imu_loss_rate=1.5)


def test_plan_follows_the_documented_rules():
    n = 5000
    t = (np.arange(n, dtype=np.int64) + 1) * 5_000_000
    counts = np.arange(6 * n, dtype=np.int64).reshape(n, 6)
    cfg = FaultConfig(imu_loss_rate=0.05, imu_flip_rate=0.03, imu_flip_bits=3, imu_duplicate_rate=0.02,
                      imu_burst_rate=1.0, imu_burst_len=7)
    plan = imu_plan(cfg, SEED, t, counts, np.full(n, 3), imu_rate_hz=200.0)
    lost = u(1, n) < 0.05
    for s in np.flatnonzero(u(2, n) < 1.0 / 200):
        lost[s:s + 7] = True
    assert np.array_equal(plan.lost, lost)
    assert np.array_equal(plan.corrupted, (u(3, n) < 0.03) & ~lost)
    assert np.array_equal(plan.duplicated, (u(4, n) < 0.02) & ~lost)
    assert all(len(set(f)) == 3 for f in plan.flips if f)
    assert len(plan.sample) == (~lost).sum() + plan.duplicated.sum()


@pytest.mark.parametrize("rate_hz", [50.0, 400.0])
def test_burst_probability_follows_the_imu_rate(rate_hz):
    """A burst rate r (per second) is r / f per sample at the IMU rate f, whatever f is."""
    n = 20000
    t = (np.arange(n, dtype=np.int64) + 1) * round(1e9 / rate_hz)
    cfg = FaultConfig(imu_burst_rate=2.0, imu_burst_len=3)
    plan = imu_plan(cfg, SEED, t, np.zeros((n, 6), np.int64), np.zeros(n, np.int64), imu_rate_hz=rate_hz)
    lost = np.zeros(n, bool)
    for s in np.flatnonzero(u(2, n) < 2.0 / rate_hz):
        lost[s:s + 3] = True
    assert np.array_equal(plan.lost, lost)
    # about r bursts per second of flight, i.e. r * n / f in all
    starts = np.count_nonzero(u(2, n) < 2.0 / rate_hz)
    assert abs(starts - 2.0 * n / rate_hz) < 4 * np.sqrt(2.0 * n / rate_hz)
    with pytest.raises(ValueError, match="imu_rate_hz"):
        imu_plan(cfg, SEED, t, np.zeros((n, 6), np.int64), np.zeros(n, np.int64), imu_rate_hz=0.0)


def test_imu_transport_faults_detected_and_bridged(flight, baseline, tmp_path):
    cfg = FaultConfig(imu_loss_rate=0.01, imu_flip_rate=0.01, imu_flip_bits=3, imu_duplicate_rate=0.01)
    res = run_embedded(scenario.load(), OPTIONS, None, flight=flight, faults=cfg, record=str(tmp_path / "a.mcap"))
    n = len(flight.imu_t)
    lost = u(1, n) < 0.01
    corrupted = (u(3, n) < 0.01) & ~lost
    dup = (u(4, n) < 0.01) & ~lost
    c = res.counters
    assert c["imu.rejected.crc"] == corrupted.sum() + (corrupted & dup).sum() > 0
    assert c["imu.rejected.duplicate"] == (dup & ~corrupted).sum() > 0
    missing = lost | corrupted
    assert c["imu.lost"] == edge_trimmed(missing) == c["imu.bridged"]
    nav, emu = res.services["navigator"], res.services["imu-emulator"]
    t_acc, acc = nav.received_imu()
    assert np.array_equal(t_acc, flight.imu_t[~missing])
    assert wrongly_accepted(t_acc, acc, emu.t_ns, emu.plan.reference) == 0
    # bridging the 1 % of lost samples barely moves the solution: within 4 sigma of what the
    # bridging's own error predicts (bridging_sigma_m; 2-D, P(|d| > 4 sigma) = exp(-8) = 3e-4).
    # Here sigma is about 0.025 m and d 0.013 m; bridged rows set to zero move it by 0.2 m.
    d = abs(horizontal_errors(flight, res.calibrated)[-1] - horizontal_errors(flight, baseline.calibrated)[-1])
    bound = 4.0 * bridging_sigma_m(flight.imu_t, missing, DUR)
    assert d < bound, f"bridging {missing.sum()} samples moved the final error by {d:.3f} m (bound {bound:.3f} m)"
    # the recorder lost nothing the IMU emulator sent
    rec, t_sol, flags = solution_flags(tmp_path / "a.mcap")
    assert len(rec.of_schema("qhil.CanFrame")) == emu.sent == (~lost).sum() + dup.sum()
    assert (flags & NavFlags.IMU_GAP_BRIDGED).any()


def test_imu_sensor_faults_and_bus_down(flight, baseline, tmp_path):
    cfg = FaultConfig(imu_stuck_at_s=20.0, imu_stuck_s=0.5, imu_saturate_at_s=30.0, imu_saturate_s=1.0,
                      imu_saturate_accel=9.0, imu_bus_down_at_s=40.0, imu_bus_down_s=0.5, imu_reorder_rate=0.005)
    res = run_embedded(scenario.load(), OPTIONS, None, flight=flight, faults=cfg, record=str(tmp_path / "b.mcap"))
    t = flight.imu_t
    nav, emu = res.services["navigator"], res.services["imu-emulator"]
    c = res.counters
    assert c["imu.rejected.stuck"] == ((t >= 20e9) & (t < 20.5e9)).sum() == 100
    lim = np.floor(9.0 * 0.005 / imu_can.LSB_DV_MPS)
    in_sat = (t >= 30e9) & (t < 31e9)
    clipped = in_sat & (np.abs(emu.plan.reference[:, 3:]) > lim).any(axis=1)
    assert c["imu.rejected.saturated"] == clipped.sum() > 0
    # reordering: each swapped pair's older sample arrives second; the reorder buffer
    # (services/imu_reorder.ReorderBuffer) puts it back, so it is counted once and none is rejected
    want = u(5, len(t)) < 0.005
    down = (t >= 40e9) & (t < 40.5e9)
    k = np.flatnonzero(emu.plan.reordered)
    assert want[k].all() and not down[k].any() and len(k) > 0
    assert c["imu.reordered"] == len(k)
    assert c.get("imu.rejected.order", 0) == 0
    t_acc, acc = nav.received_imu()
    assert wrongly_accepted(t_acc, acc, emu.t_ns, emu.plan.reference) == 0
    assert not np.isin(t[down], t_acc).any()
    # the bus was really closed and a new one opened (virtual bus: this side only; socketcan in the
    # QEMU guest, tests/test_vm_faults.py, sets vcan0 itself down and up)
    assert emu.link.cycles == 1 and not emu.link.is_down and emu.link_errors == []
    assert emu.sent == len(emu.plan.sample)
    rec, t_sol, flags = solution_flags(tmp_path / "b.mcap")
    after_gap = (t_sol > 40.5e9) & (t_sol < 41.4e9)
    assert not (flags[after_gap] & NavFlags.IMU_OK).any() and (flags[after_gap] & NavFlags.DEGRADED).all()
    assert (flags[t_sol > 45e9] & NavFlags.IMU_OK).all()
    # the stuck, saturated and bus-down spans are bridged; reordered samples are put back, so
    # they cost nothing: the change stays within 4 sigma of the bridging's predicted error
    # (bridging_sigma_m: about 0.2 m here, measured 0.27 m)
    bridged = ((t >= 20e9) & (t < 20.5e9)) | clipped | down
    d = abs(horizontal_errors(flight, res.calibrated)[-1] - horizontal_errors(flight, baseline.calibrated)[-1])
    bound = 4.0 * bridging_sigma_m(t, bridged, DUR)
    assert d < bound, f"the sensor faults moved the final error by {d:.3f} m (bound {bound:.3f} m)"


def test_cold_atom_dropout_stale_sigma_and_resume(flight, tmp_path):
    cfg = FaultConfig(ca_dropout_at_s=10.0, ca_dropout_s=25.0, ca_stale_rate=0.1, ca_sigma_at_s=50.0,
                      ca_sigma_gyro=1e-7)
    res = run_embedded(scenario.load(), OPTIONS, None, flight=flight, faults=cfg, record=str(tmp_path / "c.mcap"))
    emu = res.services["cold-atom-emulator"]
    t1 = emu.m.t1
    dropped = (t1 >= 10e9) & (t1 < 35e9)
    repeat = (u(6, len(t1)) < 0.1) & ~dropped
    c, nc = res.counters, res.nav_counters
    # repeats sent while the flight still runs are all rejected; later ones may find the navigator finished
    # (a repeat of a window rejected for its sigma may be rejected for its sigma again)
    bad_sigma = ~dropped & (t1 >= 50e9) & emu.m.gyro_valid
    early = repeat & (t1 + 5e9 < DUR * 1e9 - 2e9) & ~bad_sigma
    assert early.sum() <= c["cold_atom_gyro.rejected.stale"] <= repeat.sum() and early.sum() > 0
    assert bad_sigma.sum() <= c["cold_atom_gyro.rejected.sigma"] <= (bad_sigma | (bad_sigma & repeat)).sum() \
        + (bad_sigma & repeat).sum()
    assert bad_sigma.sum() > 0
    assert c.get("cold_atom_accel.rejected.sigma", 0) == 0
    healthy = (~dropped & (t1 < 50e9)).sum()
    assert healthy - 2 <= nc["windows_applied_gyro"] <= healthy
    rec, t_sol, flags = solution_flags(tmp_path / "c.mcap")
    ok = (flags & NavFlags.COLD_ATOM_GYRO_OK).astype(bool)
    assert ok[(t_sol > 2e9) & (t_sol < 10e9)].all()
    assert not ok[(t_sol > 14e9) & (t_sol < 35e9)].any()
    assert ok[(t_sol > 38e9) & (t_sol < 50e9)].all()       # back after the dropout
    assert (flags[(t_sol > 14e9) & (t_sol < 35e9)] & NavFlags.DEGRADED).all()
    assert not (flags[(t_sol > 38e9) & (t_sol < 50e9)] & NavFlags.DEGRADED).any()  # and it clears
    assert len(res.calibrated.t_ns) == DUR * 10
