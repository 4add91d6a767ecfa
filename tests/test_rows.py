"""Tests for agrinav.navigation.rows (LiDAR crop-row detection)."""

from __future__ import annotations

import logging
import math
from dataclasses import replace

import numpy as np
import pytest
from conftest import real_data
from hypothesis import given, settings
from hypothesis import strategies as st

from agrinav.bench.rows import PaddyScanParams, cast_scan, make_paddy_field, paddy_truth, synth_paddy_scan
from agrinav.config import ConfigError, validate
from agrinav.msgs import Header, LaserScan
from agrinav.navigation.rows import (
    LineFit,
    RowDetection,
    RowDetectorParams,
    RowPrior,
    centerline_from_lines,
    detect_rows,
    detect_rows_from_points,
    detect_rows_from_scan,
    estimate_corridor,
    fit_line_ransac,
    fit_line_tls,
    kmeans_1d,
    row_confidence,
    scan_to_points,
)


def line_points(d: float, phi: float, s: np.ndarray) -> np.ndarray:
    """Points on the line n . p = d (n = (-sin phi, cos phi)) at along-row positions s."""
    n = np.array([-math.sin(phi), math.cos(phi)])
    t = np.array([math.cos(phi), math.sin(phi)])
    return d * n[None, :] + s[:, None] * t[None, :]


def corridor_points(dl: float, dr: float, phi: float, n: int = 120, s0: float = -0.3, s1: float = 3.5):
    s = np.linspace(s0, s1, n)
    return np.vstack([line_points(dl, phi, s), line_points(dr, phi, s)])


def to_scan(xy: np.ndarray, n_beams: int = 1080, fov: float = math.radians(270.0)):
    """Nearest-beam LaserScan of points (the closest return per beam)."""
    inc = fov / n_beams
    amin = -fov / 2
    a = np.arctan2(xy[:, 1], xy[:, 0])
    r = np.hypot(xy[:, 0], xy[:, 1])
    k = np.round((a - amin) / inc).astype(int)
    ok = (k >= 0) & (k < n_beams)
    ranges = np.full(n_beams, np.inf)
    np.minimum.at(ranges, k[ok], r[ok])
    return ranges, amin, inc


# ---------------------------------------------------------------- exact fits


def test_tls_exact_on_hand_computed_line():
    # y = 0.4 + 0.1 x  ->  phi = atan(0.1), d = 0.4 cos(phi)
    x = np.linspace(0.0, 3.0, 31)
    xy = np.column_stack([x, 0.4 + 0.1 * x])
    d, phi = fit_line_tls(xy)
    assert phi == pytest.approx(math.atan(0.1), abs=1e-12)
    assert d == pytest.approx(0.4 * math.cos(math.atan(0.1)), abs=1e-12)


def test_tls_right_row_has_negative_distance():
    x = np.linspace(-0.5, 3.0, 40)
    d, phi = fit_line_tls(np.column_stack([x, np.full_like(x, -0.38)]))
    assert d == pytest.approx(-0.38, abs=1e-12)
    assert phi == pytest.approx(0.0, abs=1e-12)


def test_ransac_exact_line_and_fit_fields():
    p = RowDetectorParams()
    xy = line_points(0.35, -0.05, np.linspace(0, 4, 80))
    fit = fit_line_ransac(xy, p)
    assert fit is not None
    assert fit.d == pytest.approx(0.35, abs=1e-9)
    assert fit.phi == pytest.approx(-0.05, abs=1e-9)
    assert fit.inliers == 80 and fit.n_points == 80
    assert fit.rms < 1e-9
    assert fit.extent[0] == pytest.approx(0.0, abs=1e-9) and fit.extent[1] == pytest.approx(4.0, abs=1e-9)
    assert fit.lateral_at(2.0) == pytest.approx((0.35 + 2.0 * math.sin(-0.05)) / math.cos(-0.05))


def test_ransac_rejects_outliers():
    rng = np.random.default_rng(3)
    p = RowDetectorParams()
    inl = line_points(0.3, 0.08, np.linspace(0, 4, 100))
    # outliers at least 0.15 m away from the line (both sides), 40 % of the points
    s = rng.uniform(0, 4, 70)
    off = rng.choice([-1, 1], 70) * rng.uniform(0.15, 0.3, 70)
    outl = line_points(0.3, 0.08, s) + off[:, None] * np.array([-math.sin(0.08), math.cos(0.08)])
    xy = np.vstack([inl, outl])[rng.permutation(170)]
    fit = fit_line_ransac(xy, p)
    assert fit is not None
    assert fit.inliers == 100
    assert fit.d == pytest.approx(0.3, abs=1e-9)
    assert fit.phi == pytest.approx(0.08, abs=1e-9)
    # plain least squares on all points would be pulled off
    assert abs(fit_line_tls(xy)[0] - 0.3) > 1e-3 or abs(fit_line_tls(xy)[1] - 0.08) > 1e-3


def test_ransac_too_few_points_and_angle_limit():
    p = RowDetectorParams()
    assert fit_line_ransac(line_points(0.3, 0.0, np.linspace(0, 1, 5)), p) is None
    # a line across the corridor (phi = 80 deg) is outside max_row_angle_rad
    assert fit_line_ransac(line_points(0.3, math.radians(80), np.linspace(0, 1, 50)), p) is None
    # outside the deviation allowed from a reference direction
    xy = line_points(0.3, 0.5, np.linspace(0, 2, 50))
    assert fit_line_ransac(xy, p) is not None
    assert fit_line_ransac(xy, p, phi_ref=0.0) is None


def test_ransac_is_deterministic():
    rng = np.random.default_rng(0)
    xy = line_points(0.3, 0.02, np.linspace(0, 3, 200)) + rng.normal(0, 0.02, (200, 2))
    p = RowDetectorParams()
    a, b = fit_line_ransac(xy, p), fit_line_ransac(xy, p)
    assert (a.d, a.phi, a.inliers) == (b.d, b.phi, b.inliers)


def test_kmeans_1d_two_groups():
    u = np.concatenate([np.full(30, 0.1), np.full(50, 0.4)]) + np.linspace(-0.01, 0.01, 80)
    lab, cen, cnt = kmeans_1d(u, 2, 10)
    assert cen == pytest.approx([u[:30].mean(), u[30:].mean()], abs=1e-12)
    assert sorted(cnt.tolist()) == [30, 50]
    assert (lab[:30] == 0).all() and (lab[30:] == 1).all()
    lab1, cen1, cnt1 = kmeans_1d(u, 1, 5)
    assert cen1[0] == pytest.approx(u.mean()) and cnt1[0] == 80


def test_centerline_from_lines_hand_computed():
    off, ang, width = centerline_from_lines(0.3, 0.1, -0.4, 0.1)
    assert off == pytest.approx(-0.05) and ang == pytest.approx(0.1) and width == pytest.approx(0.7)
    # non-parallel: centerline points are equidistant from both lines
    dl, pl, dr, pr = 0.35, 0.06, -0.4, -0.02
    off, ang, width = centerline_from_lines(dl, pl, dr, pr)
    for s in (-1.0, 0.0, 2.0):
        q = line_points(off, ang, np.array([s]))[0]
        el = -q[0] * math.sin(pl) + q[1] * math.cos(pl) - dl
        er = -q[0] * math.sin(pr) + q[1] * math.cos(pr) - dr
        assert el == pytest.approx(-er, abs=1e-12)
    assert width == pytest.approx((dl - dr) / math.cos((pl - pr) / 2))


# ---------------------------------------------------------------- pipeline


def test_left_right_split_and_signs():
    xy = corridor_points(0.36, -0.40, 0.03)
    det = detect_rows_from_points(xy)
    assert det.left is not None and det.right is not None
    assert det.left.d == pytest.approx(0.36, abs=1e-9) and det.right.d == pytest.approx(-0.40, abs=1e-9)
    assert det.left.phi == pytest.approx(0.03, abs=1e-9) and det.right.phi == pytest.approx(0.03, abs=1e-9)
    assert det.centerline_offset == pytest.approx(-0.02, abs=1e-9)
    assert det.row_width == pytest.approx(0.76, abs=1e-9)
    assert det.confidence == pytest.approx(1.0)


def test_only_left_row():
    xy = line_points(0.38, 0.0, np.linspace(-0.3, 3.5, 150))
    det = detect_rows_from_points(xy)
    assert det.left is not None and det.right is None
    assert det.left.d == pytest.approx(0.38, abs=1e-9)
    # centerline = left row shifted right by half the assumed width
    assert det.centerline_offset == pytest.approx(0.0, abs=1e-9)
    assert det.row_width == pytest.approx(0.76)
    assert 0 < det.confidence <= 0.5


def test_adjacent_rows_and_corridor_weeds_are_ignored():
    xy = corridor_points(0.34, -0.34, 0.0, n=150)
    s = np.linspace(-0.3, 3.5, 150)
    neighbours = np.vstack([line_points(1.10, 0.0, s), line_points(-1.10, 0.0, s)])
    rng = np.random.default_rng(1)
    weeds = np.column_stack([rng.uniform(0.5, 3.0, 20), rng.uniform(-0.08, 0.08, 20)])
    det = detect_rows_from_points(np.vstack([xy, neighbours, weeds]))
    assert det.left.d == pytest.approx(0.34, abs=1e-9)
    assert det.right.d == pytest.approx(-0.34, abs=1e-9)


def test_synthetic_paddy_scan_accuracy_and_confidence():
    rng = np.random.default_rng(5)
    for _ in range(10):
        r, amin, inc, truth = synth_paddy_scan(rng)
        det = detect_rows(r, amin, inc)
        assert det.confidence > 0.9
        assert det.centerline_offset == pytest.approx(truth["centerline_offset"], abs=0.03)
        assert det.centerline_angle == pytest.approx(truth["centerline_angle"], abs=math.radians(1.5))
        assert det.left.d == pytest.approx(truth["left_d"], abs=0.03)
        assert det.right.d == pytest.approx(truth["right_d"], abs=0.03)
        assert det.n_invalid_beams > 0  # inf (no return) and NaN dropouts are counted


def test_large_heading_found_without_prior_and_with_prior():
    # 30 deg heading error, vehicle 0.15 m left of the centre
    phi, e = math.radians(-30), 0.15
    xy = corridor_points(0.34 - e, -0.34 - e, phi, s0=-0.2, s1=3.0)
    det = detect_rows_from_points(xy, RowDetectorParams(max_forward_m=3.0))
    assert det.left.phi == pytest.approx(phi, abs=1e-9) and det.right.phi == pytest.approx(phi, abs=1e-9)
    assert det.centerline_offset == pytest.approx(-e, abs=1e-9)
    assert not det.used_prior
    prior = RowPrior((0.2, phi + 0.05), (-0.5, phi - 0.05))
    det2 = detect_rows_from_points(xy, RowDetectorParams(max_forward_m=3.0), prior=prior)
    assert det2.used_prior and det2.left.d == pytest.approx(det.left.d, abs=1e-9)
    det3 = detect_rows_from_points(xy, RowDetectorParams(max_forward_m=3.0), prior=det)
    assert det3.used_prior and det3.right.d == pytest.approx(det.right.d, abs=1e-9)


def test_wrong_prior_falls_back_to_prior_free():
    xy = corridor_points(0.38, -0.38, 0.0)
    wrong = RowPrior((1.14, 0.0), (0.38, 0.0))  # one row spacing to the left: the left band is empty
    det = detect_rows_from_points(xy, prior=wrong)
    assert not det.used_prior
    assert det.left.d == pytest.approx(0.38, abs=1e-9) and det.right.d == pytest.approx(-0.38, abs=1e-9)
    stuck = detect_rows_from_points(xy, RowDetectorParams(prior_fallback=False), prior=wrong)
    assert stuck.used_prior and stuck.left is None
    assert stuck.right.d == pytest.approx(0.38, abs=1e-9)  # the real left row, taken for the right one


def test_estimate_corridor_finds_direction_and_rows():
    phi = 0.2
    xy = corridor_points(0.30, -0.45, phi, n=200)
    theta, dl, dr = estimate_corridor(xy, RowDetectorParams())
    assert theta == pytest.approx(phi, abs=0.03)
    assert dl == pytest.approx(0.30, abs=0.05) and dr == pytest.approx(-0.45, abs=0.05)


# ---------------------------------------------------------------- confidence


def _fit(inliers: int, phi: float = 0.0, d: float = 0.38) -> LineFit:
    return LineFit(d=d, phi=phi, inliers=inliers, rms=0.01, n_points=inliers)


def test_confidence_definition():
    p = RowDetectorParams()
    assert row_confidence(None, None, 0.0, p) == 0.0
    assert row_confidence(_fit(100), _fit(100, d=-0.38), 0.76, p) == pytest.approx(1.0)
    assert row_confidence(_fit(100), None, 0.76, p) == pytest.approx(0.5)
    assert row_confidence(None, _fit(20), 0.76, p) == pytest.approx(0.25)
    # support: sqrt(q_l q_r) with q = inliers / full_support_inliers (40)
    assert row_confidence(_fit(10), _fit(40), 0.76, p) == pytest.approx(math.sqrt(0.25))
    # width ramp: no penalty within 0.15 m, 0 at 0.30 m
    assert row_confidence(_fit(40), _fit(40), 0.76 + 0.15, p) == pytest.approx(1.0)
    assert row_confidence(_fit(40), _fit(40), 0.76 + 0.225, p) == pytest.approx(0.5)
    assert row_confidence(_fit(40), _fit(40), 0.76 + 0.4, p) == 0.0
    # angle ramp: 0.05 rad free, 0 at 0.10 rad
    assert row_confidence(_fit(40, 0.075), _fit(40, 0.0), 0.76, p) == pytest.approx(0.5)


def test_confidence_scan_behaviour():
    rng = np.random.default_rng(11)
    field = make_paddy_field(rng)
    r, amin, inc = cast_scan(field, 0.0, 0.02, 0.01, rng)
    both = detect_rows(r, amin, inc)
    assert both.confidence > 0.9
    a = amin + inc * np.arange(r.size)
    r_one = r.copy()
    r_one[np.sin(a) * np.nan_to_num(r, posinf=0) < 0] = np.inf  # blank the right half of the returns
    one = detect_rows(r_one, amin, inc)
    assert one.right is None and one.left is not None
    assert 0 < one.confidence <= 0.5 < both.confidence
    empty = detect_rows(np.full_like(r, np.inf), amin, inc)
    assert empty.confidence == 0.0 and empty.left is None and empty.right is None


# ---------------------------------------------------------------- bad input


def test_bad_beams_dropped_and_counted():
    r = np.array([1.0, np.nan, np.inf, -np.inf, -1.0, 0.0, 0.01, 50.0, 2.0])
    xy, n_bad = scan_to_points(r, 0.0, 0.1, range_min=0.05, range_max=30.0)
    # valid: 1.0 and 2.0
    assert xy.shape == (2, 2) and n_bad == 7
    assert xy[0] == pytest.approx([1.0, 0.0])
    assert xy[1] == pytest.approx([2.0 * math.cos(0.8), 2.0 * math.sin(0.8)])


def test_scan_with_garbage_beams_still_detects_rows():
    rng = np.random.default_rng(2)
    r, amin, inc, truth = synth_paddy_scan(rng)
    r = r.copy()
    idx = rng.choice(r.size, 200, replace=False)
    r[idx[:50]] = np.nan
    r[idx[50:100]] = -3.0
    r[idx[100:150]] = np.inf
    r[idx[150:]] = 1e6
    det = detect_rows(r, amin, inc, range_max=8.0)
    assert det.n_invalid_beams >= 200
    assert det.confidence > 0.8
    assert det.centerline_offset == pytest.approx(truth["centerline_offset"], abs=0.03)


@pytest.mark.parametrize(
    "ranges",
    [np.array([]), np.full(1080, np.nan), np.full(1080, np.inf), np.full(1080, -1.0), np.zeros(1080)],
    ids=["empty", "nan", "inf", "negative", "zero"],
)
def test_garbage_scan_gives_empty_detection_with_warning(ranges, caplog):
    with caplog.at_level(logging.WARNING, logger="agrinav.navigation.rows"):
        det = detect_rows(ranges, -2.35, 0.0044)
    assert isinstance(det, RowDetection)
    assert det.left is None and det.right is None and det.confidence == 0.0
    assert det.n_invalid_beams == ranges.size
    assert any("no rows detected" in rec.message for rec in caplog.records)


def test_non_numeric_and_bad_angles(caplog):
    with caplog.at_level(logging.WARNING, logger="agrinav.navigation.rows"):
        assert detect_rows(["a", "b"], 0.0, 0.1).confidence == 0.0
        assert detect_rows(np.ones(10), math.nan, 0.1).n_invalid_beams == 10
        assert detect_rows_from_points(np.ones((5, 1))).confidence == 0.0
        assert detect_rows_from_points([]).confidence == 0.0
        assert detect_rows_from_points(np.full((20, 2), np.nan)).n_invalid_beams == 20
    assert len(caplog.records) >= 5


def test_bad_prior_is_ignored():
    xy = corridor_points(0.36, -0.40, 0.0)
    det = detect_rows_from_points(xy, prior=RowPrior((math.nan, 0.0), (0.1, math.inf)))
    assert not det.used_prior
    assert det.left.d == pytest.approx(0.36, abs=1e-9)


def test_laserscan_entry_and_mismatched_angle_max(caplog):
    xy = corridor_points(0.36, -0.40, 0.0, n=400)
    ranges, amin, inc = to_scan(xy)
    good = LaserScan(header=Header(1.0, "laser"), angle_min=amin, angle_max=amin + inc * (ranges.size - 1),
                     angle_increment=inc, range_min=0.05, range_max=8.0, ranges=ranges)
    det = detect_rows_from_scan(good)
    assert det.left.d == pytest.approx(0.36, abs=0.01) and det.right.d == pytest.approx(-0.40, abs=0.01)
    bad = replace(good, angle_max=amin + inc * (ranges.size + 50))
    with caplog.at_level(logging.WARNING, logger="agrinav.navigation.rows"):
        det2 = detect_rows_from_scan(bad)
    assert any("does not match" in rec.message for rec in caplog.records)
    assert det2.left.d == pytest.approx(det.left.d)
    unset = replace(good, range_max=0.0)  # unset range_max: no upper limit
    assert detect_rows_from_scan(unset).left is not None
    assert detect_rows_from_scan(object()).confidence == 0.0


def test_params_validate():
    validate(RowDetectorParams())
    for kw, key in [
        ({"expected_row_spacing_m": 0.0}, "expected_row_spacing_m"),
        ({"ransac_iterations": 0}, "ransac_iterations"),
        ({"min_forward_m": 5.0}, "max_forward_m"),
        ({"max_row_angle_rad": 2.0}, "max_row_angle_rad"),
        ({"min_inliers": 1}, "min_inliers"),
    ]:
        with pytest.raises(ConfigError) as e:
            validate(RowDetectorParams(**kw))
        assert e.value.key == key


# ---------------------------------------------------------------- properties


@settings(max_examples=40, deadline=None)
@given(
    theta=st.floats(-0.3, 0.3),
    tx=st.floats(-1.0, 1.0),
    ty=st.floats(-0.1, 0.1),
)
def test_rigid_motion_changes_lines_consistently(theta, tx, ty):
    """Moving the points by a rigid motion moves the fitted lines by the same motion."""
    dl, dr, phi = 0.34, -0.38, 0.02
    xy = corridor_points(dl, dr, phi, n=100, s0=0.0, s1=3.0)
    c, s = math.cos(theta), math.sin(theta)
    moved = xy @ np.array([[c, s], [-s, c]]) + np.array([tx, ty])  # rotate by theta, then translate
    p = RowDetectorParams(min_forward_m=-5.0, max_forward_m=10.0)
    det = detect_rows_from_points(moved, p)
    phi_new = phi + theta
    n = np.array([-math.sin(phi_new), math.cos(phi_new)])
    shift = float(n @ np.array([tx, ty]))
    assert det.left is not None and det.right is not None
    assert det.left.phi == pytest.approx(phi_new, abs=1e-9)
    assert det.right.phi == pytest.approx(phi_new, abs=1e-9)
    assert det.left.d == pytest.approx(dl + shift, abs=1e-9)
    assert det.right.d == pytest.approx(dr + shift, abs=1e-9)
    assert det.row_width == pytest.approx(dl - dr, abs=1e-9)


@settings(max_examples=40, deadline=None)
@given(d=st.floats(0.1, 0.6), phi=st.floats(-0.6, 0.6), noise=st.floats(0.0, 0.02), seed=st.integers(0, 1000))
def test_fit_covariance_symmetric_positive_definite(d, phi, noise, seed):
    rng = np.random.default_rng(seed)
    xy = line_points(d, phi, np.linspace(0, 3, 60)) + rng.normal(0, noise, (60, 2))
    fit = fit_line_ransac(xy, RowDetectorParams())
    assert fit is not None
    c = fit.covariance
    assert np.allclose(c, c.T)
    assert np.all(np.linalg.eigvalsh(c) > 0)
    assert fit.d == pytest.approx(d, abs=0.05) and fit.phi == pytest.approx(phi, abs=0.05)


@settings(max_examples=30, deadline=None)
@given(r=st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.just(1.0)), max_size=300))
def test_arbitrary_ranges_never_raise(r):
    det = detect_rows(np.array(r, dtype=float), -2.3, 0.004)
    assert 0.0 <= det.confidence <= 1.0
    assert det.n_invalid_beams <= len(r)


# ---------------------------------------------------------------- real data


def test_terrasentia_real_frames():
    path = real_data("terrasentia_rows/field1.jsonl", "the real TerraSentia frames test")
    from agrinav.bench.rows import eval_terrasentia

    res = eval_terrasentia(path)
    assert res["frames"] == 163
    assert res["detection_rate"] >= 0.95
    assert res["correct_rate"] >= 0.75  # line within 0.10 m of the label at 0.5 m ahead
    assert res["offset_error_m"]["median"] <= 0.06
    assert res["angle_error_deg"]["median"] <= 5.0


def test_paddy_truth_matches_generator_geometry():
    p = PaddyScanParams(hill_jitter_m=0.0, hill_radius_sigma_m=0.0, missing_hill_fraction=0.0, weeds_max=0,
                        range_sigma_m=0.0, dropout_fraction=0.0)
    rng = np.random.default_rng(0)
    field = make_paddy_field(rng, p)
    r, amin, inc = cast_scan(field, 0.0, 0.05, 0.0, rng, p)
    det = detect_rows(r, amin, inc)
    truth = paddy_truth(0.05, 0.0, p)
    assert det.centerline_offset == pytest.approx(truth["centerline_offset"], abs=0.005)
    # the scanner sees the corridor side of the hills: between the near faces and the hill centres
    assert truth["left_d"] - 0.005 <= det.left.d <= truth["left_d"] + p.hill_radius_m
    assert truth["right_d"] - p.hill_radius_m <= det.right.d <= truth["right_d"] + 0.005
