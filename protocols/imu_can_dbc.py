"""The DBC text of the IMU interface, rendered from :data:`protocols.imu_can.FRAMES`.

``protocols/qhil_imu.dbc`` is ``dbc_text(0x100)``; a test checks the file
against this function and decodes it with cantools.  Signal scales are the
LSBs (2^-33 rad, 2^-29 m/s, 1 ns), written as exact decimals.  No I/O.
"""

from __future__ import annotations

from decimal import Decimal

from protocols.imu_can import DEFAULT_BASE_ID, FD_FRAME, FRAMES, ImuCanIds, SignalLayout

__all__ = ["dbc_text"]

_VFRAME_CHOICES = ('"StandardCAN","ExtendedCAN","reserved","J1939PG","reserved","reserved","reserved",'
                   '"reserved","reserved","reserved","reserved","reserved","reserved","reserved",'
                   '"StandardCAN_FD","ExtendedCAN_FD"')


def _num(x: float) -> str:
    """Exact decimal text of a float (powers of two have finite decimal expansions)."""
    if float(x).is_integer():
        return str(int(x))
    return str(Decimal(float(x)))


def _limits(sig: SignalLayout) -> tuple[str, str]:
    if sig.signed:
        lo, hi = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    else:
        lo, hi = 0, (1 << sig.length) - 1
    return _num(lo * sig.scale), _num(hi * sig.scale)


def dbc_text(base_id: int = DEFAULT_BASE_ID) -> str:
    """The DBC description of every frame for ``base_id`` (``protocols/qhil_imu.dbc`` is ``dbc_text(0x100)``)."""
    ImuCanIds.from_base(base_id)
    out = ['VERSION "qhil IMU CAN interface 1"', "", "NS_ :", "", "BS_:", "", "BU_: IMU NAV", ""]
    comments = []
    for fr in FRAMES:
        fid = base_id + fr.id_offset
        out.append(f"BO_ {fid} {fr.name}: {fr.length} IMU")
        comments.append(f'CM_ BO_ {fid} "{fr.comment}";')
        for sig in fr.signals:
            lo, hi = _limits(sig)
            sign = "-" if sig.signed else "+"
            out.append(f' SG_ {sig.name} : {sig.start_bit}|{sig.length}@1{sign} ({_num(sig.scale)},0) '
                       f'[{lo}|{hi}] "{sig.unit}" NAV')
            comments.append(f'CM_ SG_ {fid} {sig.name} "{sig.comment}";')
        out.append("")
    out.append('CM_ "qhil IMU increments, STANAG-4572-inspired (not conformant); see IMU_CAN_ICD.md";')
    out.extend(comments)
    out.append(f'BA_DEF_ BO_ "VFrameFormat" ENUM {_VFRAME_CHOICES};')
    out.append('BA_DEF_ "BusType" STRING ;')
    out.append('BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;')
    out.append('BA_DEF_DEF_ "VFrameFormat" "StandardCAN";')
    out.append('BA_DEF_DEF_ "BusType" "CAN";')
    out.append('BA_DEF_DEF_ "GenMsgCycleTime" 0;')
    out.append('BA_ "BusType" "CAN FD";')
    for fr in FRAMES:
        out.append(f'BA_ "GenMsgCycleTime" BO_ {base_id + fr.id_offset} 5;')
    out.append(f'BA_ "VFrameFormat" BO_ {base_id + FD_FRAME.id_offset} 14;')
    return "\n".join(out) + "\n"
