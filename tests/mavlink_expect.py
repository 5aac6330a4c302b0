"""Expected MAVLink position messages from saved navigator solutions (test helper).

``run_solutions.npz`` / ``navigator.npz`` hold ``t_ns`` (scenario ns) and ``rows``
(lat, lon rad; h m ellipsoidal; v_NED m/s; q_nb w,x,y,z; ...).  The navigator sends
GLOBAL_POSITION_INT built by :func:`protocols.mavlink_mapping.global_position_int`
with ``home_alt_m`` = the navigator's initial height (``navigator.npz``
``initial[2]``, or the trajectory's height at t = 0), passed in.
"""
from __future__ import annotations

import numpy as np

from protocols import mavlink_mapping as mm, zenoh_messages as zm
from protocols.nav_flags import NavFlags

GPI_FIELDS = ("time_boot_ms", "lat", "lon", "alt", "relative_alt", "vx", "vy", "vz", "hdg")


def global_position_ints(t_ns: np.ndarray, rows: np.ndarray, home_alt_m: float) -> list[dict]:
    """GLOBAL_POSITION_INT field dicts (wire units: degE7, mm, cm/s, cdeg), one per solution."""
    out = []
    for t, r in zip(t_ns.tolist(), rows):
        sol = zm.NavSolution(int(t), float(r[0]), float(r[1]), float(r[2]), tuple(map(float, r[3:6])),
                             tuple(map(float, r[6:10])), 0.0, 0.0, (0.0,) * 3, (0.0,) * 3,
                             int(NavFlags.SOLUTION_VALID))
        m = mm.global_position_int(sol, home_alt_m=home_alt_m)
        out.append({f: getattr(m, f) for f in GPI_FIELDS})
    return out


def compare(received: list[dict], expected: list[dict]) -> dict:
    """Largest |difference| per field, and how many messages differ at all, in wire units."""
    n = min(len(received), len(expected))
    worst = {f: max((abs(received[i][f] - expected[i][f]) for i in range(n)), default=0) for f in GPI_FIELDS}
    differing = sum(any(received[i][f] != expected[i][f] for f in GPI_FIELDS) for i in range(n))
    return {"n": n, "worst": worst, "differing": differing}
