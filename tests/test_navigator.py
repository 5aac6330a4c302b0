"""The navigator's streaming API gives, bit for bit, the batch result, whatever the arrival order."""
import dataclasses

import numpy as np
import pytest

from hil import cold_atom
from hil.imu_model import ImuErrors, ImuNoise, grade, increment_sigma, measure
from hil.navigator import Navigator, NavigatorConfig, Solutions


@pytest.mark.parametrize("mode", ["running", "window", "both"])
def test_streaming_in_random_blocks_equals_batch(short_flight, mode):
    rng = np.random.default_rng(21)
    g = grade("aviation")
    imu = measure(short_flight.imu_truth, 0.005, ImuErrors.draw(g, rng), ImuNoise(*increment_sigma(g, "density", 0.005), rng))
    n = 12_000  # the first 60 s
    cfg = dataclasses.replace(cold_atom.ColdAtomConfig(), gyro_noise=1e-7)
    cam = cold_atom.measure(cfg, short_flight.imu_t, short_flight.imu_truth, 60.0, np.eye(3), rng)
    conf = NavigatorConfig(calibration=mode, output_rate_hz=50.0)
    alt_t, alt_h = short_flight.alt_t[:600], short_flight.alt_h[:600]
    batch = Navigator(conf, short_flight.initial).run(short_flight.imu_t[:n], imu[:n], cam, alt_t, alt_h)

    nav = Navigator(conf, short_flight.initial)
    parts = []
    # Deliver in time order per stream but with the cold-atom messages late and accel before gyro;
    # advance to each stream's watermark as a service would.
    order = rng.permutation(len(cam.t0))
    delivered = np.zeros(len(cam.t0), bool)
    i = 0
    while i < n:
        step = int(rng.integers(1, 400))
        for j in range(i, min(n, i + step)):
            nav.add_imu(short_flight.imu_t[j], imu[j])
        i = min(n, i + step)
        t_now = short_flight.imu_t[i - 1]
        for k in order:
            if not delivered[k] and (cam.t1[k] + 300_000_000 <= t_now or i == n):
                nav.add_cold_atom("accel", cam.t0[k], cam.t1[k], cam.accel[k], [0.0] * 3, cam.accel_valid[k])
                nav.add_cold_atom("gyro", cam.t0[k], cam.t1[k], cam.gyro[k], [1e-7] * 3, cam.gyro_valid[k])
                delivered[k] = True
        for t, h in zip(alt_t, alt_h):
            if t <= t_now and t > nav.t_ns:
                nav.add_altitude(t, h)
        watermark = max([cam.t1[k] for k in range(len(cam.t0)) if delivered[k]], default=0)
        parts.append(nav.advance(min(t_now, watermark) if i < n else t_now))
    stream = Solutions.concat(parts)
    np.testing.assert_array_equal(stream.t_ns, batch.t_ns)
    np.testing.assert_array_equal(stream.rows, batch.rows)


def test_bad_navigator_config_names_the_key():
    with pytest.raises(ValueError, match="navigator.calibration must be one of"):
        NavigatorConfig(calibration="sometimes")
    with pytest.raises(ValueError, match="navigator.mechanisation"):
        NavigatorConfig(mechanisation="rk4")
