"""CAN bus time: worst-case frame lengths in bits (ISO 11898-1 bit stuffing) and the IMU's bus load.

Lengths are in bits on the wire, intermission included; bit rates in bit/s;
the load is the fraction of bus time (0..1).  ``protocols/IMU_CAN_ICD.md``
section 5 tabulates :func:`bus_load` for the usual bit rates.  No I/O.
"""

from __future__ import annotations

from protocols.errors import ProtocolError, Reason
from protocols.imu_can import CLASSIC_LENGTHS, DEFAULT_BASE_ID, FD_LENGTH, ImuCanIds

__all__ = ["classic_frame_bits", "fd_frame_bits", "bus_load"]

_FD_DLC_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
_IFS_BITS = 3


def classic_frame_bits(data_bytes: int, extended: bool = False) -> int:
    """Worst-case length of one classic CAN data frame in bits, intermission included.

    SOF..CRC is ``g + 8 s`` bits (g = 34 for an 11-bit identifier, 54 for
    29-bit), of which at most ``floor((g + 8 s - 1) / 4)`` stuff bits; then
    CRC delimiter 1, ACK 2, EOF 7 and the 3-bit intermission.
    """
    if not 0 <= data_bytes <= 8:
        raise ProtocolError(Reason.RANGE, f"classic CAN carries 0..8 bytes, not {data_bytes}")
    g = 54 if extended else 34
    stuffed = g + 8 * data_bytes
    return stuffed + (stuffed - 1) // 4 + 1 + 2 + 7 + _IFS_BITS


def fd_frame_bits(data_bytes: int, extended: bool = False) -> tuple[int, int]:
    """Worst-case CAN FD frame length as (bits at the nominal rate, bits at the data rate).

    Arbitration phase (nominal rate): SOF, identifier, RRS, IDE, FDF, res,
    BRS (17 bits for 11-bit identifiers, 36 for 29-bit) with their stuff
    bits, then CRC delimiter, ACK 2, EOF 7, intermission 3.  Data phase (data
    rate): ESI, DLC 4, data, the remaining dynamic stuff bits, stuff count 4,
    CRC-17 (up to 16 bytes) or CRC-21, and one fixed stuff bit per 4 bits of
    stuff count plus CRC.  Dynamic stuff bits: at most ``floor((n - 1) / 4)``
    over the n bits from SOF to the end of the data field; those falling in
    the arbitration phase are counted at the nominal rate (conservative).
    """
    if data_bytes not in _FD_DLC_LENGTHS:
        raise ProtocolError(Reason.RANGE, f"CAN FD carries {_FD_DLC_LENGTHS} bytes, not {data_bytes}")
    arb = 36 if extended else 17
    data_region = 1 + 4 + 8 * data_bytes
    stuff_total = (arb + data_region - 1) // 4
    stuff_arb = (arb - 1) // 4
    crc = 17 if data_bytes <= 16 else 21
    fixed_stuff = -(-(4 + crc) // 4)
    nominal = arb + stuff_arb + 1 + 2 + 7 + _IFS_BITS
    data = data_region + (stuff_total - stuff_arb) + 4 + crc + fixed_stuff
    return nominal, data


def bus_load(framing: str, rate_hz: float = 200.0, nominal_bitrate: float = 1e6,
             data_bitrate: float | None = None, base_id: int = DEFAULT_BASE_ID, authenticated: bool = False) -> float:
    """Fraction of bus time the IMU's frames take at ``rate_hz`` samples/s, worst-case stuffing.

    Args:
        framing: ``"classic"`` (six frames of 8, 8, 8, 5, 5, 7 bytes) or ``"fd"`` (one 64-byte frame).
        rate_hz: samples per second.
        nominal_bitrate: arbitration bit rate in bit/s.
        data_bitrate: CAN FD data-phase bit rate in bit/s (default: the nominal rate, no bit-rate switch).
        base_id: the IMU's base identifier; only 11-bit identifiers are used.
        authenticated: the authenticated profile (IMU_CAN_ICD.md section 6): classic adds the 8-byte
            authenticator frame per sample; the FD frame keeps its 64 bytes (the MAC is in reserved bytes).
    """
    ImuCanIds.from_base(base_id)
    if framing == "classic":
        bits = sum(classic_frame_bits(n) for n in CLASSIC_LENGTHS + ((8,) if authenticated else ()))
        return rate_hz * bits / nominal_bitrate
    if framing == "fd":
        nominal, data = fd_frame_bits(FD_LENGTH)
        return rate_hz * (nominal / nominal_bitrate + data / (data_bitrate or nominal_bitrate))
    raise ProtocolError(Reason.VALUE, f"framing must be 'classic' or 'fd', not {framing!r}")
