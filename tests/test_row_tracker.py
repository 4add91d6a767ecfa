"""Tests for agrinav.navigation.row_tracker (per-row 2-state EKF)."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agrinav.bench.rows import PaddyScanParams, cast_scan, make_paddy_field
from agrinav.config import ConfigError, validate
from agrinav.msgs import CropRowState, RowLine
from agrinav.navigation.row_tracker import RowEkf, RowTracker, RowTrackerParams
from agrinav.navigation.rows import LineFit, RowDetection, detect_rows, fit_line_tls


def line_points(d: float, phi: float, s: np.ndarray) -> np.ndarray:
    n = np.array([-math.sin(phi), math.cos(phi)])
    t = np.array([math.cos(phi), math.sin(phi)])
    return d * n[None, :] + s[:, None] * t[None, :]


def to_new_frame(xy: np.ndarray, dx: float, dy: float, dpsi: float) -> np.ndarray:
    """Old-body-frame points seen from the new body frame after moving (dx, dy) and turning dpsi."""
    c, s = math.cos(dpsi), math.sin(dpsi)
    q = xy - np.array([dx, dy])
    return np.column_stack([c * q[:, 0] + s * q[:, 1], -s * q[:, 0] + c * q[:, 1]])


def ekf_at(d: float, phi: float, P=None, t: float = 0.0, params=None) -> RowEkf:
    ekf = RowEkf(params)
    ekf.initialize((d, phi), np.diag([1e-3, 1e-3]) if P is None else P, t)
    return ekf


def fit(d: float, phi: float, inliers: int = 80) -> LineFit:
    return LineFit(d=d, phi=phi, inliers=inliers, rms=0.01, n_points=inliers, covariance=np.diag([1e-6, 1e-6]))


def det(left=None, right=None) -> RowDetection:
    return RowDetection(left=left, right=right, confidence=1.0 if (left and right) else 0.5,
                        row_width=(left.d - right.d) if (left and right) else 0.0,
                        support_left=min(1.0, left.inliers / 40) if left else 0.0,
                        support_right=min(1.0, right.inliers / 40) if right else 0.0)


# ---------------------------------------------------------------- prediction


def test_prediction_matches_spec_equations_hand_computed():
    ekf = ekf_at(0.38, 0.05)
    dx, dy, dpsi = 0.10, 0.02, 0.01
    assert ekf.predict(dx, dy, dpsi)
    d_exp = 0.38 - 0.02 * math.cos(0.05) + 0.10 * math.sin(0.05)
    assert ekf.x[0] == pytest.approx(d_exp, abs=1e-15)
    assert ekf.x[1] == pytest.approx(0.04, abs=1e-15)
    F = RowEkf.jacobian(np.array([0.38, 0.05]), dx, dy)
    assert F == pytest.approx(np.array([[1.0, 0.02 * math.sin(0.05) + 0.10 * math.cos(0.05)], [0.0, 1.0]]))


def test_jacobian_matches_finite_differences():
    x = np.array([-0.4, 0.2])
    dx, dy, dpsi = 0.3, -0.05, 0.02
    F = RowEkf.jacobian(x, dx, dy)
    h = 1e-7
    num = np.column_stack([
        (RowEkf.motion(x + h * e, dx, dy, dpsi) - RowEkf.motion(x - h * e, dx, dy, dpsi)) / (2 * h)
        for e in np.eye(2)
    ])
    assert F == pytest.approx(num, abs=1e-7)


@settings(max_examples=60, deadline=None)
@given(
    d=st.floats(-0.8, 0.8),
    phi=st.floats(-0.5, 0.5),
    dx=st.floats(-0.5, 0.5),
    dy=st.floats(-0.2, 0.2),
    dpsi=st.floats(-0.3, 0.3),
)
def test_prediction_is_exact_geometry_for_left_and_right_rows(d, phi, dx, dy, dpsi):
    """Moving the frame and refitting the row gives exactly the spec's predicted (d, phi)."""
    xy = line_points(d, phi, np.linspace(-1.0, 3.0, 20))
    d_new, phi_new = fit_line_tls(to_new_frame(xy, dx, dy, dpsi))
    pred = RowEkf.motion(np.array([d, phi]), dx, dy, dpsi)
    assert pred[0] == pytest.approx(d_new, abs=1e-9)
    assert pred[1] == pytest.approx(phi_new, abs=1e-9)


def test_prediction_grows_covariance_with_motion():
    ekf = ekf_at(0.38, 0.0)
    P0 = ekf.P.copy()
    ekf.predict(0.0, 0.0, 0.0)
    assert ekf.P == pytest.approx(P0)  # standing still adds nothing
    F = RowEkf.jacobian(ekf.x, 0.5, 0.0)
    ekf.predict(0.5, 0.0, 0.05)
    # P' = F P F^T + Q with Q positive semi-definite and growing with the distance travelled
    Q = ekf.P - F @ P0 @ F.T
    assert np.all(np.linalg.eigvalsh(Q) >= -1e-15) and np.trace(Q) > 0
    assert np.trace(ekf.P) > np.trace(P0)


def test_predict_before_init_is_a_no_op():
    ekf = RowEkf()
    assert ekf.predict(0.1, 0.0, 0.0)
    assert not ekf.initialized and ekf.lost


# ---------------------------------------------------------------- update


def test_update_reduces_covariance_and_moves_toward_measurement():
    ekf = ekf_at(0.38, 0.0, P=np.diag([0.01, 0.004]))
    P0 = ekf.P.copy()
    R = np.diag([0.0009, 0.0004])
    assert ekf.update((0.40, 0.02), 0.1, R=R)
    assert np.all(np.linalg.eigvalsh(P0 - ekf.P) > 0)  # strictly smaller in the Loewner order
    assert 0.38 < ekf.x[0] < 0.40 and 0.0 < ekf.x[1] < 0.02
    # Joseph form equals the textbook (I - K) P for the optimal gain
    K = P0 @ np.linalg.inv(P0 + R)
    assert ekf.P == pytest.approx((np.eye(2) - K) @ P0, abs=1e-15)
    assert ekf.x == pytest.approx(np.array([0.38, 0.0]) + K @ (np.array([0.40, 0.02]) - [0.38, 0.0]))


def test_gating_rejects_outlier_then_reinitialises():
    p = RowTrackerParams(max_gated_rejections=3)
    ekf = ekf_at(0.38, 0.0, P=np.diag([1e-4, 1e-4]), params=p)
    x0, P0 = ekf.x.copy(), ekf.P.copy()
    assert not ekf.update((1.14, 0.0), 0.1)  # the neighbouring row: gated out
    assert ekf.x == pytest.approx(x0) and ekf.P == pytest.approx(P0)
    assert not ekf.update((1.14, 0.0), 0.2)
    assert ekf.update((1.14, 0.0), 0.3)  # third consecutive: re-initialised
    assert ekf.x == pytest.approx([1.14, 0.0])


def test_lost_after_max_prediction_and_reinit():
    trk = RowTracker(RowTrackerParams(max_prediction_s=1.0))
    assert trk.lost
    trk.update(det(fit(0.34, 0.0), fit(-0.34, 0.0)), 0.0)
    assert not trk.lost and trk.left.tracked and trk.right.tracked
    for t in (0.25, 0.5, 0.75, 1.0):  # occlusion: prediction-only
        trk.predict(0.1, 0.0, 0.0)
        trk.update(det(), t)
        assert trk.left.tracked and trk.right.tracked
    line = trk.left_line()
    assert line.tracked and not line.detected and line.time_since_measurement == pytest.approx(1.0)
    trk.predict(0.1, 0.0, 0.0)
    trk.update(det(), 1.05)
    assert not trk.left.tracked and not trk.right.tracked and trk.lost
    assert trk.crop_row_state().lost and trk.crop_row_state().confidence == 0.0
    # a far-off measurement after loss re-initialises without gating
    trk.update(det(fit(0.2, 0.1), None), 1.1)
    assert trk.left.tracked and trk.left.x == pytest.approx([0.2, 0.1])
    assert not trk.right.tracked and not trk.lost


def test_prediction_only_through_occlusion_follows_motion():
    trk = RowTracker()
    trk.update(det(fit(0.34, 0.0), fit(-0.34, 0.0)), 0.0)
    # drive 0.3 m forward while turning left 0.05 rad, in 3 steps, no measurements
    for k in range(3):
        trk.predict(0.1, 0.0, 0.05 / 3)
        trk.update(det(), 0.1 * (k + 1))
    expected = np.array([0.34, 0.0])
    for _ in range(3):
        expected = RowEkf.motion(expected, 0.1, 0.0, 0.05 / 3)
    assert trk.left.x == pytest.approx(expected)
    assert trk.left.x[1] == pytest.approx(-0.05)


# ---------------------------------------------------------------- bad input


def test_nan_odometry_rejected_state_unchanged(caplog):
    trk = RowTracker()
    trk.update(det(fit(0.34, 0.0), fit(-0.34, 0.0)), 0.0)
    x0, P0 = trk.left.x.copy(), trk.left.P.copy()
    with caplog.at_level(logging.WARNING, logger="agrinav.navigation.row_tracker"):
        assert not trk.predict(math.nan, 0.0, 0.0)
        assert not trk.predict(0.1, math.inf, 0.0)
        assert not trk.predict(0.1, 0.0, "x")
        assert not trk.predict(50.0, 0.0, 0.0)  # implausible step
        assert not trk.left.predict(0.0, 0.0, 3.0)
    assert trk.left.x == pytest.approx(x0) and trk.left.P == pytest.approx(P0)
    assert len(caplog.records) >= 5


def test_backwards_and_nan_stamps_rejected(caplog):
    trk = RowTracker()
    trk.update(det(fit(0.34, 0.0), fit(-0.34, 0.0)), 1.0)
    x0 = trk.left.x.copy()
    with caplog.at_level(logging.WARNING, logger="agrinav.navigation.row_tracker"):
        assert trk.update(det(fit(0.30, 0.0), fit(-0.38, 0.0)), 0.5) == (False, False)
        assert trk.update(det(fit(0.30, 0.0), fit(-0.38, 0.0)), math.nan) == (False, False)
        assert not trk.left.update((0.3, 0.0), 0.2)
    assert trk.left.x == pytest.approx(x0)
    assert trk.t_now == 1.0
    assert len(caplog.records) >= 3


def test_nan_line_rejected():
    ekf = ekf_at(0.34, 0.0)
    x0 = ekf.x.copy()
    assert not ekf.update((math.nan, 0.0), 0.1)
    assert not ekf.update((0.3, math.inf), 0.1)
    assert not ekf.update((0.3, 0.0), 0.1, R=np.full((2, 2), np.nan))
    assert not ekf.update((0.3,), 0.1)
    assert ekf.x == pytest.approx(x0)


def test_params_validate():
    validate(RowTrackerParams())
    with pytest.raises(ConfigError) as e:
        validate(RowTrackerParams(max_prediction_s=0.0))
    assert e.value.key == "max_prediction_s"
    with pytest.raises(ConfigError) as e:
        validate(RowTrackerParams(measurement_sigma_d_m=-1.0))
    assert e.value.key == "measurement_sigma_d_m"


# ---------------------------------------------------------------- properties


@settings(max_examples=40, deadline=None)
@given(
    steps=st.lists(
        st.tuples(
            st.floats(0.0, 0.3), st.floats(-0.05, 0.05), st.floats(-0.1, 0.1),  # odometry
            st.booleans(), st.floats(-0.05, 0.05), st.floats(-0.05, 0.05),  # measured?, noise d, phi
        ),
        min_size=1,
        max_size=40,
    )
)
def test_covariance_stays_symmetric_positive_definite(steps):
    ekf = ekf_at(0.34, 0.0, P=np.diag([0.01, 0.01]))
    t = 0.0
    for dx, dy, dpsi, measured, nd, nphi in steps:
        ekf.predict(dx, dy, dpsi)
        t += 0.05
        if measured:
            ekf.update((ekf.x[0] + nd, ekf.x[1] + nphi), t, line=fit(ekf.x[0] + nd, ekf.x[1] + nphi))
        else:
            ekf.advance_time(t)
        assert np.allclose(ekf.P, ekf.P.T, atol=0)
        assert np.all(np.linalg.eigvalsh(ekf.P) > 0)
        assert np.isfinite(ekf.x).all()


# ---------------------------------------------------------------- outputs and closed loop


def test_row_line_and_crop_row_state_outputs():
    trk = RowTracker()
    trk.update(det(fit(0.34, 0.01, 90), fit(-0.40, 0.01, 70)), 2.0)
    left = trk.left_line()
    assert isinstance(left, RowLine)
    assert left.distance == pytest.approx(0.34) and left.angle == pytest.approx(0.01)
    assert left.detected and left.tracked and left.inliers == 90 and left.time_since_measurement == 0.0
    assert left.covariance.shape == (4,) and left.covariance[1] == left.covariance[2]
    state = trk.crop_row_state()
    assert isinstance(state, CropRowState)
    assert state.header.stamp == 2.0 and state.header.frame_id == "base_link"
    assert state.centerline_offset == pytest.approx(-0.03) and state.row_width == pytest.approx(0.74)
    assert state.right.inliers == 70 and not state.lost and state.confidence == 1.0
    prior = trk.prior()
    assert prior.left == pytest.approx((0.34, 0.01)) and prior.row_width == pytest.approx(0.74)


def test_tracker_with_detector_on_a_simulated_drive():
    """Detector + tracker over a 6 m drive with a weaving heading and a 0.6 s LiDAR blackout."""
    sp = PaddyScanParams()
    rng = np.random.default_rng(7)
    field = make_paddy_field(rng, sp, x_min=-10.0, x_max=20.0)
    trk = RowTracker()
    dt, v = 0.1, 0.33 * 3  # 1 m/s, 10 Hz scans
    x, e, psi = 0.0, 0.05, 0.0
    errs = []
    for k in range(60):
        t = k * dt
        psi_new = 0.05 * math.sin(0.8 * t)
        dpsi = psi_new - psi
        if k > 0:
            # body-frame increment of a unicycle step
            dX, dY = v * dt * math.cos(dpsi / 2), v * dt * math.sin(dpsi / 2)
            trk.predict(dX, dY, dpsi)
            c, s = math.cos(psi), math.sin(psi)
            x += c * dX - s * dY
            e += s * dX + c * dY
        psi = psi_new
        blackout = 20 <= k < 26
        if blackout:
            detection = RowDetection()
        else:
            r, amin, inc = cast_scan(field, x, e, psi, rng, sp)
            detection = detect_rows(r, amin, inc, prior=trk.prior())
        trk.update(detection, t)
        state = trk.crop_row_state(t)
        assert not state.lost
        errs.append(abs(state.centerline_offset - (-e)))
        if blackout:
            assert not state.left.detected and state.left.tracked
        else:
            assert state.confidence > 0.9
    assert max(errs) < 0.05
    assert float(np.median(errs)) < 0.01


def test_confidence_follows_the_predicted_rows_uncertainty():
    p = RowTrackerParams(max_prediction_s=1.0, confidence_sigma_m=0.05)
    trk = RowTracker(p)
    trk.update(det(fit(0.38, 0.0), fit(-0.38, 0.0)), 1.0)
    assert trk.confidence() == pytest.approx(1.0)
    # right row missed for a scan: predicted, still well known -> the corridor keeps its confidence
    trk.predict(0.03, 0.0, 0.0)
    trk.update(det(fit(0.38, 0.0), None), 1.1)
    assert trk.side_confidence("right") == pytest.approx(1.0)
    assert trk.confidence() == pytest.approx(1.0)
    # a row whose lateral std exceeds the tolerance loses confidence: ramp to 0 at twice it
    trk.right.P[0, 0] = 0.075**2
    assert trk.side_confidence("right") == pytest.approx(0.5)
    assert trk.confidence() == pytest.approx(math.sqrt(0.5))
    trk.update(RowDetection(), 2.2)  # past the prediction limit on both sides: lost, confidence 0
    assert trk.confidence() == 0.0 and trk.crop_row_state().lost


def test_one_row_lost_gives_a_one_sided_corridor():
    trk = RowTracker(RowTrackerParams(max_prediction_s=1.0))
    trk.update(det(fit(0.38, 0.0), fit(-0.38, 0.0)), 1.0)
    for k in range(1, 13):
        trk.update(det(fit(0.38, 0.0), None), 1.0 + 0.1 * k)
    assert trk.side_confidence("right") == 0.0 and not trk.lost
    assert trk.confidence() == pytest.approx(0.5)  # the detector's rating of a one-sided corridor


def test_gated_out_line_counts_as_missing_for_confidence():
    trk = RowTracker(RowTrackerParams(max_prediction_s=1.0))
    for k in range(5):
        trk.update(det(fit(0.38, 0.0), fit(-0.38, 0.0)), 1.0 + 0.1 * k)
    # a wildly wrong left line (e.g. fitted through a weed) is gated out by the row EKF:
    # the row is predicted instead, and the corridor keeps the confidence of its tracked lines
    ok_left, ok_right = trk.update(det(fit(0.05, 0.4), fit(-0.38, 0.0)), 1.5)
    assert not ok_left and ok_right
    assert trk.left.time_since_measurement == pytest.approx(0.1)
    assert trk.confidence() == pytest.approx(1.0)
    st = trk.crop_row_state()
    assert st.left.distance == pytest.approx(0.38, abs=0.01)  # not pulled towards the outlier
