"""Several vehicles on one bus system: who each one is on every bus.

A fleet's run (``qhil run --vehicles N``) flies N aircraft over the same scenario at once, on one
CAN bus and one Zenoh network.  Vehicle ``i`` (from 0) is a :class:`FleetMember`:

=============  ======================================  ===============================================
bus            what tells the vehicles apart           vehicle ``i``
=============  ======================================  ===============================================
CAN            the IMU's base identifier ``B``         ``--base-id`` + 0x10 * i (protocols/IMU_CAN_ICD.md:
               (16 identifiers from ``B``)             each IMU owns ``B .. B + 15``)
Zenoh          the key space ``qhil/<vehicle>/**``     ``--vehicle``'s trailing number + i (qhil1, qhil2, ...)
MAVLink        the system id                           ``--system-id`` + i
sensor errors  the seed                                ``--seed`` + i
=============  ======================================  ===============================================

So a fleet's vehicle ``i`` is, bus for bus, the one-vehicle run ``qhil run --vehicle <its id> --seed <its
seed> --base-id <its base> --system-id <its id>``, and its navigator's output equals that run's.  A
navigator takes only its own vehicle's frames and samples; the others' it ignores and counts apart
from rejections (``other.can.0x110``, ``other.zenoh.qhil2``: :mod:`services.navigator.gate_io`,
:meth:`services.navigator.service.NavigatorService._zenoh_router`).  The recording holds every vehicle, its
``qhil`` metadata lists them (``fleet``, JSON: :func:`fleet_metadata`), and replay takes one
(``--vehicle``): :func:`member_of`.
"""
from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass

from protocols import imu_can
from protocols.mavlink_mapping import DEFAULT_SYSTEM_ID
from protocols.zenoh_messages import validate_chunk

MAX_SYSTEM_ID = 255
"""The last MAVLink system id a vehicle may have (0 is broadcast)."""


@dataclass(frozen=True)
class FleetMember:
    """One vehicle of a fleet: its Zenoh key chunk ``vehicle``, the ``seed`` of its sensors' errors, its
    IMU's CAN ``base_id`` (11-bit, a multiple of 0x10) and its MAVLink ``system_id`` (1..255)."""
    vehicle: str
    seed: int
    base_id: int = imu_can.DEFAULT_BASE_ID
    system_id: int = DEFAULT_SYSTEM_ID

    def __post_init__(self) -> None:
        validate_chunk(self.vehicle)
        imu_can.ImuCanIds.from_base(self.base_id)  # raises ProtocolError for a bad base identifier
        if not isinstance(self.system_id, int) or not 1 <= self.system_id <= MAX_SYSTEM_ID:
            raise ValueError(f"MAVLink system id {self.system_id!r} of {self.vehicle} must be in 1..{MAX_SYSTEM_ID}")


def vehicle_names(first: str, n: int) -> list[str]:
    """``n`` vehicle ids counting on from ``first``'s trailing number (``qhil1`` -> qhil1, qhil2, ...; a name
    without one: ``uav`` -> uav, uav2, uav3, ...)."""
    m = re.fullmatch(r"(.*?)(\d+)", first)
    if m is None:
        return [first] + [f"{first}{k}" for k in range(2, n + 1)]
    stem, k0 = m.group(1), int(m.group(2))
    return [f"{stem}{k0 + i}" for i in range(n)]


def plan(n: int, vehicle: str = "qhil1", seed: int = 1, base_id: int = imu_can.DEFAULT_BASE_ID,
         system_id: int = DEFAULT_SYSTEM_ID) -> list[FleetMember]:
    """The ``n`` vehicles of a fleet from the first one's identities (see the module docstring).

    Raises:
        ValueError: ``n`` < 1, or the fleet does not fit: base identifiers past 0x7F0 or system ids past 255
            (the message says how many vehicles fit)."""
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"--vehicles must be a whole number >= 1, not {n!r}")
    imu_can.ImuCanIds.from_base(base_id)
    fit_can = (0x7F0 - base_id) // 0x10 + 1
    fit_mav = MAX_SYSTEM_ID - system_id + 1
    if n > min(fit_can, fit_mav):
        fit = min(fit_can, fit_mav)
        raise ValueError(f"--vehicles {n}: from --base-id 0x{base_id:03X} and --system-id {system_id}, {fit} "
                         f"vehicle{'s' if fit > 1 else ''} fit (base identifiers up to 0x7F0, system ids up to 255)")
    return [FleetMember(v, seed + i, base_id + 0x10 * i, system_id + i)
            for i, v in enumerate(vehicle_names(vehicle, n))]


def fleet_metadata(members: list[FleetMember]) -> str:
    """The ``fleet`` entry of a recording's ``qhil`` metadata: a JSON list of the members' fields."""
    return json.dumps([asdict(m) for m in members])


def members_of(meta: dict[str, str]) -> list[FleetMember]:
    """The vehicles a recording's ``qhil`` metadata names: its ``fleet`` list, else the one vehicle of a
    one-vehicle recording (its ``vehicle`` and ``seed``, at the default base identifier and system id).

    Raises:
        ValueError: a ``fleet`` entry that is not a list of members."""
    raw = meta.get("fleet")
    if raw is None:
        return [FleetMember(meta.get("vehicle", "qhil1"), int(meta.get("seed", "1")))]
    try:
        return [FleetMember(**d) for d in json.loads(raw)]
    except (ValueError, TypeError) as exc:
        raise ValueError(f"recording metadata fleet={raw[:80]!r}: not a list of vehicles ({exc})") from None


def member_of(meta: dict[str, str], vehicle: str | None) -> FleetMember:
    """The member ``vehicle`` of a recording (None: its first).

    Raises:
        ValueError: the recording has no such vehicle (the message lists those it has)."""
    members = members_of(meta)
    if vehicle is None:
        return members[0]
    for m in members:
        if m.vehicle == vehicle:
            return m
    raise ValueError(f"--vehicle {vehicle}: the recording has {', '.join(m.vehicle for m in members)}")
