"""Tests for agrinav.navigation.lidar_odometry (ground speed from rice hills seen by the 2-D LiDAR)."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agrinav.bench.lidar_odometry import bench_lidar_odometry
from agrinav.config import ConfigError
from agrinav.navigation.lidar_odometry import (
    QUALITY_ONE_ROW,
    QUALITY_TWO_ROWS,
    GroundMotion,
    LidarOdometry,
    LidarOdometryParams,
    estimate_beam_increment,
    extract_hills,
)
from agrinav.navigation.rows import LineFit, RowDetection, RowDetectorParams, detect_rows_from_points, scan_to_points
from agrinav.sim.sensors import cast_rays

BEAMS = 1080
FOV = math.radians(270.0)
AMIN = -FOV / 2
INC = FOV / (BEAMS - 1)


class HillField:
    """Two straight rows of circular hills at y = +-0.38 m (map frame), seeded."""

    def __init__(self, seed: int = 0, spacing: float = 0.15, jitter: float = 0.015, extra=None):
        rng = np.random.default_rng(seed)
        xs = np.arange(-3.0, 8.0, spacing)
        cx, cy = [], []
        for y0 in (0.38, -0.38, 1.14, -1.14):
            cx.append(xs + rng.normal(0, jitter, xs.size))
            cy.append(np.full(xs.size, y0) + rng.normal(0, jitter, xs.size))
        self.cx = np.concatenate(cx)
        self.cy = np.concatenate(cy)
        self.cr = 0.04 + rng.uniform(-0.01, 0.01, self.cx.size)
        if extra is not None:
            ex, ey, er = extra
            self.cx = np.concatenate([self.cx, ex])
            self.cy = np.concatenate([self.cy, ey])
            self.cr = np.concatenate([self.cr, er])

    def points(self, x: float, y: float, yaw: float, noise: float = 0.0, rng=None) -> np.ndarray:
        r = cast_rays(self.cx, self.cy, self.cr, x, y, yaw, AMIN, INC, BEAMS, 8.0)
        if noise > 0:
            r = r + noise * rng.standard_normal(BEAMS)
        pts, _ = scan_to_points(r, AMIN, INC, 0.05, 8.0)
        return pts


def detect(pts: np.ndarray) -> RowDetection:
    return detect_rows_from_points(pts, RowDetectorParams())


def run_pair(field, pose0, pose1, prior_dx, prior_dpsi, params=None, noise=0.0, seed=0, det_fn=detect):
    rng = np.random.default_rng(seed)
    lo = LidarOdometry(params)
    p0 = field.points(*pose0, noise=noise, rng=rng)
    p1 = field.points(*pose1, noise=noise, rng=rng)
    assert lo.update(0.0, p0, det_fn(p0), 0.0, 0.0) is None  # first scan: reference only
    return lo, lo.update(0.1, p1, det_fn(p1), prior_dx, prior_dpsi)


def true_along(pose0, pose1, phi0: float) -> float:
    """Displacement of pose1 relative to pose0, in pose0's body frame, along direction phi0."""
    x0, y0, yaw0 = pose0
    dx, dy = pose1[0] - x0, pose1[1] - y0
    bx = math.cos(yaw0) * dx + math.sin(yaw0) * dy
    by = -math.sin(yaw0) * dx + math.cos(yaw0) * dy
    return bx * math.cos(phi0) + by * math.sin(phi0)


# ---------------------------------------------------------------- parameters


def test_default_params_validate():
    LidarOdometryParams().validate()


@pytest.mark.parametrize(
    "key,value",
    [("band_m", 0.0), ("min_matches", 1), ("search_step_m", 0.0), ("beam_gap", 1.0), ("half_fov_rad", 4.0),
     ("max_hill_radius_m", 0.005), ("speed_sigma_floor_mps", 0.0), ("min_match_fraction", 1.5)],
)
def test_bad_params_raise_with_key(key, value):
    p = LidarOdometryParams(**{key: value})
    with pytest.raises(ConfigError) as e:
        p.validate()
    assert e.value.key == key
    with pytest.raises(ConfigError):
        LidarOdometry(p)


# ---------------------------------------------------------------- hills


def test_hill_centres_and_radii_match_the_circles():
    field = HillField(seed=3, jitter=0.0)
    pts = field.points(0.0, 0.0, 0.0)
    hills = extract_hills(pts, detect(pts), LidarOdometryParams(), INC)
    assert hills.count >= 10
    # each hill centre lies within 2 mm (along the row) of a true circle centre
    for hx, hy in hills.xy:
        k = np.argmin(np.hypot(field.cx - hx, field.cy - hy))
        assert abs(field.cx[k] - hx) < 0.002
        assert abs(field.cy[k] - hy) < 0.004
    assert set(np.unique(hills.side)) == {0, 1}
    assert np.all(np.diff(hills.key) > 0)


def test_partly_hidden_hill_is_dropped():
    # a small plant just in front of the hill at (0.3, 0.38) hides part of it
    base = HillField(seed=1, jitter=0.0)
    k = int(np.argmin(np.hypot(base.cx - 0.30, base.cy - 0.38)))
    hx, hy = base.cx[k], base.cy[k]
    b = math.atan2(hy, hx)
    occ = (np.array([0.2 * math.cos(b - 0.06)]), np.array([0.2 * math.sin(b - 0.06)]), np.array([0.02]))
    field = HillField(seed=1, jitter=0.0, extra=occ)
    pts = field.points(0.0, 0.0, 0.0)
    det = detect(base.points(0.0, 0.0, 0.0))
    clear = extract_hills(base.points(0.0, 0.0, 0.0), det, LidarOdometryParams(), INC)
    hidden = extract_hills(pts, det, LidarOdometryParams(), INC)

    def has_hill(h):
        return bool(np.any(np.hypot(h.xy[:, 0] - hx, h.xy[:, 1] - hy) < 0.01))

    assert has_hill(clear)
    assert not has_hill(hidden)


def test_beam_increment_estimate():
    pts = HillField().points(0.0, 0.0, 0.0)
    assert estimate_beam_increment(pts) == pytest.approx(INC, rel=1e-6)
    assert estimate_beam_increment(np.zeros((0, 2))) == 0.0


# ---------------------------------------------------------------- known shifts


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    shift=st.floats(-0.12, 0.12),
    prior_err=st.floats(-0.04, 0.04),
    x0=st.floats(0.0, 2.0),
    seed=st.integers(0, 50),
)
def test_known_shift_is_recovered(shift, prior_err, x0, seed):
    """A noise-free scan pair with a known forward shift (either sign, up to max_shift) gives it back."""
    field = HillField(seed=seed)
    pose0, pose1 = (x0, 0.0, 0.0), (x0 + shift, 0.0, 0.0)
    lo, g = run_pair(field, pose0, pose1, shift + prior_err, 0.0)
    assert g is not None, lo.last_reject_reason
    assert isinstance(g, GroundMotion)
    assert abs(g.dx_along - shift) < 0.0015
    assert abs(g.speed - shift / 0.1) < 0.015
    assert g.dt == pytest.approx(0.1)
    assert g.quality == QUALITY_TWO_ROWS
    assert g.n_matches >= 6
    assert g.variance > 0


def test_noisy_shift_within_its_sigma():
    """With 1 cm range noise the error stays within a few reported sigmas, over many pairs."""
    z = []
    for seed in range(25):
        field = HillField(seed=seed)
        shift = 0.02 + 0.003 * seed
        lo, g = run_pair(field, (0.5, 0.0, 0.0), (0.5 + shift, 0.0, 0.0), shift, 0.0, noise=0.01, seed=seed)
        assert g is not None, lo.last_reject_reason
        z.append((g.dx_along - shift) / math.sqrt(g.dx_variance))
    z = np.array(z)
    assert np.all(np.abs(z) < 4.0)
    assert 0.2 < float(np.mean(z * z)) < 2.5


@pytest.mark.parametrize("slip", [0.2, 0.4])
@pytest.mark.parametrize("shift", [0.03, 0.08])
def test_slipping_wheel_prior_still_recovers_the_true_shift(slip, shift):
    """The wheels report shift / (1 - slip); the ground moved only shift."""
    field = HillField(seed=7)
    wheel = shift / (1.0 - slip)
    for prior in (wheel, shift * (1.0 - slip)):
        lo, g = run_pair(field, (1.0, 0.0, 0.0), (1.0 + shift, 0.0, 0.0), prior, 0.0, noise=0.005)
        assert g is not None, lo.last_reject_reason
        assert abs(g.dx_along - shift) < 0.002, (prior, g.dx_along)


def test_rotation_is_compensated_and_residual_rotation_estimated():
    field = HillField(seed=11)
    pose0 = (1.0, 0.05, 0.02)
    dpsi = 0.06
    pose1 = (1.0 + 0.05 * math.cos(0.05), 0.05 + 0.05 * math.sin(0.05), 0.02 + dpsi)
    pts0 = field.points(*pose0)
    phi0 = extract_hills(pts0, detect(pts0), LidarOdometryParams(), INC).phi
    truth = true_along(pose0, pose1, phi0)
    lo, g = run_pair(field, pose0, pose1, 0.05, dpsi)
    assert g is not None, lo.last_reject_reason
    assert abs(g.dx_along - truth) < 0.0015
    assert abs(g.dpsi_correction) < 0.001
    # a heading prediction wrong by +4 mrad: the shift is still right (two rows: eps barely couples to s) ...
    lo, g2 = run_pair(field, pose0, pose1, 0.05, dpsi + 0.004)
    assert g2 is not None, lo.last_reject_reason
    assert abs(g2.dx_along - truth) < 0.0015
    assert g2.dpsi_correction < -0.001  # pulled toward the truth, shrunk by the 1 mrad prior
    # ... and with a loose prior on the rotation the fit finds eps ~ -4 mrad
    loose = LidarOdometryParams(dpsi_sigma_rad=0.02)
    lo, g2 = run_pair(field, pose0, pose1, 0.05, dpsi + 0.004, params=loose)
    assert g2 is not None, lo.last_reject_reason
    assert abs(g2.dx_along - truth) < 0.0015
    assert g2.dpsi_correction == pytest.approx(-0.004, abs=0.001)
    # without compensating the rotation at all the answer is off (the test can fail)
    lo, g3 = run_pair(field, pose0, pose1, 0.05, 0.0, params=LidarOdometryParams(estimate_rotation=False))
    assert g3 is None or abs(g3.dx_along - truth) > 0.003


def test_reverse_and_standstill():
    field = HillField(seed=5)
    lo, g = run_pair(field, (2.0, 0.0, 0.0), (1.96, 0.0, 0.0), -0.04, 0.0)
    assert g is not None and g.dx_along == pytest.approx(-0.04, abs=0.0015) and g.speed < 0
    lo, g = run_pair(field, (2.0, 0.0, 0.0), (2.0, 0.0, 0.0), 0.01, 0.0, noise=0.01)
    assert g is not None and abs(g.speed) < 0.02


def test_points_out_of_scan_order_give_the_same_answer():
    field = HillField(seed=2)
    rng = np.random.default_rng(0)
    p0, p1 = field.points(0.5, 0, 0), field.points(0.53, 0, 0)
    lo = LidarOdometry()
    lo.update(0.0, p0, detect(p0), 0.0, 0.0)
    g = lo.update(0.1, p1, detect(p1), 0.03, 0.0)
    lo2 = LidarOdometry()
    lo2.update(0.0, p0[rng.permutation(len(p0))], detect(p0), 0.0, 0.0)
    g2 = lo2.update(0.1, p1[rng.permutation(len(p1))], detect(p1), 0.03, 0.0)
    assert g is not None and g2 is not None
    assert g2.dx_along == pytest.approx(g.dx_along, abs=1e-9)


# ---------------------------------------------------------------- degraded input


def left_only(pts):
    det = detect(pts)
    return RowDetection(left=det.left, right=None)


def test_one_row_gives_a_one_row_estimate_with_larger_variance():
    field = HillField(seed=4)
    lo, g2 = run_pair(field, (1.0, 0.0, 0.0), (1.04, 0.0, 0.0), 0.04, 0.0, noise=0.005)
    lo, g1 = run_pair(field, (1.0, 0.0, 0.0), (1.04, 0.0, 0.0), 0.04, 0.0, noise=0.005, det_fn=left_only)
    assert g2 is not None and g1 is not None
    assert g1.quality == QUALITY_ONE_ROW and g2.quality == QUALITY_TWO_ROWS
    assert abs(g1.dx_along - 0.04) < 0.003
    assert g1.dx_variance > g2.dx_variance


@pytest.mark.parametrize(
    "points,detection",
    [
        (np.zeros((0, 2)), RowDetection()),
        (np.zeros((0, 2)), None),
        (np.full((500, 2), np.nan), RowDetection(left=LineFit(0.34, 0.0, 50, 0.01, 50))),
        ("garbage", RowDetection(left=LineFit(0.34, 0.0, 50, 0.01, 50))),
        (np.zeros((10, 3)), RowDetection(left=LineFit(0.34, 0.0, 50, 0.01, 50))),
        (np.ones(7), RowDetection(left=LineFit(0.34, 0.0, 50, 0.01, 50))),
        (None, RowDetection(left=LineFit(float("nan"), 0.0, 50, 0.01, 50))),
        (None, "not a detection"),
    ],
)
def test_empty_or_garbage_input_returns_none(points, detection, caplog):
    field = HillField(seed=0)
    good = field.points(0.0, 0.0, 0.0)
    lo = LidarOdometry()
    lo.update(0.0, good, detect(good), 0.0, 0.0)
    with caplog.at_level(logging.DEBUG, logger="agrinav.navigation.lidar_odometry"):
        g = lo.update(0.1, points, detection, 0.03, 0.0)
    assert g is None
    assert lo.last_reject_reason
    assert any("no estimate" in r.message for r in caplog.records)
    # the reference survives a bad scan: the next good scan still gives the right shift over both intervals
    nxt = field.points(0.06, 0.0, 0.0)
    g = lo.update(0.2, nxt, detect(nxt), 0.03, 0.0)
    assert g is not None, lo.last_reject_reason
    assert g.dt == pytest.approx(0.2)
    assert g.dx_along == pytest.approx(0.06, abs=0.002)


def test_nan_points_mixed_in_are_ignored():
    field = HillField(seed=6)
    p0, p1 = field.points(0.5, 0, 0), field.points(0.53, 0, 0)
    det0, det1 = detect(p0), detect(p1)
    p1n = p1.copy()
    p1n[::37] = np.nan
    lo = LidarOdometry()
    lo.update(0.0, p0, det0, 0.0, 0.0)
    g = lo.update(0.1, p1n, det1, float("nan"), float("inf"))  # non-finite prediction -> 0
    assert g is not None, lo.last_reject_reason
    assert g.dx_along == pytest.approx(0.03, abs=0.002)


def test_bad_stamps_and_stale_reference():
    field = HillField(seed=8)
    p0, p1 = field.points(0.5, 0, 0), field.points(0.53, 0, 0)
    lo = LidarOdometry()
    assert lo.update(float("nan"), p0, detect(p0)) is None
    assert lo.update(1.0, p0, detect(p0)) is None  # reference
    assert lo.update(0.9, p1, detect(p1), 0.03) is None  # time went backwards: reset, new reference
    assert lo.update(2.0, p0, detect(p0), 0.0) is None  # 1.1 s later: stale, reset
    g = lo.update(2.1, p1, detect(p1), 0.03)
    assert g is not None and g.dx_along == pytest.approx(0.03, abs=0.002)


def test_row_gap_gives_none_never_a_wrong_value():
    # hills only for x < 1.2: a vehicle whose LiDAR looks at the bare gap gets no estimate
    field = HillField(seed=9)
    keep = field.cx < 1.2
    field.cx, field.cy, field.cr = field.cx[keep], field.cy[keep], field.cr[keep]
    lo = LidarOdometry()
    out = []
    x = 0.0
    for k in range(40):
        pts = field.points(x, 0.0, 0.0, noise=0.01, rng=np.random.default_rng(k))
        g = lo.update(0.1 * k, pts, detect(pts), 0.04, 0.0)
        if g is not None:
            out.append((x, g.dx_along))
        x += 0.04
    assert out  # estimates before the gap
    for xk, dx in out:
        assert abs(dx - 0.04) < 0.006
    assert max(xk for xk, _ in out) < 2.2  # none deep inside the gap


# ---------------------------------------------------------------- simulator drive


def test_simulator_drive_speed_within_a_few_mm_per_s():
    r = bench_lidar_odometry(duration_s=10.0, seed=0, slip=0.2)
    assert r["fraction_estimated"] > 0.9
    assert abs(r["speed_error_mean_mps"]) < 0.002
    assert r["speed_error_std_mps"] < 0.008  # wheel odometry: 0.02 m/s noise, here also 0.06 m/s slip bias
    assert abs(r["wheel_speed_error_mean_mps"]) > 0.05  # the wheels do see the slip (the test can fail)
    assert 0.3 < r["nees"] < 2.0
    assert r["fraction_abs_z_above_3"] < 0.03


def test_simulator_drive_curved_rows_heavy_slip():
    r = bench_lidar_odometry(duration_s=10.0, seed=1, slip=0.4, curvature_radius_m=30.0)
    assert r["fraction_estimated"] > 0.9
    assert abs(r["speed_error_mean_mps"]) < 0.002
    assert r["speed_error_std_mps"] < 0.008
    assert abs(r["bias_relative"]) < 0.01
    assert 0.3 < r["nees"] < 2.0
