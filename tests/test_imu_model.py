"""Classical IMU error model against Table 1 and random-walk statistics."""
import numpy as np
import pytest

from hil.imu_model import GRADES, MICRO_G, ImuErrors, ImuNoise, grade, increment_sigma, measure

AVIATION = GRADES["aviation"]
DT = 0.005


def test_aviation_grade_is_table_1():
    # Wright et al. 2022, Table 1 (gyro bias read as a rate, DESIGN.md).
    g = grade("aviation")
    assert g.accel_bias == pytest.approx(30 * 9.80665e-6)
    assert g.accel_noise == pytest.approx(15 * 9.80665e-6)
    assert g.gyro_bias == pytest.approx(0.05e-6)
    assert g.gyro_noise == pytest.approx(2.0e-6)
    assert g.accel_scale == g.gyro_scale == pytest.approx(10e-6)
    assert g.accel_nonorthogonality == g.gyro_nonorthogonality == pytest.approx(10e-6)
    with pytest.raises(ValueError, match="known grades"):
        grade("consumer")


def test_fixed_errors_have_table_1_sigmas():
    rng = np.random.default_rng(11)
    draws = [ImuErrors.draw(AVIATION, rng) for _ in range(4000)]
    gb = np.array([d.gyro_bias for d in draws])
    ab = np.array([d.accel_bias for d in draws])
    m = np.array([d.gyro_matrix - np.eye(3) for d in draws])
    # sigma of a sample std of n = 12000 normals is sigma / sqrt(2n) ~ 0.65 %: allow 3 %.
    assert gb.std() == pytest.approx(0.05e-6, rel=0.03)
    assert ab.std() == pytest.approx(30 * MICRO_G, rel=0.03)
    assert m[:, [0, 1, 2], [0, 1, 2]].std() == pytest.approx(10e-6, rel=0.03)
    assert m[:, [0, 0, 1, 1, 2, 2], [1, 2, 0, 2, 0, 1]].std() == pytest.approx(10e-6, rel=0.03)


@pytest.mark.parametrize("convention,gyro,accel", [
    ("density", 2.0e-6 * np.sqrt(DT), 15 * MICRO_G * np.sqrt(DT)),
    ("per-sample", 2.0e-6 * DT, 15 * MICRO_G * DT),
])
def test_increment_noise_sigma(convention, gyro, accel):
    s_th, s_dv = increment_sigma(AVIATION, convention, DT)
    assert s_th == pytest.approx(gyro) and s_dv == pytest.approx(accel)
    noise = ImuNoise(s_th, s_dv, np.random.default_rng(5)).draw(200_000)
    assert noise[:, :3].std() == pytest.approx(gyro, rel=0.01)
    assert noise[:, 3:].std() == pytest.approx(accel, rel=0.01)


def test_velocity_random_walk_grows_as_sqrt_t():
    # 400 independent 16 s runs of 200 Hz noise: the std of the summed dv after t is
    # N sqrt(t) (density reading), so it doubles from 1 s to 4 s and from 4 s to 16 s.
    s_th, s_dv = increment_sigma(AVIATION, "density", DT)
    noise = ImuNoise(s_th, s_dv, np.random.default_rng(8)).draw(400 * 3200).reshape(400, 3200, 6)
    walk = np.cumsum(noise[:, :, 3:], axis=1)
    for t in (1.0, 4.0, 16.0):
        k = int(t / DT) - 1
        assert walk[:, k, :].std() == pytest.approx(15 * MICRO_G * np.sqrt(t), rel=0.06)


def test_noise_stream_is_the_same_in_blocks_or_whole():
    a = ImuNoise(1.0, 2.0, np.random.default_rng(3)).draw(1000)
    n = ImuNoise(1.0, 2.0, np.random.default_rng(3))
    b = np.vstack([n.draw(k) for k in (1, 10, 289, 700)])
    np.testing.assert_array_equal(a, b)


def test_measure_applies_eqs_3_and_4():
    rng = np.random.default_rng(2)
    e = ImuErrors.draw(grade("tactical"), rng)
    truth = rng.normal(size=(10, 6))
    out = measure(truth, DT, e, None)
    for i in range(10):
        np.testing.assert_allclose(out[i, :3], e.gyro_matrix @ truth[i, :3] + e.gyro_bias * DT, rtol=1e-14)
        np.testing.assert_allclose(out[i, 3:], e.accel_matrix @ truth[i, 3:] + e.accel_bias * DT, rtol=1e-14)
