"""The IMU emulator's quantiser: float increments to int32 counts, the rounding remainder carried exactly.

Delta-angles in rad become counts of 2^-33 rad, delta-velocities in m/s
counts of 2^-29 m/s (:data:`protocols.imu_can.LSB_AXES`).  Rounding each
sample on its own would give a constant input a bias of up to half an LSB
per sample; :class:`ImuEncoder` carries the remainder into the next sample,
so the running sum of the counts stays within half an LSB of the running
sum of the true increments.  No I/O.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from protocols.errors import ProtocolError, Reason
from protocols.imu_can import INT32_MAX, INT32_MIN, LSB_AXES, NOMINAL_STATUS, ImuCounts, ImuStatus

__all__ = ["ImuEncoder"]

_RES_BITS = 1092          # residual scale: units of 2^-1092 LSB (>= 1074, a multiple of 26)
_HALF = 1 << (_RES_BITS - 1)
_LIMB = 26
_LIMB_MASK = (1 << _LIMB) - 1
_N_LIMBS = _RES_BITS // _LIMB
_SCALES = tuple(1.0 / lsb for lsb in LSB_AXES)   # exact: 2^33 counts per rad (x3), 2^29 per m/s (x3)
_BATCH_ROWS = 1 << 18
_FAST_LIMBS = 6           # fractional limbs the vectorised path handles (156 bits below the LSB)
_FAST_ABS = 2.0 ** 31


def _exact(v: float) -> int:
    """A finite float in LSB units as an exact integer in units of 2^-1092 LSB."""
    n, d = v.as_integer_ratio()
    return n << (_RES_BITS + 1 - d.bit_length())


class ImuEncoder:
    """Quantise float increments to int32 counts, carrying the rounding remainder.

    Per axis the encoder keeps the exact residual r = (sum of true
    increments) - (sum of sent counts), in LSB units, as an integer scaled by
    2^1092 (every finite double is a multiple of 2^-1074, so the arithmetic
    is exact).  Each sample sends ``c = floor(x + r + 1/2)`` and keeps
    ``r' = x + r - c``; hence for every run length the running sum of sent
    counts is the running sum of the true increments rounded to the nearest
    LSB: the difference stays in [-1/2, +1/2) LSB and never grows.

    A count outside int32 is clipped, the matching ``*_SATURATED`` status bit
    is set, and that axis's residual restarts at zero (a clipped sensor has
    lost the excess, as a real one does).
    """

    def __init__(self) -> None:
        self._res = [0, 0, 0, 0, 0, 0]

    def reset(self) -> None:
        """Forget the carried remainders."""
        self._res = [0, 0, 0, 0, 0, 0]

    @property
    def residual_lsb(self) -> tuple[float, ...]:
        """Carried remainder per axis (dtheta x, y, z, dv x, y, z) in LSB, rounded to float."""
        return tuple(r / (1 << _RES_BITS) for r in self._res)

    def quantise(self, dtheta_rad: Sequence[float], dv_mps: Sequence[float]) -> tuple[tuple[int, ...], tuple[int, ...], int]:
        """One sample: increments (rad, m/s, body x, y, z) -> (dtheta counts, dv counts, saturation status bits).

        Raises:
            ProtocolError: ``VALUE`` for NaN/inf or not three axes per sensor.
        """
        values = tuple(dtheta_rad) + tuple(dv_mps)
        if len(values) != 6:
            raise ProtocolError(Reason.VALUE, "IMU increments need 3 gyro and 3 accelerometer axes")
        out = []
        sat = 0
        res = self._res
        for i in range(6):
            x = float(values[i])
            if not math.isfinite(x):
                raise ProtocolError(Reason.VALUE, f"IMU increment axis {i} is {x}")
            v = x * _SCALES[i]
            if math.isfinite(v):
                total = res[i] + _exact(v)
                c = (total + _HALF) >> _RES_BITS
            else:
                c = 1 << 63 if v > 0 else -(1 << 63)
            if INT32_MIN <= c <= INT32_MAX:
                res[i] = total - (c << _RES_BITS)
            else:
                c = INT32_MAX if c > 0 else INT32_MIN
                res[i] = 0
                sat |= ImuStatus.GYRO_SATURATED if i < 3 else ImuStatus.ACCEL_SATURATED
            out.append(c)
        return tuple(out[:3]), tuple(out[3:]), int(sat)

    def encode(self, seq: int, t_ns: int, dtheta_rad: Sequence[float], dv_mps: Sequence[float],
               status: int = NOMINAL_STATUS) -> ImuCounts:
        """Quantise one sample and wrap it with its counter, time tag (ns) and status."""
        dt, dv, sat = self.quantise(dtheta_rad, dv_mps)
        return ImuCounts(seq, t_ns, dt, dv, int(status) | sat)

    def quantise_batch(self, dtheta_rad: np.ndarray, dv_mps: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Many consecutive samples at once, same result as calling :meth:`quantise` per row.

        Args:
            dtheta_rad: (n, 3) delta-angles in rad, body x, y, z.
            dv_mps: (n, 3) delta-velocities in m/s, body x, y, z.

        Returns:
            (dtheta counts (n, 3) int64, dv counts (n, 3) int64, saturation status bits (n,) int64).

        Raises:
            ProtocolError: ``VALUE`` for NaN/inf or wrong shapes.
        """
        dt = np.asarray(dtheta_rad, dtype=np.float64)
        dv = np.asarray(dv_mps, dtype=np.float64)
        if dt.ndim != 2 or dt.shape[1] != 3 or dv.shape != dt.shape:
            raise ProtocolError(Reason.VALUE, "quantise_batch needs two (n, 3) arrays")
        if not (np.isfinite(dt).all() and np.isfinite(dv).all()):
            raise ProtocolError(Reason.VALUE, "IMU increments contain NaN or inf")
        v = np.concatenate((dt, dv), axis=1) * _SCALES
        counts = np.empty(v.shape, dtype=np.int64)
        sat = np.zeros(v.shape[0], dtype=np.int64)
        for start in range(0, v.shape[0], _BATCH_ROWS):
            block = v[start:start + _BATCH_ROWS]
            if np.abs(block).max(initial=0.0) < _FAST_ABS:
                done = self._fast_block(block)
                if done is not None:
                    counts[start:start + len(block)] = done
                    continue
            for j, row in enumerate(block):
                a, b, s = self.quantise(row[:3] * LSB_AXES[:3], row[3:] * LSB_AXES[3:])
                counts[start + j] = a + b
                sat[start + j] = s
        return counts[:, :3], counts[:, 3:], sat

    def _fast_block(self, v: np.ndarray) -> np.ndarray | None:
        """Exact vectorised carry: cumulative sums in 26-bit limbs, rounded, differenced.

        Returns None (the caller falls back to the scalar path) if a count would
        leave int32 or an input needs more than 156 fractional bits.
        """
        n = v.shape[0]
        whole = np.floor(v)
        frac = v - whole                       # exact, in [0, 1)
        limbs = []
        while frac.any():
            if len(limbs) == _FAST_LIMBS:
                return None
            frac = frac * float(1 << _LIMB)
            limb = np.floor(frac)
            frac = frac - limb
            limbs.append(limb.astype(np.int64))
        res_whole = []
        res_frac = []
        for r in self._res:
            res_whole.append(r >> _RES_BITS)
            res_frac.append(r & ((1 << _RES_BITS) - 1))
        need = max((_N_LIMBS - ((f & -f).bit_length() - 1) // _LIMB if f else 0) for f in res_frac)
        if need > _FAST_LIMBS:
            return None
        while len(limbs) < need:
            limbs.append(np.zeros(v.shape, dtype=np.int64))
        nl = len(limbs)
        ints = np.empty((n + 1, 6), dtype=np.int64)
        ints[0] = res_whole
        ints[1:] = whole.astype(np.int64)
        acc_int = np.cumsum(ints, axis=0)
        acc = []
        for j, limb in enumerate(limbs):
            col = np.empty((n + 1, 6), dtype=np.int64)
            shift = _RES_BITS - _LIMB * (j + 1)
            col[0] = [(f >> shift) & _LIMB_MASK for f in res_frac]
            col[1:] = limb
            acc.append(np.cumsum(col, axis=0))
        for j in range(nl - 1, 0, -1):
            acc[j - 1] += acc[j] >> _LIMB
            acc[j] &= _LIMB_MASK
        if nl:
            acc_int += acc[0] >> _LIMB
            acc[0] &= _LIMB_MASK
            rounded = acc_int + (acc[0] >= (1 << (_LIMB - 1)))
        else:
            rounded = acc_int
        counts = np.diff(rounded, axis=0)
        if counts.min(initial=0) < INT32_MIN or counts.max(initial=0) > INT32_MAX:
            return None
        for i in range(6):
            r = (int(acc_int[-1, i]) - int(rounded[-1, i])) << _RES_BITS
            for j in range(nl):
                r += int(acc[j][-1, i]) << (_RES_BITS - _LIMB * (j + 1))
            self._res[i] = r
        return counts
