"""Ground-speed (LiDAR odometry) updates make wheel slip observable without GNSS."""

import math

import numpy as np
import pytest

from agrinav.navigation.localization import CvtrEkf, LocalizationParams, ODOM_SCALE


def _drive(ekf, seconds, wheel_speed, slip, rng, ground_speed=True, t0=0.0):
    t = t0
    for k in range(int(seconds * 50)):
        t = t0 + (k + 1) * 0.02
        ekf.update_imu(t, 0.0 + 0.01 * rng.standard_normal(), 0.0 + 0.005 * rng.standard_normal())
        if k % 5 == 2:
            ekf.update_odom(t, wheel_speed + 0.02 * rng.standard_normal(), 0.02 * rng.standard_normal())
        if ground_speed and k % 5 == 4:
            ekf.update_ground_speed(t, (1 - slip) * wheel_speed + 0.01 * rng.standard_normal(), 0.01**2)
    return t


def test_slip_scale_converges_from_ground_speed_alone():
    rng = np.random.default_rng(0)
    ekf = CvtrEkf(LocalizationParams(estimate_odom_scale=True), t0=0.0,
                  x0=[0, 0, 0, 0.3, 0, 0, 1.0])
    _drive(ekf, 20.0, 0.3, 0.2, rng)
    assert ekf.state[ODOM_SCALE] == pytest.approx(0.8, abs=0.01)
    # and the ground speed in the map frame follows the true (slipping) speed
    (vx_ground, _vy, _w), cov = ekf.ground_twist()
    assert vx_ground == pytest.approx(0.24, abs=3 * math.sqrt(cov[0, 0]) + 0.005)


def test_without_ground_speed_scale_is_not_learnt():
    rng = np.random.default_rng(0)
    ekf = CvtrEkf(LocalizationParams(estimate_odom_scale=True), t0=0.0, x0=[0, 0, 0, 0.3, 0, 0, 1.0])
    _drive(ekf, 20.0, 0.3, 0.2, rng, ground_speed=False)
    assert abs(ekf.state[ODOM_SCALE] - 1.0) < 0.05  # nothing observes k: it stays near its prior


def test_ground_speed_six_state_measures_vx():
    ekf = CvtrEkf(LocalizationParams(), t0=0.0, x0=[0, 0, 0, 0.5, 0, 0])
    for k in range(50):
        ekf.update_ground_speed(0.1 * (k + 1), 0.3, 0.01**2)
    assert ekf.state[3] == pytest.approx(0.3, abs=0.01)


@pytest.mark.parametrize("speed,var", [(math.nan, 1e-4), (0.3, math.nan), (0.3, -1.0), (0.3, 1e12), (50.0, 1e-4)])
def test_bad_ground_speed_rejected(speed, var, caplog):
    ekf = CvtrEkf(LocalizationParams(), t0=0.0, x0=[0, 0, 0, 0.3, 0, 0])
    ekf.update_ground_speed(0.1, 0.3, 1e-4)
    x = ekf.state.copy()
    with caplog.at_level("INFO"):
        r = ekf.update_ground_speed(0.2, speed, var)
    assert not r.accepted
    assert np.allclose(ekf.state[3:], x[3:]) and np.all(np.isfinite(ekf.covariance))
    assert caplog.records


def test_a_long_stop_does_not_walk_the_slip_scale_to_its_clamp():
    """Standing still, z = k v_x carries nothing on k: after 20 % slip is learnt, 240 s at rest (wheel and
    ground speed 0, with their noise) leave k near where it was. Without the minimum-speed rule
    (odom_scale_min_speed_mps 0) the linearised update walks it off, towards the clamp."""
    def stop(min_speed):
        rng = np.random.default_rng(1)
        ekf = CvtrEkf(LocalizationParams(estimate_odom_scale=True, odom_scale_min_speed_mps=min_speed), t0=0.0,
                      x0=[0, 0, 0, 0.3, 0, 0, 1.0])
        t = _drive(ekf, 20.0, 0.3, 0.2, rng)
        assert ekf.state[ODOM_SCALE] == pytest.approx(0.8, abs=0.02)
        _drive(ekf, 240.0, 0.0, 0.2, rng, t0=t)
        return ekf.state[ODOM_SCALE]

    assert stop(LocalizationParams().odom_scale_min_speed_mps) == pytest.approx(0.8, abs=0.02)
    assert stop(0.0) < 0.77


def test_the_clamp_warning_is_logged_once_per_episode(caplog):
    ekf = CvtrEkf(LocalizationParams(estimate_odom_scale=True), t0=0.0, x0=[0, 0, 0, 0.3, 0, 0, 1.0])
    with caplog.at_level("WARNING"):
        for k in range(20):  # the ground says 0.03 m/s under wheels at 0.3: k would go to 0.1, below the bound
            ekf.update_odom(0.1 * (k + 1), 0.3, 0.0)
            ekf.update_ground_speed(0.1 * (k + 1) + 0.05, 0.03, 1e-6)
    assert ekf.clamps >= 2
    assert sum("clamped" in r.getMessage() for r in caplog.records) == 1
