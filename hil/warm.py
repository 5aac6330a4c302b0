"""The navigation core's compiled functions, compiled (or loaded from numba's on-disk cache) ahead of use.

A first compilation of :func:`hil.kernel.run_block` takes tens of seconds, and it is not to be cut
half-way: a signal whose handler raises or exits while numba and LLVM are building a function leaves
their half-built objects to the process's teardown (seen as SIGSEGV, exit -11, in clean-clone test
runs).  :func:`warm` runs every compiled function that the truth and the navigator use once, on a few
samples of their real argument types, so that the compilation happens where the caller chooses:
``qhil run`` in process mode calls it, with SIGINT and SIGTERM held
(:func:`services.bus.common.signals_held`), before it starts any service, and the services it starts then
only load the cache.  :func:`warm_truth` is the part the truth needs (``hil.earth``'s radii and gravity),
seconds at most.
"""
from __future__ import annotations

import numpy as np


def warm_truth() -> None:
    """Compile or load the functions the truth (:mod:`hil.trajectory`, :mod:`hil.flight`) calls."""
    from hil import earth
    lat = np.array([0.9, 0.95])
    earth.radii(0.9)
    earth.radii(lat)
    earth.gravity(lat, np.array([3000.0, 3000.0]))


def warm() -> None:
    """Compile or load every compiled function of the truth and the navigator (one kernel serves every
    mechanisation and calibration mode: they are arguments of :func:`hil.kernel.run_block`)."""
    from hil.navigator import InitialState, Navigator, NavigatorConfig
    warm_truth()
    initial = InitialState(0, 0.9, 0.0, 3000.0, np.array([100.0, 0.0, 0.0]), np.zeros(3))
    t_ns = np.arange(1, 5, dtype=np.int64) * 5_000_000
    imu = np.zeros((4, 6))
    imu[:, 5] = -9.8 * 0.005
    for mechanisation in ("quaternion", "euler"):
        Navigator(NavigatorConfig(mechanisation=mechanisation), initial).run(t_ns, imu)
