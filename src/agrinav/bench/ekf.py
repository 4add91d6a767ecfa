"""Benchmarks and statistics for the global localization EKF (numbers quoted in docs/LOCALIZATION.md).

* :func:`synthetic_stream` - a self-contained synthetic drive (unicycle truth, IMU 50 Hz, odometry
  20 Hz, GNSS 1 Hz with outages and wheel slip). It does not use :mod:`agrinav.sim`.
* :func:`bench_ekf_vs_filterpy` - the same 6-state CVTR model and stream through our
  :class:`CvtrEkf` and through ``filterpy.kalman.ExtendedKalmanFilter``: agreement and speed.
* :func:`nees_statistics` - NEES of (x, y[, psi]) over Monte-Carlo runs and its chi-square band.
* :func:`bench_outage_drift` / :func:`bench_consistency` - drift at the end of a GNSS outage and
  filter consistency over seeds, through the outage bridge.

Run all: ``python -m agrinav.bench.ekf``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2

from agrinav.navigation.gnss import GnssMonitorParams, GnssOutageBridge
from agrinav.navigation.localization import (
    CEP_TO_SIGMA,
    CvtrEkf,
    LocalizationParams,
    cvtr_jacobian,
    wrap_angle,
)

# ====================================================================== synthetic drive


@dataclass
class StreamParams:
    """A synthetic drive along a crop row with the spec's sensors (defaults: spec section "Experimental Setup")."""

    duration_s: float = 40.0  # length of the drive (s)
    speed_mps: float = 0.3  # mean ground speed (m/s), spec
    speed_wave_mps: float = 0.03  # amplitude of a slow speed variation (m/s)
    speed_wave_period_s: float = 20.0  # its period (s)
    yaw_rate_amp_rps: float = 0.05  # amplitude of the steering (ground yaw rate) wave (rad/s)
    yaw_rate_period_s: float = 15.0  # its period (s)
    wheel_slip: float = 0.0  # longitudinal slip s: wheel twist = ground twist / (1 - s)
    imu_rate_hz: float = 50.0
    imu_phase_s: float = 0.001
    imu_yaw_std_rad: float = 0.01  # spec IMU sigma
    imu_gyro_std_rps: float = 0.005
    odom_rate_hz: float = 20.0
    odom_phase_s: float = 0.003
    odom_velocity_std_mps: float = 0.02  # spec odometry sigma
    odom_yaw_rate_std_rps: float = 0.01
    odom_yaw_rate: bool = True  # odometry also reports the wheel yaw rate
    gnss_rate_hz: float = 1.0
    gnss_phase_s: float = 0.007
    gnss_cep_m: float = 0.5  # spec GNSS CEP
    outages: list = field(default_factory=lambda: [(15.0, 35.0)])  # [start, end) without fixes (s), spec


def _truth_grid(p: StreamParams, rng: np.random.Generator, dt: float = 1e-3):
    """Ground truth on a 1 ms grid: t, x, y, psi (unwrapped), u (ground speed), r (ground yaw rate)."""
    t = np.arange(0.0, p.duration_s + 2 * dt, dt)
    ph_v, ph_r = rng.uniform(0, 2 * math.pi, 2)
    psi0 = rng.uniform(-math.pi, math.pi)
    wv = 2 * math.pi / p.speed_wave_period_s
    wr = 2 * math.pi / p.yaw_rate_period_s
    u = p.speed_mps + p.speed_wave_mps * np.sin(wv * t + ph_v)
    r = p.yaw_rate_amp_rps * np.sin(wr * t + ph_r)
    psi = psi0 + p.yaw_rate_amp_rps / wr * (math.cos(ph_r) - np.cos(wr * t + ph_r))
    vx, vy = u * np.cos(psi), u * np.sin(psi)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (vx[1:] + vx[:-1]) * dt)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (vy[1:] + vy[:-1]) * dt)])
    return t, x, y, psi, u, r


def synthetic_stream(params: StreamParams | None = None, seed: int = 0) -> dict:
    """Events sorted by stamp plus the truth at every stamp.

    Returns ``{"events": [(t, kind, values), ...], "truth": {t: (x, y, psi, u, r)}, "params": p}``
    with kind "imu" (yaw, gyro_z), "odom" (v_x, v_y, w_z or None) or "gnss" (x, y); the
    measurement noise is white Gaussian with the sigmas of ``params``; the wheels report the
    ground twist divided by (1 - slip).
    """
    p = params or StreamParams()
    rng = np.random.default_rng(seed)
    tg, xg, yg, psig, ug, rg = _truth_grid(p, rng)
    dtg = tg[1] - tg[0]
    k = 1.0 / (1.0 - p.wheel_slip)
    sg = p.gnss_cep_m / CEP_TO_SIGMA

    def stamps(rate, phase):
        return np.arange(phase, p.duration_s, 1.0 / rate)

    events, truth = [], {}

    def tr(t):
        i = int(round(t / dtg))
        return float(xg[i]), float(yg[i]), float(psig[i]), float(ug[i]), float(rg[i])

    for t in stamps(p.imu_rate_hz, p.imu_phase_s):
        x, y, psi, u, r = truth.setdefault(float(t), tr(t))
        n = rng.standard_normal(2)
        events.append((float(t), "imu", (wrap_angle(psi + p.imu_yaw_std_rad * n[0]), r + p.imu_gyro_std_rps * n[1])))
    for t in stamps(p.odom_rate_hz, p.odom_phase_s):
        x, y, psi, u, r = truth.setdefault(float(t), tr(t))
        n = rng.standard_normal(3)
        wz = k * r + p.odom_yaw_rate_std_rps * n[2] if p.odom_yaw_rate else None
        events.append((float(t), "odom", (k * u + p.odom_velocity_std_mps * n[0], p.odom_velocity_std_mps * n[1], wz)))
    for t in stamps(p.gnss_rate_hz, p.gnss_phase_s):
        x, y, psi, u, r = truth.setdefault(float(t), tr(t))
        n = rng.standard_normal(2)
        if any(a <= t < b for a, b in p.outages):
            continue
        events.append((float(t), "gnss", (x + sg * n[0], y + sg * n[1])))
    order = {"imu": 0, "odom": 1, "gnss": 2}
    events.sort(key=lambda e: (e[0], order[e[1]]))
    return {"events": events, "truth": truth, "params": p}


def _measurement_noise(p: StreamParams, lp: LocalizationParams) -> dict:
    """The R of each sensor (the true noise of the stream), as the filter gets them from messages."""
    sg2 = (p.gnss_cep_m / CEP_TO_SIGMA) ** 2
    sv2 = p.odom_velocity_std_mps**2
    return {
        "imu": [[p.imu_yaw_std_rad**2, 0.0], [0.0, p.imu_gyro_std_rps**2]],
        "odom": (
            [[sv2, 0, 0], [0, sv2, 0], [0, 0, p.odom_yaw_rate_std_rps**2]] if p.odom_yaw_rate else [[sv2, 0], [0, sv2]]
        ),
        "gnss": [[sg2, 0.0], [0.0, sg2]],
    }


def run_bridge(
    stream: dict,
    loc_params: LocalizationParams | None = None,
    monitor_params: GnssMonitorParams | None = None,
    record_kind: str = "odom",
) -> dict:
    """Run a stream through GnssOutageBridge(CvtrEkf); record estimate, covariance and truth after
    every ``record_kind`` event. Returns arrays t (T), est (T, n), cov (T, n, n), truth (T, 3)
    and the bridge."""
    lp = loc_params or LocalizationParams()
    bridge = GnssOutageBridge(CvtrEkf(lp), monitor_params)
    R = _measurement_noise(stream["params"], lp)
    ts, est, cov, tru = [], [], [], []
    for t, kind, v in stream["events"]:
        if kind == "imu":
            bridge.imu(t, v[0], v[1], R["imu"])
        elif kind == "odom":
            if v[2] is None:
                bridge.odom(t, v[0], v[1], None, R["odom"])
            else:
                bridge.odom(t, v[0], v[1], v[2], R["odom"])
        else:
            bridge.fix(t, v[0], v[1], R["gnss"])
        if kind == record_kind:
            ts.append(t)
            est.append(bridge.ekf.state)
            cov.append(bridge.ekf.covariance)
            tru.append(stream["truth"][t][:3])
    return {"t": np.array(ts), "est": np.array(est), "cov": np.array(cov), "truth": np.array(tru), "bridge": bridge}


# ====================================================================== NEES


def nees_statistics(
    estimates,
    covariances,
    truth,
    dims: tuple[int, ...] = (0, 1, 2),
    angle_dims: tuple[int, ...] = (2,),
    probability: float = 0.95,
) -> dict:
    """Normalised estimation error squared over Monte-Carlo runs, and its chi-square band.

    ``estimates`` (N, T, n) or (T, n), ``covariances`` (N, T, n, n) or (T, n, n), ``truth``
    (N, T, >= max(dims)+1) or (T, ...). For run i and step k with e = (x_hat - x_true)[dims]
    (angle components wrapped)::

        NEES_ik = e^T P[dims, dims]^-1 e ~ chi2(d) for a consistent filter, d = len(dims)
        mean_k  = (1/N) sum_i NEES_ik,   N mean_k ~ chi2(N d)
        band    = [chi2.ppf((1-p)/2, N d) / N,  chi2.ppf((1+p)/2, N d) / N]

    Returns ``nees`` (N, T), ``mean`` (T), ``band`` (lo, hi), ``fraction_in_band`` (share of
    steps whose mean lies in the band: ~p for a consistent filter), ``fraction_below``,
    ``fraction_above``, ``time_average`` (mean over steps and runs; d when consistent), ``dof``,
    ``runs``.
    """
    est = np.asarray(estimates, dtype=float)
    cov = np.asarray(covariances, dtype=float)
    tru = np.asarray(truth, dtype=float)
    if est.ndim == 2:
        est, cov, tru = est[None], cov[None], tru[None]
    dims = tuple(dims)
    d = len(dims)
    e = est[..., dims] - tru[..., dims]
    for a in angle_dims:
        if a in dims:
            j = dims.index(a)
            e[..., j] = (e[..., j] + np.pi) % (2 * np.pi) - np.pi
    Pd = cov[..., list(dims), :][..., :, list(dims)]
    sol = np.linalg.solve(Pd, e[..., None])[..., 0]
    nees = np.einsum("...i,...i->...", e, sol)
    n_runs = nees.shape[0]
    mean = nees.mean(axis=0)
    lo = float(chi2.ppf((1 - probability) / 2, n_runs * d) / n_runs)
    hi = float(chi2.ppf((1 + probability) / 2, n_runs * d) / n_runs)
    inside = (mean >= lo) & (mean <= hi)
    return {
        "nees": nees,
        "mean": mean,
        "band": (lo, hi),
        "fraction_in_band": float(inside.mean()),
        "fraction_below": float((mean < lo).mean()),
        "fraction_above": float((mean > hi).mean()),
        "time_average": float(mean.mean()),
        "dof": d,
        "runs": n_runs,
    }


# ====================================================================== outage drift and consistency


def bench_outage_drift(
    n_seeds: int = 20,
    outage: tuple[float, float] = (15.0, 35.0),
    wheel_slip: float = 0.0,
    estimate_odom_scale: bool = False,
    loc_params: LocalizationParams | None = None,
    seed0: int = 0,
    **stream: float,
) -> dict:
    """Position error at the end of a GNSS outage (the spec's e = |p_est - p_true| at t = outage end).

    Each seed drives ``outage[1]`` s (fixes stop at ``outage[0]``); the error is taken at the last
    odometry stamp before ``outage[1]``. Returns drifts (m), median, p90, max, the filter's
    position std there (m), and the mean NEES (x, y) at that instant over the seeds. Extra keyword
    arguments override :class:`StreamParams` fields (e.g. ``yaw_rate_amp_rps=0`` for a straight drive).
    """
    lp = loc_params or LocalizationParams(estimate_odom_scale=estimate_odom_scale)
    drifts, stds, ests, covs, trus, scales = [], [], [], [], [], []
    for s in range(seed0, seed0 + n_seeds):
        sp = StreamParams(duration_s=outage[1], wheel_slip=wheel_slip, outages=[outage], **stream)
        run = run_bridge(synthetic_stream(sp, s), lp)
        e = run["est"][-1]
        tr = run["truth"][-1]
        drifts.append(float(math.hypot(e[0] - tr[0], e[1] - tr[1])))
        stds.append(run["bridge"].ekf.position_std)
        ests.append(run["est"][-1:])
        covs.append(run["cov"][-1:])
        trus.append(run["truth"][-1:])
        scales.append(run["bridge"].ekf.odom_scale)
    nees = nees_statistics(np.array(ests), np.array(covs), np.array(trus), dims=(0, 1), angle_dims=())
    d = np.array(drifts)
    return {
        "outage_s": outage[1] - outage[0],
        "gnss_before_s": outage[0],
        "wheel_slip": wheel_slip,
        "estimate_odom_scale": lp.estimate_odom_scale,
        "drifts_m": drifts,
        "median_m": float(np.median(d)),
        "p90_m": float(np.percentile(d, 90)),
        "max_m": float(d.max()),
        "position_std_m": float(np.median(stds)),
        "odom_scale_median": float(np.median(scales)),
        "nees_xy_mean": float(nees["mean"][0]),
        "nees_xy_band": nees["band"],
    }


def bench_consistency(
    n_runs: int = 50,
    duration_s: float = 40.0,
    outage: tuple[float, float] | None = (15.0, 35.0),
    settle_s: float = 5.0,
    loc_params: LocalizationParams | None = None,
    wheel_slip: float = 0.0,
    seed0: int = 100,
) -> dict:
    """NEES of (x, y, psi) over ``n_runs`` seeds, split into GNSS-available and outage windows.

    Steps before ``settle_s`` (initial convergence from the uninformed prior) are left out.
    """
    lp = loc_params or LocalizationParams()
    ests, covs, trus, t = [], [], [], None
    for s in range(seed0, seed0 + n_runs):
        sp = StreamParams(duration_s=duration_s, outages=[outage] if outage else [], wheel_slip=wheel_slip)
        run = run_bridge(synthetic_stream(sp, s), lp)
        ests.append(run["est"])
        covs.append(run["cov"])
        trus.append(run["truth"])
        t = run["t"]
    est, cov, tru = np.array(ests), np.array(covs), np.array(trus)
    out = {"runs": n_runs}
    windows = {"all": t >= settle_s}
    if outage:
        windows["available"] = (t >= settle_s) & ((t < outage[0]) | (t >= outage[1] + 5.0))
        windows["outage"] = (t >= outage[0]) & (t < outage[1])
    for name, m in windows.items():
        if not m.any():
            continue
        for label, dims in (("xypsi", (0, 1, 2)), ("xy", (0, 1))):
            st = nees_statistics(est[:, m], cov[:, m], tru[:, m], dims=dims)
            keys = ("band", "fraction_in_band", "fraction_below", "fraction_above", "time_average", "dof")
            out[f"{name}.{label}"] = {k: st[k] for k in keys}
    return out


# ====================================================================== filterpy comparison


def _filterpy_ekf(n: int):
    from filterpy.kalman import ExtendedKalmanFilter

    class CvtrFilterpy(ExtendedKalmanFilter):
        """filterpy's EKF with the CVTR motion model as its state prediction (F and Q set per step)."""

        dt = 0.0

        def predict_x(self, u=0):
            x = self.x
            psi, vx, vy = x[2, 0], x[3, 0], x[4, 0]
            c, s = math.cos(psi), math.sin(psi)
            x[0, 0] += (vx * c - vy * s) * self.dt
            x[1, 0] += (vx * s + vy * c) * self.dt
            x[2, 0] = wrap_angle(psi + x[5, 0] * self.dt)

    return CvtrFilterpy(dim_x=n, dim_z=2)


def bench_ekf_vs_filterpy(n_steps: int = 20000, seed: int = 0, repeats: int = 5) -> dict:
    """The 6-state CVTR EKF (ours) against filterpy.kalman.ExtendedKalmanFilter on the same stream.

    Stream: :func:`synthetic_stream` (IMU 50 Hz yaw + gyro, odometry 20 Hz v_x, v_y, GNSS 1 Hz
    with a 20 s outage), truncated to ``n_steps`` measurements; every measurement is one
    predict (to its stamp) + one update. Both filters use the same x0, P0, Q = diag(q) dt, R, the
    Joseph-form covariance update (filterpy's ``update`` uses (I-KH)P(I-KH)^T + KRK^T), yaw
    residual and psi wrapped to [-pi, pi). Ours runs with the GNSS gate off (``gate=False``)
    so both fuse every fix. Returns max |x_ours - x_filterpy|, max |P_ours - P_filterpy|, and
    microseconds per predict+update for each (best of ``repeats``) and their ratio.
    """
    lp = LocalizationParams(max_predict_step_s=1.0)  # the stream's dt <= 0.02 s: one Euler step, as filterpy
    sp = StreamParams(duration_s=n_steps / 71.0 + 2.0, odom_yaw_rate=False)
    events = synthetic_stream(sp, seed)["events"][:n_steps]
    R = _measurement_noise(sp, lp)
    q = np.array(lp.q_diag())
    x0 = np.zeros(6)
    P0 = lp.initial_covariance()
    t0 = events[0][0]

    def run_ours(record: bool):
        f = CvtrEkf(lp, t0=t0, x0=x0, P0=P0)
        xs, Ps = [], []
        for t, kind, v in events:
            if kind == "imu":
                f.update_imu(t, v[0], v[1], R["imu"])
            elif kind == "odom":
                f.update_odom(t, v[0], v[1], None, R["odom"])
            else:
                f.update_gnss(t, v[0], v[1], R["gnss"], gate=False)
            if record:
                xs.append(f.state)
                Ps.append(f.covariance)
        return xs, Ps

    H = {
        "imu": np.zeros((2, 6)),
        "odom": np.zeros((2, 6)),
        "gnss": np.zeros((2, 6)),
    }
    H["imu"][0, 2] = H["imu"][1, 5] = 1.0
    H["odom"][0, 3] = H["odom"][1, 4] = 1.0
    H["gnss"][0, 0] = H["gnss"][1, 1] = 1.0
    Rn = {k: np.array(v, dtype=float) for k, v in R.items()}

    def residual_imu(a, b):
        y = a - b
        y[0, 0] = wrap_angle(y[0, 0])
        return y

    def run_filterpy(record: bool):
        f = _filterpy_ekf(6)
        f.x = x0.reshape(6, 1).copy()
        f.P = P0.copy()
        t_prev = t0
        xs, Ps = [], []
        for t, kind, v in events:
            dt = t - t_prev
            t_prev = t
            if dt > 0:
                f.dt = dt
                f.F = cvtr_jacobian(f.x[:, 0], dt)
                f.Q = np.diag(q * dt)
                f.predict()
            Hk = H[kind]
            z = np.array([[v[0]], [v[1]]])
            f.update(
                z,
                lambda x, Hk=Hk: Hk,
                lambda x, Hk=Hk: Hk @ x,
                R=Rn[kind],
                residual=residual_imu if kind == "imu" else np.subtract,
            )
            f.x[2, 0] = wrap_angle(f.x[2, 0])
            if record:
                xs.append(f.x[:, 0].copy())
                Ps.append(f.P.copy())
        return xs, Ps

    xo, Po = run_ours(True)
    xf, Pf = run_filterpy(True)
    dx = np.abs(np.array(xo) - np.array(xf))
    dx[:, 2] = np.abs(np.array([wrap_angle(a) for a in (np.array(xo)[:, 2] - np.array(xf)[:, 2])]))
    dP = np.abs(np.array(Po) - np.array(Pf))

    # interleaved timing (ours, filterpy, ours, ...), best of each: robust to other load on the machine
    best_ours = best_fp = math.inf
    for _ in range(repeats):
        t_start = time.perf_counter()
        run_ours(False)
        best_ours = min(best_ours, time.perf_counter() - t_start)
        t_start = time.perf_counter()
        run_filterpy(False)
        best_fp = min(best_fp, time.perf_counter() - t_start)
    us_ours = best_ours / len(events) * 1e6
    us_fp = best_fp / len(events) * 1e6
    return {
        "n_steps": len(events),
        "max_abs_state_diff": float(dx.max()),
        "max_abs_cov_diff": float(dP.max()),
        "agree_1e-9": bool(dx.max() <= 1e-9 and dP.max() <= 1e-9),
        "us_per_step_ours": us_ours,
        "us_per_step_filterpy": us_fp,
        "speedup": us_fp / us_ours,
    }


def bench_ekf_step_cost(n_steps: int = 20000, seed: int = 0, estimate_odom_scale: bool = False) -> dict:
    """Microseconds per measurement of the full bridge path (gates, checks, 3-D odometry) on the stream."""
    lp = LocalizationParams(estimate_odom_scale=estimate_odom_scale)
    sp = StreamParams(duration_s=n_steps / 71.0 + 2.0)
    stream = synthetic_stream(sp, seed)
    stream["events"] = stream["events"][:n_steps]
    t_start = time.perf_counter()
    run_bridge(stream, lp, record_kind="none")
    return {"n_steps": len(stream["events"]), "us_per_step": (time.perf_counter() - t_start) / n_steps * 1e6}


def main() -> None:  # pragma: no cover - manual benchmark entry point
    """Print every number quoted in docs/LOCALIZATION.md as JSON."""
    import json

    def drift(**kw):
        r = bench_outage_drift(**kw)
        r.pop("drifts_m")
        return r

    res = {
        "bench_ekf_vs_filterpy": bench_ekf_vs_filterpy(),
        "bench_ekf_step_cost": bench_ekf_step_cost(),
        "bench_ekf_step_cost(estimate_odom_scale=True)": bench_ekf_step_cost(estimate_odom_scale=True),
        "bench_outage_drift()": drift(),
        "bench_outage_drift(yaw_rate_amp_rps=0)": drift(yaw_rate_amp_rps=0.0),
        "bench_outage_drift(wheel_slip=0.2)": drift(wheel_slip=0.2),
        "bench_outage_drift(wheel_slip=0.2, estimate_odom_scale=True)": drift(wheel_slip=0.2, estimate_odom_scale=True),
        "bench_outage_drift(wheel_slip=0.2, estimate_odom_scale=True, yaw_rate_amp_rps=0)": drift(
            wheel_slip=0.2, estimate_odom_scale=True, yaw_rate_amp_rps=0.0
        ),
        "bench_outage_drift(outage=(60, 80), wheel_slip=0.2, estimate_odom_scale=True, yaw_rate_amp_rps=0)": drift(
            outage=(60.0, 80.0), wheel_slip=0.2, estimate_odom_scale=True, yaw_rate_amp_rps=0.0
        ),
        "bench_outage_drift(outage=(60, 80), wheel_slip=0.2, estimate_odom_scale=True)": drift(
            outage=(60.0, 80.0), wheel_slip=0.2, estimate_odom_scale=True
        ),
        "bench_consistency()": bench_consistency(),
        "bench_consistency(estimate_odom_scale=True, wheel_slip=0.2)": bench_consistency(
            loc_params=LocalizationParams(estimate_odom_scale=True), wheel_slip=0.2
        ),
    }
    print(json.dumps(res, indent=1, default=float))


if __name__ == "__main__":  # pragma: no cover
    main()
