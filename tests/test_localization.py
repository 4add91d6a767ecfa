"""CVTR EKF (agrinav.navigation.localization): model, numerics, gating, bad input, slip state."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agrinav.bench.ekf import (
    StreamParams,
    bench_ekf_vs_filterpy,
    bench_outage_drift,
    nees_statistics,
    run_bridge,
    synthetic_stream,
)
from agrinav.config import ConfigError
from agrinav.navigation.localization import (
    CvtrEkf,
    LocalizationParams,
    _propagate,
    cvtr_jacobian,
    cvtr_transition,
    gnss_noise,
    imu_noise,
    odom_noise,
    wrap_angle,
)

SIGMA_GNSS = 0.5 / 1.1774


def converged_filter(seconds: float = 20.0, seed: int = 0, **params) -> tuple[CvtrEkf, dict]:
    """A filter run on the synthetic stream (no outage) for ``seconds``; returns it and the stream."""
    stream = synthetic_stream(StreamParams(duration_s=seconds, outages=[]), seed)
    f = CvtrEkf(LocalizationParams(**params))
    for t, kind, v in stream["events"]:
        if kind == "imu":
            f.update_imu(t, v[0], v[1])
        elif kind == "odom":
            f.update_odom(t, v[0], v[1], v[2], [0.02**2, 0.02**2, 0.01**2])
        else:
            f.update_gnss(t, v[0], v[1])
    return f, stream


def frozen(f: CvtrEkf):
    return f.t, f.state.copy(), f.covariance.copy()


def assert_unchanged(f: CvtrEkf, before) -> None:
    t, x, P = before
    assert f.t == t
    np.testing.assert_array_equal(f.state, x)
    np.testing.assert_array_equal(f.covariance, P)


# ---------------------------------------------------------------- model


def test_predict_matches_hand_computed_cvtr_equations():
    x0 = [1.0, 2.0, 0.3, 0.5, 0.1, 0.2]
    P0 = np.diag([0.1, 0.2, 0.01, 0.04, 0.03, 0.02])
    lp = LocalizationParams(max_predict_step_s=1.0)
    f = CvtrEkf(lp, t0=0.0, x0=x0, P0=P0)
    dt = 0.1
    assert f.predict(dt)
    c, s = math.cos(0.3), math.sin(0.3)
    expected = [1.0 + (0.5 * c - 0.1 * s) * dt, 2.0 + (0.5 * s + 0.1 * c) * dt, 0.3 + 0.2 * dt, 0.5, 0.1, 0.2]
    np.testing.assert_allclose(f.state, expected, rtol=0, atol=1e-15)
    F = np.eye(6)
    F[0, 2], F[0, 3], F[0, 4] = -(0.5 * s + 0.1 * c) * dt, c * dt, -s * dt
    F[1, 2], F[1, 3], F[1, 4] = (0.5 * c - 0.1 * s) * dt, s * dt, c * dt
    F[2, 5] = dt
    Q = np.diag(lp.q_diag()) * dt
    np.testing.assert_allclose(f.covariance, F @ P0 @ F.T + Q, rtol=0, atol=1e-15)


def test_long_prediction_is_split_into_euler_steps():
    x0 = [0.0, 0.0, 0.0, 0.3, 0.0, 0.1]
    f = CvtrEkf(LocalizationParams(max_predict_step_s=0.1), t0=0.0, x0=x0)
    f.predict(1.0)
    ref = np.array(x0)
    for _ in range(10):
        ref = cvtr_transition(ref, 0.1)
    np.testing.assert_allclose(f.state, ref, atol=1e-12)


states6 = st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6)


@settings(max_examples=60, deadline=None)
@given(x=states6, k=st.floats(0.3, 1.4), dt=st.floats(0.001, 0.2), with_k=st.booleans())
def test_jacobian_matches_finite_differences(x, k, dt, with_k):
    x = np.array(x + [k] if with_k else x)
    F = cvtr_jacobian(x, dt)
    J = np.zeros_like(F)
    h = 1e-6
    for i in range(len(x)):
        d = np.zeros(len(x))
        d[i] = h
        a, b = cvtr_transition(x + d, dt), cvtr_transition(x - d, dt)
        diff = a - b
        diff[2] = wrap_angle(diff[2])
        J[:, i] = diff / (2 * h)
    np.testing.assert_allclose(J, F, atol=1e-7)


@settings(max_examples=40, deadline=None)
@given(x=states6, k=st.floats(0.3, 1.4), dt=st.floats(0.001, 0.2), seed=st.integers(0, 10_000), with_k=st.booleans())
def test_covariance_propagation_equals_dense_f_p_ft(x, k, dt, seed, with_k):
    n = 7 if with_k else 6
    xs = np.array(x + [k] if with_k else x)
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    P = A @ A.T
    q = rng.uniform(0, 1, n)
    out = np.array(_propagate(list(xs), P.tolist(), dt, list(q)))
    F = cvtr_jacobian(xs, dt)
    np.testing.assert_allclose(out, F @ P @ F.T + np.diag(q), atol=1e-12 * max(1.0, np.abs(P).max()))
    assert np.array_equal(out, out.T)


measurement = st.one_of(
    st.tuples(st.just("imu"), st.floats(-4, 4), st.floats(-1, 1), st.floats(1e-6, 1.0), st.floats(1e-6, 1.0)),
    st.tuples(st.just("odom"), st.floats(-2, 2), st.floats(-0.5, 0.5), st.floats(1e-6, 1.0), st.floats(1e-6, 1.0)),
    st.tuples(st.just("gnss"), st.floats(-50, 50), st.floats(-50, 50), st.floats(1e-4, 100.0), st.floats(1e-4, 100.0)),
)


@settings(max_examples=40, deadline=None)
@given(
    seq=st.lists(st.tuples(st.floats(0.0, 0.5), measurement), min_size=1, max_size=40),
    with_k=st.booleans(),
    corr=st.floats(-0.9, 0.9),
)
def test_covariance_stays_symmetric_psd_under_random_updates(seq, with_k, corr):
    f = CvtrEkf(LocalizationParams(estimate_odom_scale=with_k, gnss_gate_probability=0.999999), t0=0.0)
    t = 0.0
    for dt, (kind, a, b, ra, rb) in seq:
        t += dt
        off = corr * math.sqrt(ra * rb)
        R = [[ra, off], [off, rb]]
        if kind == "imu":
            f.update_imu(t, a, b, R)
        elif kind == "odom":
            f.update_odom(t, a, b, None, R)
        else:
            f.update_gnss(t, a, b, R)
        P = f.covariance
        assert np.array_equal(P, P.T)
        assert np.all(np.isfinite(P)) and np.all(np.isfinite(f.state))
        assert np.linalg.eigvalsh(P).min() >= -1e-9 * max(1.0, np.abs(P).max())
        assert -math.pi <= f.state[2] < math.pi


def test_angle_wrapping_across_pi():
    # heading just below +pi turning left crosses to -pi
    f = CvtrEkf(LocalizationParams(), t0=0.0, x0=[0, 0, math.pi - 0.01, 0.3, 0, 0.5])
    f.predict(0.1)
    assert f.state[2] == pytest.approx(-math.pi + 0.04, abs=1e-12)
    # a yaw measurement on the other side of the cut is a small innovation, not ~2 pi
    f = CvtrEkf(LocalizationParams(), t0=0.0, x0=[0, 0, math.pi - 0.01, 0, 0, 0], P0=np.diag([1, 1, 0.01, 1, 1, 1]))
    res = f.update_imu(0.0, -math.pi + 0.01, None, [1e-4, 1e-4])
    assert res.accepted
    assert res.innovation[0] == pytest.approx(0.02, abs=1e-12)
    psi = f.state[2]
    assert abs(wrap_angle(psi - math.pi)) < 0.02  # moved across the cut, towards the measurement


# ---------------------------------------------------------------- gating and bad input


def test_gnss_outlier_rejected_normal_fixes_accepted():
    f, stream = converged_filter(20.0)
    truth = stream["truth"]
    rng = np.random.default_rng(5)
    t = f.t
    accepted = 0
    R = np.eye(2) * SIGMA_GNSS**2
    for i in range(20):  # fixes at the current position estimate +- GNSS noise: a normal stream
        t += 0.001
        x, y = f.state[:2] + rng.normal(0, SIGMA_GNSS, 2)
        accepted += f.check_gnss(t, x, y, R).accepted
    assert accepted >= 19
    before = frozen(f)
    x, y = f.state[0] + 5.0, f.state[1]  # a 5 m multipath jump
    res = f.update_gnss(f.t, x, y, R)
    assert not res.accepted and res.mahalanobis2 > res.threshold
    assert res.threshold == pytest.approx(13.8155, abs=1e-3)  # chi2(0.999, 2 dof)
    assert_unchanged(f, before)
    last = max(t for t in truth)
    assert f.update_gnss(f.t, *truth[last][:2], R).accepted  # a true fix still goes in


def test_max_speed_plausibility_gate_on_fixes():
    lp = LocalizationParams(max_speed_mps=1.0, gnss_gate_probability=0.999999999)
    f = CvtrEkf(lp, t0=0.0)  # huge initial P: the chi-square gate alone lets anything in
    assert f.update_gnss(0.0, 0.0, 0.0).accepted
    f.set_q_scale(1e6)  # even with a wide-open gate
    res = f.update_gnss(1.0, 20.0, 0.0)
    assert not res.accepted and "implausible speed" in res.reason
    assert f.update_gnss(2.0, 0.5, 0.0).accepted


@pytest.mark.parametrize(
    "call, expect",
    [
        (lambda f, t: f.update_gnss(t, math.nan, 1.0), "non-finite"),
        (lambda f, t: f.update_gnss(t, math.inf, 1.0), "non-finite"),
        (lambda f, t: f.update_gnss(t, 1.0, 1.0, [[-1.0, 0.0], [0.0, 0.2]]), "absurd variance"),
        (lambda f, t: f.update_gnss(t, 1.0, 1.0, [[math.nan, 0.0], [0.0, 0.2]]), "NaN/inf"),
        (lambda f, t: f.update_gnss(t, 1.0, 1.0, [[2e6, 0.0], [0.0, 0.2]]), "absurd variance"),
        (lambda f, t: f.update_gnss(t, 1.0, 1.0, [[1.0, 2.0], [2.0, 1.0]]), "not positive definite"),
        (lambda f, t: f.update_gnss(t, 1.0, 1.0, [[1.0, 0.0]]), "not a 2x2"),
        (lambda f, t: f.update_imu(t, math.nan, 0.0), "non-finite"),
        (lambda f, t: f.update_imu(t, 0.0, 0.0, [0.0001, -1.0]), "absurd variance"),
        (lambda f, t: f.update_odom(t, math.inf, 0.0), "non-finite"),
        (lambda f, t: f.update_odom(t, None, 0.0), "non-finite"),
        (lambda f, t: f.update_odom(t, 50.0, 0.0), "above max_speed"),
        (lambda f, t: f.update_odom(math.nan, 0.3, 0.0), "non-finite stamp"),
        (lambda f, t: f.update_imu(t - 0.5, 0.0, 0.0), "older than the filter time"),
        (lambda f, t: f.predict(t - 0.5), "older than the filter time"),
        (lambda f, t: f.update_gnss(t - 2.0, 1.0, 1.0), "older than the filter time"),
    ],
)
def test_bad_input_is_rejected_logged_and_changes_nothing(call, expect, caplog):
    f, _ = converged_filter(5.0)
    before = frozen(f)
    with caplog.at_level(logging.INFO, logger="agrinav.navigation.localization"):
        res = call(f, f.t)
    accepted = res if isinstance(res, bool) else res.accepted
    assert not accepted
    assert expect in caplog.text
    assert_unchanged(f, before)


def test_missing_covariance_uses_defaults():
    lp = LocalizationParams()
    a = CvtrEkf(lp, t0=0.0)
    b = CvtrEkf(lp, t0=0.0)
    c = CvtrEkf(lp, t0=0.0)
    a.update_gnss(0.1, 1.0, 2.0, None)
    b.update_gnss(0.1, 1.0, 2.0, np.zeros((2, 2)))  # all zeros = "not provided"
    c.update_gnss(0.1, 1.0, 2.0, [[lp.gnss_std_m**2, 0], [0, lp.gnss_std_m**2]])
    np.testing.assert_array_equal(a.covariance, b.covariance)
    np.testing.assert_allclose(a.covariance, c.covariance, atol=1e-15)
    # message helpers: -1 sentinel / UNKNOWN type -> defaults; a present covariance passes through
    assert imu_noise(lp, [-1.0] + [0.0] * 8, np.diag([1, 1, 4e-6]).ravel()) == [[1e-4, 0.0], [0.0, 4e-6]]
    assert gnss_noise(lp, np.zeros(9), 2) == [[lp.gnss_std_m**2, 0.0], [0.0, lp.gnss_std_m**2]]
    assert gnss_noise(lp, np.diag([0.3, 0.4, 1.0]).ravel(), 0)[0][0] == pytest.approx(lp.gnss_std_m**2)
    assert gnss_noise(lp, np.diag([0.3, 0.4, 1.0]).ravel(), 2) == [[0.3, 0.0], [0.0, 0.4]]
    tw = np.diag([4e-4, 4e-4, 1e6, 1e6, 1e6, 1e-4]).ravel()
    np.testing.assert_allclose(odom_noise(lp, tw, True), np.diag([4e-4, 4e-4, 1e-4]))


def test_q_scale_multiplies_the_process_noise():
    lp = LocalizationParams()
    P0 = np.diag([1.0, 1.0, 0.1, 0.1, 0.1, 0.1]) * 1e-3
    a = CvtrEkf(lp, t0=0.0, P0=P0)
    b = CvtrEkf(lp, t0=0.0, P0=P0)
    b.set_q_scale(3.0)
    a.predict(0.05)
    b.predict(0.05)
    q = np.array(lp.q_diag()) * 0.05
    np.testing.assert_allclose(np.diag(b.covariance) - np.diag(a.covariance), 2.0 * q, rtol=1e-6)
    F = cvtr_jacobian(a.state, 0.05)  # the state did not move (zero velocity): F at x0
    np.testing.assert_allclose(a.covariance, F @ P0 @ F.T + np.diag(q), atol=1e-15)


def test_params_validate():
    with pytest.raises(ConfigError) as e:
        LocalizationParams(gnss_gate_probability=1.5).validate()
    assert e.value.key == "gnss_gate_probability"
    with pytest.raises(ConfigError):
        CvtrEkf(LocalizationParams(q_position=-1.0))


def test_health_reasons():
    f, _ = converged_filter(10.0)
    h = f.health()
    assert h.converged and h.reasons == ()
    t = f.t + 5.0
    f.predict(t)
    h = f.health()
    assert not h.converged
    gnss = [r for r in h.reasons if r.startswith("no GNSS for ")]
    assert gnss and float(gnss[0].split()[3]) == pytest.approx(t - f.last_gnss_t, abs=0.05)
    assert any(r.startswith("no IMU for") for r in h.reasons)
    g = CvtrEkf(LocalizationParams(), t0=0.0)
    g.predict(0.1)
    reasons = g.health().reasons
    assert any("no GNSS fix" in r for r in reasons) and any("covariance too large" in r for r in reasons)


def test_lag_buffer_fuses_a_late_measurement_as_if_in_order():
    stream = synthetic_stream(StreamParams(duration_s=6.0, outages=[]), 3)
    ev = stream["events"]
    # move each fix 0.1 s later in the delivery order (stamp unchanged): latency
    delivered = sorted(ev, key=lambda e: e[0] + (0.1 if e[1] == "gnss" else 0.0))
    assert delivered != ev

    def run(events, lag):
        f = CvtrEkf(LocalizationParams(lag_buffer_s=lag))
        for t, kind, v in events:
            if kind == "imu":
                f.update_imu(t, v[0], v[1])
            elif kind == "odom":
                f.update_odom(t, v[0], v[1])
            else:
                f.update_gnss(t, v[0], v[1])
        return f

    ref = run(ev, 0.0)
    late = run(delivered, 0.5)
    np.testing.assert_allclose(late.state, ref.state, atol=1e-12)
    np.testing.assert_allclose(late.covariance, ref.covariance, atol=1e-12)
    assert late.accepted["gnss"] == ref.accepted["gnss"]
    dropped = run(delivered, 0.0)  # without a lag buffer the late fixes are rejected
    assert dropped.rejected["stamp"] > 0 and dropped.accepted["gnss"] < ref.accepted["gnss"]


# ---------------------------------------------------------------- slip state and drift


def test_odometry_scale_converges_under_20_percent_slip_straight_drive():
    sp = StreamParams(duration_s=60.0, outages=[], wheel_slip=0.2, yaw_rate_amp_rps=0.0)
    ks, stds = [], []
    for seed in range(4):
        run = run_bridge(synthetic_stream(sp, seed), LocalizationParams(estimate_odom_scale=True))
        ks.append(run["bridge"].ekf.odom_scale)
        stds.append(math.sqrt(run["cov"][-1, 6, 6]))
        v_ground = run["bridge"].ekf.ground_twist()[0][0]
        assert v_ground == pytest.approx(0.3, abs=0.04)
    ks = np.array(ks)
    assert np.all(np.abs(ks - 0.8) < 0.04)  # 1 - s
    assert np.all(np.abs(ks - 0.8) < 3.5 * np.array(stds))  # and the filter knows how well


def test_slip_state_bounds_outage_drift_where_the_6_state_model_drifts():
    with_k = bench_outage_drift(n_seeds=6, outage=(40.0, 60.0), wheel_slip=0.2, estimate_odom_scale=True)
    without = bench_outage_drift(n_seeds=3, outage=(40.0, 60.0), wheel_slip=0.2, estimate_odom_scale=False)
    assert with_k["median_m"] <= 0.3
    assert without["median_m"] > 1.0  # 25 % too fast wheels over 20 s at 0.3 m/s


def test_outage_drift_median_within_budget():
    res = bench_outage_drift(n_seeds=8)  # spec setup: fixes until 15 s, outage 15-35 s, 0.3 m/s
    assert res["median_m"] <= 0.2


# ---------------------------------------------------------------- benchmark helpers


def test_filterpy_reference_agrees():
    res = bench_ekf_vs_filterpy(n_steps=1500, repeats=1)
    assert res["agree_1e-9"], res
    assert res["max_abs_state_diff"] <= 1e-9


def test_nees_statistics_of_a_consistent_gaussian():
    rng = np.random.default_rng(0)
    n_runs, T = 50, 200
    A = np.array([[0.5, 0.1, 0.0], [0.1, 0.3, 0.05], [0.0, 0.05, 0.02]])
    P = A @ A.T
    L = np.linalg.cholesky(P)
    truth = rng.normal(size=(n_runs, T, 3))
    est = truth + (L @ rng.normal(size=(n_runs, T, 3, 1)))[..., 0]
    cov = np.broadcast_to(P, (n_runs, T, 3, 3))
    res = nees_statistics(est, cov, truth)
    assert res["time_average"] == pytest.approx(3.0, abs=0.1)
    assert res["fraction_in_band"] >= 0.85
    from scipy.stats import chi2

    assert res["band"][0] == pytest.approx(chi2.ppf(0.025, 150) / 50)
    over = nees_statistics(est, cov / 4.0, truth)  # overconfident filter
    assert over["fraction_above"] > 0.9
