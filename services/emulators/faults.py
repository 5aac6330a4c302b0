"""Fault injection: one frozen configuration, turned into deterministic per-sample plans for the emulators.

:class:`FaultConfig` is plain data (loadable from a TOML ``[faults]`` table or
``--fault KEY=VALUE`` options, written into the MCAP metadata by
:meth:`FaultConfig.as_dict`).  Every random choice comes from
``numpy.random.default_rng([seed, FAULT_RNG_TAG, stream])`` with the run's
seed and one fixed ``stream`` number per fault kind (:data:`RNG_STREAMS`), so
each fault is reproducible from (config, seed) alone and one fault kind never
shifts another's draws.  Times are scenario seconds; ``*_at_s`` / ``*_s``
pairs are half-open intervals [at, at + duration) over a sample's time tag
(IMU: the end of its interval; cold-atom: the window end t1).  0 disables.

IMU on CAN (sample k, time tag t_k, n samples; ``u_s`` is ``rng(stream s).random(n)``):

- ``imu_loss_rate`` p: sample k is not sent iff ``u_1[k] < p``.
- ``imu_burst_rate`` r (bursts/s), ``imu_burst_len`` L: a burst starts at k iff
  ``u_2[k] < r / f`` (f: the scenario's IMU rate, Hz); samples k .. k+L-1 are not sent.
- ``imu_drop_every`` N / ``imu_corrupt_every`` M: the legacy periodic rules
  ((k+1) % N == 0 not sent; (k+1) % M == 0: bit 0 of FD byte 12 / classic frame 2 byte 1 flipped).
- ``imu_flip_rate`` p, ``imu_flip_bits`` b: the frame of sample k gets b
  distinct bits flipped iff ``u_3[k] < p``; the bit positions are
  ``rng(stream 7).choice(nbits, b, replace=False)`` drawn once per such k in
  increasing k (nbits 512 for the FD frame, 64 in classic frame 2).  Each is a
  CRC failure (CRC-32 / CRC-16 detect any 1..3 flipped bits at these lengths).
- ``imu_duplicate_rate`` p: sample k's frame(s) are sent twice iff ``u_4[k] < p``.
- ``imu_reorder_rate`` p: iff ``u_5[k] < p`` (and k+1 exists and is itself sent
  in order), sample k is held back and sent right after sample k+1.
- ``imu_stuck_at_s``, ``imu_stuck_s``: every sample in the interval repeats the
  counts of the last sample before it, with a valid status word (a frozen
  sensor that does not know it is frozen).
- ``imu_bias_step_at_s``, ``imu_bias_step_gyro`` (rad/s), ``imu_bias_step_accel``
  (m/s^2): a bias added on every body axis from that time on, before
  quantisation (a physical sensor change: the frames are good).
- ``imu_saturate_at_s``, ``imu_saturate_s``, ``imu_saturate_gyro`` (rad/s),
  ``imu_saturate_accel`` (m/s^2): in the interval each axis's increment is
  clipped to +-limit x dt (0 = that sensor not clipped); a clipped sample
  carries GYRO_SATURATED / ACCEL_SATURATED, as the real sensor reports it.
- ``imu_bus_down_at_s``, ``imu_bus_down_s``: the CAN interface is down: nothing
  is sent in the interval.  With a :class:`services.bus.connections.CanLink` (every
  ``qhil`` command) the emulator closes its bus at the start and opens a new one at
  the end; on ``socketcan`` it also sets the interface itself down and up (``ip
  link``, needs CAP_NET_ADMIN: checked at start-up), so every reader on it sees the
  kernel's ENETDOWN and the silence.

Cold-atom (window k):

- ``ca_late_s``: every window is published this long after its end t1.
- ``ca_stale_rate`` p, ``ca_stale_after_s`` (default 5): iff ``u_6[k] < p`` window
  k is published a second time, unchanged (its old t0, t1), ``ca_stale_after_s`` later.
- ``ca_dropout_at_s``, ``ca_dropout_s``: windows ending in the interval are not published.
- ``ca_sigma_at_s``, ``ca_sigma_gyro`` (rad/s), ``ca_sigma_accel`` (m/s^2): from
  that time on the valid windows report this sigma instead of the true one
  (< 0, the default, = not misreported).
"""
from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FAULT_RNG_TAG = 0x51F4
RNG_STREAMS = {"loss": 1, "burst": 2, "flip": 3, "duplicate": 4, "reorder": 5, "stale": 6, "flip_bits": 7}


def fault_rng(seed: int, stream: str) -> np.random.Generator:
    """The generator of one fault kind (see :data:`RNG_STREAMS`) for the run's seed."""
    return np.random.default_rng([int(seed), FAULT_RNG_TAG, RNG_STREAMS[stream]])


def in_interval(t_ns: np.ndarray, at_s: float, dur_s: float) -> np.ndarray:
    """Mask of time tags (ns) in [at_s, at_s + dur_s); all False when dur_s <= 0."""
    t = np.asarray(t_ns, np.int64)
    if dur_s <= 0:
        return np.zeros(t.shape, bool)
    return (t >= round(at_s * 1e9)) & (t < round((at_s + dur_s) * 1e9))


@dataclass(frozen=True)
class FaultConfig:
    """Every injectable fault; the defaults inject nothing.  See the module docstring for each rule."""
    imu_loss_rate: float = 0.0
    imu_burst_rate: float = 0.0
    imu_burst_len: int = 0
    imu_drop_every: int = 0
    imu_corrupt_every: int = 0
    imu_flip_rate: float = 0.0
    imu_flip_bits: int = 1
    imu_duplicate_rate: float = 0.0
    imu_reorder_rate: float = 0.0
    imu_stuck_at_s: float = 0.0
    imu_stuck_s: float = 0.0
    imu_bias_step_at_s: float = 0.0
    imu_bias_step_gyro: float = 0.0
    imu_bias_step_accel: float = 0.0
    imu_saturate_at_s: float = 0.0
    imu_saturate_s: float = 0.0
    imu_saturate_gyro: float = 0.0
    imu_saturate_accel: float = 0.0
    imu_bus_down_at_s: float = 0.0
    imu_bus_down_s: float = 0.0
    ca_late_s: float = 0.0
    ca_stale_rate: float = 0.0
    ca_stale_after_s: float = 5.0
    ca_dropout_at_s: float = 0.0
    ca_dropout_s: float = 0.0
    ca_sigma_at_s: float = 0.0
    ca_sigma_gyro: float = -1.0
    ca_sigma_accel: float = -1.0

    def __post_init__(self):
        from hil import validation
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("ca_sigma_gyro", "ca_sigma_accel"):
                validation.number(f"fault {f.name}", v, unit="(< 0 = not misreported)")  # finite
            else:
                validation.number(f"fault {f.name}", v, hi=validation.TIME_TAG_MAX_S if f.name.endswith("_s")
                                  else None)  # finite; a time within the 48-bit time tag's span
            if f.name.endswith("_rate") and f.name != "imu_burst_rate" and not 0.0 <= v <= 1.0:
                raise ValueError(f"fault {f.name} must be in [0, 1], got {v}")
            if f.name in ("imu_burst_rate", "imu_burst_len", "imu_drop_every", "imu_corrupt_every",
                          "imu_stuck_s", "imu_saturate_s", "imu_bus_down_s", "ca_late_s", "ca_dropout_s",
                          "ca_stale_after_s", "imu_saturate_gyro", "imu_saturate_accel") and v < 0:
                raise ValueError(f"fault {f.name} must be >= 0, got {v}")
        # physics: a burst rate above the IMU's own rate (bursts/s) would start a burst at every sample;
        # 200 Hz is the ICD's nominal rate, imu_plan scales by the scenario's rate
        validation.number("fault imu_burst_rate", self.imu_burst_rate, 0.0, validation.IMU_RATE_MAX_HZ,
                          unit="bursts/s", why="at most one burst per IMU sample")
        if not 1 <= self.imu_flip_bits <= 3:
            raise ValueError(f"fault imu_flip_bits must be 1..3 (what the CRCs guarantee to detect), "
                             f"got {self.imu_flip_bits}")

    # -- construction -------------------------------------------------------
    @classmethod
    def from_mapping(cls, table: dict) -> "FaultConfig":
        """From a ``[faults]`` table or parsed ``--fault`` items; an unknown key raises ValueError."""
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(table) - set(fields))
        if unknown:
            raise ValueError(f"unknown fault(s) {unknown}; known: {', '.join(fields)}")
        kw = {}
        for k, v in table.items():
            typ = int if fields[k].type in ("int", int) else float
            try:
                kw[k] = typ(v)
            except (TypeError, ValueError):
                raise ValueError(f"{k}={v!r}: expected {'an integer' if typ is int else 'a number'}") from None
        return cls(**kw)

    @classmethod
    def from_toml(cls, path: str | Path) -> "FaultConfig":
        """The ``[faults]`` table of a TOML file (absent = no faults)."""
        try:
            with open(path, "rb") as f:
                data = tomllib.load(f)
        except IsADirectoryError:
            raise ValueError(f"{path}: is a directory, not a TOML file") from None
        except OSError as exc:
            raise ValueError(f"{path}: cannot read: {exc.strerror}") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}: not valid TOML: {exc}") from None
        other = sorted(set(data) - {"faults"})
        if other:  # a misnamed table ([fault]) would otherwise inject nothing without a word
            raise ValueError(f"{path}: unknown table(s) or key(s) {', '.join(other)}; the file holds one [faults] "
                             "table")
        table = data.get("faults", {})
        if not isinstance(table, dict):
            raise ValueError(f"{path}: 'faults' must be a [faults] table of KEY = VALUE, got {table!r}")
        return cls.from_mapping(table)

    @classmethod
    def from_items(cls, items, base: "FaultConfig | None" = None) -> "FaultConfig":
        """From ``KEY=VALUE`` strings (``--fault``), on top of ``base``."""
        table = dict(base.as_dict()) if base is not None else {}
        for item in items or []:
            if "=" not in item:
                raise ValueError(f"--fault {item!r}: expected KEY=VALUE, e.g. imu_loss_rate=0.01")
            k, v = item.split("=", 1)
            table[k.strip()] = v.strip()
        return cls.from_mapping(table)

    def as_dict(self, changed_only: bool = False) -> dict:
        """Every field (or only those that differ from the default), for metadata and reports."""
        d = dataclasses.asdict(self)
        if changed_only:
            default = dataclasses.asdict(FaultConfig())
            d = {k: v for k, v in d.items() if v != default[k]}
        return d

    @property
    def active(self) -> bool:
        return bool(self.as_dict(changed_only=True))


@dataclass
class ImuPlan:
    """The IMU emulator's transmissions, in order: ``sample[i]`` is the sample index of
    transmission i and ``flips[i]`` the frame bits it flips (empty tuple: intact).
    ``counts`` (n, 6) int64 and ``status`` (n,) are what each sample carries after the
    sensor faults (stuck, bias step, saturation); ``reference`` (n, 6) are the counts
    a healthy sensor with the same bias step would send: what a navigator should accept."""
    sample: np.ndarray
    flips: list
    counts: np.ndarray
    status: np.ndarray
    reference: np.ndarray
    lost: np.ndarray
    corrupted: np.ndarray
    duplicated: np.ndarray
    reordered: np.ndarray
    stuck: np.ndarray
    saturated: np.ndarray
    bus_down: np.ndarray


def imu_sensor_faults(cfg: FaultConfig, t_ns: np.ndarray, dtheta: np.ndarray, dv: np.ndarray):
    """Increments (rad, m/s; (n, 3) each) with the bias step added, and per-axis clip limits
    (rad, m/s; inf = none) and the saturation interval mask."""
    dt = np.diff(np.concatenate([[0], np.asarray(t_ns, np.int64)])) * 1e-9
    dtheta, dv = np.array(dtheta, float), np.array(dv, float)
    step = np.asarray(t_ns) >= round(cfg.imu_bias_step_at_s * 1e9)
    if cfg.imu_bias_step_gyro:
        dtheta[step] += cfg.imu_bias_step_gyro * dt[step, None]
    if cfg.imu_bias_step_accel:
        dv[step] += cfg.imu_bias_step_accel * dt[step, None]
    window = in_interval(t_ns, cfg.imu_saturate_at_s, cfg.imu_saturate_s)
    return dtheta, dv, dt, window


def imu_plan(cfg: FaultConfig, seed: int, t_ns: np.ndarray, counts: np.ndarray, status: np.ndarray,
             framing: str = "fd", *, imu_rate_hz: float) -> ImuPlan:
    """Apply the IMU rules of the module docstring to a clean sample stream.

    ``counts`` (n, 6) int64 and ``status`` (n,) are the healthy sensor's samples
    (bias step already included: :func:`imu_sensor_faults`); stuck and saturation
    are applied here, the transport faults become the transmission list.
    ``imu_rate_hz``: the scenario's IMU rate, which turns the burst rate (per second)
    into a per-sample probability.
    """
    if not imu_rate_hz > 0:
        raise ValueError(f"imu_rate_hz must be > 0, got {imu_rate_hz}")
    from protocols import imu_can
    n = len(t_ns)
    k = np.arange(n)
    reference = np.array(counts, np.int64)
    counts = reference.copy()
    status = np.array(status, np.int64)
    # saturation: clip in counts to +-limit*dt
    sat = np.zeros(n, bool)
    window = in_interval(t_ns, cfg.imu_saturate_at_s, cfg.imu_saturate_s)
    if window.any():
        dt = np.diff(np.concatenate([[0], np.asarray(t_ns, np.int64)])) * 1e-9
        for sl, limit, lsb, bit in ((slice(0, 3), cfg.imu_saturate_gyro, imu_can.LSB_DTHETA_RAD,
                                     imu_can.ImuStatus.GYRO_SATURATED),
                                    (slice(3, 6), cfg.imu_saturate_accel, imu_can.LSB_DV_MPS,
                                     imu_can.ImuStatus.ACCEL_SATURATED)):
            if limit <= 0:
                continue
            lim = np.floor(limit * dt / lsb).astype(np.int64)[:, None]
            block = counts[:, sl]
            clip = window[:, None] & (np.abs(block) > lim)
            counts[:, sl] = np.where(clip, np.sign(block) * lim, block)
            hit = clip.any(axis=1)
            status[hit] |= int(bit)
            sat |= hit
    stuck = in_interval(t_ns, cfg.imu_stuck_at_s, cfg.imu_stuck_s)
    if stuck.any():
        first = int(np.flatnonzero(stuck)[0])
        if first > 0:
            counts[stuck] = counts[first - 1]
        else:
            stuck[:] = False
    lost = np.zeros(n, bool)
    if cfg.imu_loss_rate:
        lost |= fault_rng(seed, "loss").random(n) < cfg.imu_loss_rate
    if cfg.imu_burst_rate and cfg.imu_burst_len:
        starts = np.flatnonzero(fault_rng(seed, "burst").random(n) < cfg.imu_burst_rate / imu_rate_hz)
        for s in starts:
            lost[s:s + cfg.imu_burst_len] = True
    if cfg.imu_drop_every:
        lost |= (k + 1) % cfg.imu_drop_every == 0
    bus_down = in_interval(t_ns, cfg.imu_bus_down_at_s, cfg.imu_bus_down_s)
    lost |= bus_down
    corrupted = np.zeros(n, bool)
    flips_of: dict[int, tuple] = {}
    if cfg.imu_flip_rate:
        corrupted = (fault_rng(seed, "flip").random(n) < cfg.imu_flip_rate) & ~lost
        bits_rng = fault_rng(seed, "flip_bits")
        nbits = 512 if framing == "fd" else 64
        for j in np.flatnonzero(corrupted):
            flips_of[int(j)] = tuple(int(b) for b in bits_rng.choice(nbits, cfg.imu_flip_bits, replace=False))
    if cfg.imu_corrupt_every:
        legacy = ((k + 1) % cfg.imu_corrupt_every == 0) & ~lost & ~corrupted
        for j in np.flatnonzero(legacy):
            flips_of[int(j)] = (12 * 8,) if framing == "fd" else (8,)
        corrupted |= legacy
    dup = (fault_rng(seed, "duplicate").random(n) < cfg.imu_duplicate_rate) & ~lost if cfg.imu_duplicate_rate \
        else np.zeros(n, bool)
    want_swap = fault_rng(seed, "reorder").random(n) < cfg.imu_reorder_rate if cfg.imu_reorder_rate \
        else np.zeros(n, bool)
    order: list[int] = []
    reordered = np.zeros(n, bool)
    j = 0
    while j < n:
        if want_swap[j] and j + 1 < n and not lost[j] and not lost[j + 1] and not want_swap[j + 1]:
            order += [j + 1, j]
            reordered[j] = True
            j += 2
            continue
        if not lost[j]:
            order.append(j)
        j += 1
    sample, flips = [], []
    for j in order:
        for _ in range(2 if dup[j] else 1):
            sample.append(j)
            flips.append(flips_of.get(j, ()))
    return ImuPlan(np.array(sample, np.int64), flips, counts, status, reference, lost, corrupted, dup,
                   reordered, stuck, sat, bus_down)


def flip_bits(data: bytes, bits) -> bytes:
    """``data`` with the given bit positions (bit b = byte b // 8, mask 1 << b % 8) inverted."""
    b = bytearray(data)
    for bit in bits:
        b[bit // 8] ^= 1 << (bit % 8)
    return bytes(b)


@dataclass
class ColdAtomPlan:
    """The cold-atom emulator's publications in send order: window index, send time (ns of
    scenario time), and whether it is a stale repeat; plus the sigma override mask."""
    window: np.ndarray
    send_t_ns: np.ndarray
    stale: np.ndarray
    dropped: np.ndarray
    sigma_faulted: np.ndarray


def cold_atom_plan(cfg: FaultConfig, seed: int, t1_ns: np.ndarray) -> ColdAtomPlan:
    """Apply the cold-atom rules of the module docstring to windows ending at ``t1_ns``."""
    t1 = np.asarray(t1_ns, np.int64)
    m = len(t1)
    dropped = in_interval(t1, cfg.ca_dropout_at_s, cfg.ca_dropout_s)
    late = int(round(cfg.ca_late_s * 1e9))
    idx = np.flatnonzero(~dropped)
    send = t1[idx] + late
    stale = np.zeros(len(idx), bool)
    if cfg.ca_stale_rate:
        rep = (fault_rng(seed, "stale").random(m) < cfg.ca_stale_rate) & ~dropped
        ridx = np.flatnonzero(rep)
        idx = np.concatenate([idx, ridx])
        send = np.concatenate([send, t1[ridx] + late + int(round(cfg.ca_stale_after_s * 1e9))])
        stale = np.concatenate([stale, np.ones(len(ridx), bool)])
    o = np.argsort(send, kind="stable")
    sigma = np.zeros(m, bool)
    if cfg.ca_sigma_gyro >= 0 or cfg.ca_sigma_accel >= 0:
        sigma = t1 >= round(cfg.ca_sigma_at_s * 1e9)
    return ColdAtomPlan(idx[o], send[o], stale[o], dropped, sigma)
