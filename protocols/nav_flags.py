"""The navigator's status flags: one uint32 bit layout shared by every output.

The same word travels in :class:`protocols.zenoh_messages.NavSolution.flags`,
:class:`protocols.zenoh_messages.NavStatus.flags`, the MAVLink HEARTBEAT
``custom_mode`` field, and (mapped) in ESTIMATOR_STATUS and SYS_STATUS; see
:mod:`protocols.mavlink_mapping`.  Bit 0 is the least significant bit; bits
12-31 are spare (sent 0, ignored on receipt).
"""

from __future__ import annotations

from enum import IntFlag

__all__ = ["NavFlags"]


class NavFlags(IntFlag):
    """Navigator status bits (uint32)."""

    IMU_OK = 1 << 0                     #: IMU increments arriving in time and valid
    COLD_ATOM_GYRO_OK = 1 << 1          #: cold-atom gyro measurements arriving and valid
    COLD_ATOM_ACCEL_OK = 1 << 2         #: cold-atom accelerometer measurements arriving and valid
    ALTIMETER_OK = 1 << 3               #: altimeter readings arriving and valid; height is aided
    CALIBRATING = 1 << 4                #: online calibration running but not yet converged
    GYRO_CAL_ACTIVE = 1 << 5            #: gyro bias estimate being applied
    ACCEL_CAL_ACTIVE = 1 << 6           #: accelerometer bias estimate being applied
    IMU_GAP_BRIDGED = 1 << 7            #: missing IMU samples were bridged since the last solution
    DEGRADED = 1 << 8                   #: solution usable but below specification now (clears when the cause passes)
    RESTARTED_FROM_CHECKPOINT = 1 << 9  #: the navigator resumed from a saved state
    SOLUTION_VALID = 1 << 10            #: initialised and aligned: position, velocity, attitude are meaningful
    IMU_AUTH_ALARM = 1 << 11            #: authenticated CAN: two different IMU frames claimed one sequence (a forger) lately

    COLD_ATOM_OK = COLD_ATOM_GYRO_OK | COLD_ATOM_ACCEL_OK  #: both cold-atom streams fine
