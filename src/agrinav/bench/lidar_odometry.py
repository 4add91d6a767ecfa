"""Benchmarks of the LiDAR ground-speed estimator (agrinav.navigation.lidar_odometry) on the simulator.

Moved out of the core so that the core never references the simulator. Run
``python -m agrinav.bench.lidar_odometry`` to reprint the tables in docs/LIDAR_ODOMETRY.md.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from agrinav.navigation.lidar_odometry import QUALITY_TWO_ROWS, LidarOdometry, LidarOdometryParams

logger = logging.getLogger("agrinav.bench.lidar_odometry")


def bench_lidar_odometry(
    duration_s: float = 30.0,
    seed: int = 0,
    slip: float = 0.2,
    curvature_radius_m: float = 0.0,
    speed_mps: float | None = None,
    params: LidarOdometryParams | None = None,
    world_params=None,
    left_row_only: bool = False,
) -> dict:
    """Drive the simulator open loop and score :class:`LidarOdometry` against the true motion.

    ``agrinav.sim.world.World`` (``WorldParams`` defaults, or ``world_params``) with
    ``vehicle.wheel_slip = slip`` and ``field.row_curvature_radius_m = curvature_radius_m``; on
    curved rows the yaw rate is commanded to ``speed / R`` so the vehicle follows the corridor
    (slip scales speed and yaw rate alike, so the path curvature is unchanged). Wheel odometry
    (20 Hz) is integrated into the predicted motion between scans as the row-detection node does
    (twist held to the scan stamp); each 10 Hz scan goes through ``scan_to_points`` and
    ``detect_rows_from_scan(scan, RowDetectorParams())``. Truth: the true base_link poses at the
    two scan stamps, speed = |displacement| / dt (signed: + forward). ``left_row_only`` drops the
    right line from every detection (one-row operation).

    Returns a dict: scan and estimate counts, ``fraction_estimated``; speed error (estimate - truth)
    mean / std / median |.| / max |.| (m/s); ``bias_relative`` = mean error / mean true speed; the
    same for the wheel odometry's speed; the normalised error ``z = error / sqrt(variance)``:
    mean, std, ``nees`` = mean z^2 (1 for an honest variance), fraction |z| > 3; mean reported
    sigma; ``ms_per_update`` median and mean (wall clock of ``update`` only, this machine);
    ``distance_true_m`` and the integrated distance error of the estimates (``distance_error_m``) and
    of the wheel odometry (``wheel_distance_error_m``) over the estimated intervals (the dead-reckoning
    drift along the row each would cause).

    (The simulator is imported inside this function; the estimator above does not depend on it.)
    """
    import copy
    import time

    from agrinav.navigation.rows import RowDetectorParams, detect_rows_from_scan, scan_to_points
    from agrinav.sim.world import World, WorldParams

    wp = copy.deepcopy(world_params) if world_params is not None else WorldParams()
    wp.vehicle.wheel_slip = float(slip)
    wp.field.row_curvature_radius_m = float(curvature_radius_m)
    if speed_mps is not None:
        wp.vehicle.speed_mps = float(speed_mps)
    world = World(wp, seed)
    v0 = wp.vehicle.speed_mps
    if curvature_radius_m > 0:
        world.set_cmd(v0, v0 / curvature_radius_m, t=0.0)
    odo = LidarOdometry(params)
    det_params = RowDetectorParams()
    lp, op = wp.lidar, wp.odom
    events = [(op.phase_s + k / op.rate_hz, 0) for k in range(int(duration_s * op.rate_hz))]
    events += [(lp.phase_s + k / lp.rate_hz, 1) for k in range(int(duration_s * lp.rate_hz))]
    events.sort()
    inc_x = inc_psi = 0.0
    inc_t = None
    twist = (0.0, 0.0, 0.0)

    def integrate(t):
        nonlocal inc_x, inc_psi, inc_t
        if inc_t is None:
            inc_t = t
            return
        dt = t - inc_t
        if dt <= 0:
            return
        mid = inc_psi + 0.5 * twist[2] * dt
        inc_x += (twist[0] * math.cos(mid) - twist[1] * math.sin(mid)) * dt
        inc_psi += twist[2] * dt
        inc_t = t

    poses = {}
    rows = []  # (estimate, truth, sigma, n_matches, two_rows, wheel speed)
    ms = []
    n_scans = 0
    for t, kind in events:
        if kind == 0:
            msg = world.odom(t)
            tw = msg.twist.twist
            integrate(t)
            twist = (tw.linear.x, tw.linear.y, tw.angular.z)
            continue
        scan = world.scan(t)
        n_scans += 1
        integrate(t)
        pdx, pdpsi = inc_x, inc_psi
        inc_x = inc_psi = 0.0
        veh = world.vehicle
        poses[round(t, 6)] = (veh.x, veh.y, veh.yaw)
        pts, _ = scan_to_points(scan.ranges, scan.angle_min, scan.angle_increment, scan.range_min, scan.range_max)
        det = detect_rows_from_scan(scan, det_params)
        if left_row_only:
            det.right = None  # as if the right row were not detected (one-row operation)
        t0 = time.perf_counter()
        g = odo.update(t, pts, det, pdx, pdpsi)
        ms.append((time.perf_counter() - t0) * 1e3)
        if g is None:
            continue
        x0, y0, yaw0 = poses[round(t - g.dt, 6)]
        dxm, dym = veh.x - x0, veh.y - y0
        forward = dxm * math.cos(yaw0) + dym * math.sin(yaw0)  # sign: forward or reverse
        truth = math.copysign(math.hypot(dxm, dym), forward) / g.dt
        rows.append(
            (g.speed, truth, math.sqrt(g.variance), g.n_matches, g.quality == QUALITY_TWO_ROWS, pdx * lp.rate_hz, g.dt)
        )
    out = {
        "duration_s": float(duration_s),
        "seed": int(seed),
        "slip": float(slip),
        "curvature_radius_m": float(curvature_radius_m),
        "n_scans": n_scans,
        "n_estimates": len(rows),
        "fraction_estimated": len(rows) / max(1, n_scans - 1),
        "ms_per_update_median": float(np.median(ms)) if ms else math.nan,
        "ms_per_update_mean": float(np.mean(ms)) if ms else math.nan,
    }
    if not rows:
        return out
    r = np.array(rows, dtype=float)
    err = r[:, 0] - r[:, 1]
    werr = r[:, 5] - r[:, 1]
    z = err / r[:, 2]
    out.update(
        {
            "true_speed_mean_mps": float(r[:, 1].mean()),
            "speed_error_mean_mps": float(err.mean()),
            "speed_error_std_mps": float(err.std()),
            "speed_error_median_abs_mps": float(np.median(np.abs(err))),
            "speed_error_max_abs_mps": float(np.abs(err).max()),
            "bias_relative": float(err.mean() / r[:, 1].mean()) if r[:, 1].mean() != 0 else math.nan,
            "wheel_speed_error_mean_mps": float(werr.mean()),
            "wheel_speed_error_std_mps": float(werr.std()),
            "z_mean": float(z.mean()),
            "z_std": float(z.std()),
            "nees": float((z * z).mean()),
            "fraction_abs_z_above_3": float((np.abs(z) > 3).mean()),
            "sigma_mean_mps": float(r[:, 2].mean()),
            "n_matches_mean": float(r[:, 3].mean()),
            "fraction_two_rows": float(r[:, 4].mean()),
            "distance_true_m": float((r[:, 1] * r[:, 6]).sum()),
            "distance_error_m": float((err * r[:, 6]).sum()),
            "wheel_distance_error_m": float((werr * r[:, 6]).sum()),
        }
    )
    return out


def lidar_odometry_table(
    seeds=(0, 1, 2, 3, 4), slips=(0.0, 0.2, 0.4), radii=(0.0, 30.0), duration_s: float = 30.0
) -> list[dict]:
    """:func:`bench_lidar_odometry` over seeds x slips x row curvature radii (0 = straight)."""
    return [
        bench_lidar_odometry(duration_s, seed, slip, radius)
        for radius in radii
        for slip in slips
        for seed in seeds
    ]


def format_lidar_odometry_table(results: list[dict]) -> str:
    """Markdown table of :func:`bench_lidar_odometry` results (speeds in mm/s), one row per run, plus means."""
    head = (
        "| R (m) | slip | seed | estimated | err mean | err std | median abs | max abs | bias rel | "
        "wheel err mean | wheel err std | sigma mean | z mean | z std | NEES | abs z > 3 | matches | ms/update |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    keys = [
        ("fraction_estimated", "{:.3f}", 1.0),
        ("speed_error_mean_mps", "{:+.2f}", 1e3),
        ("speed_error_std_mps", "{:.2f}", 1e3),
        ("speed_error_median_abs_mps", "{:.2f}", 1e3),
        ("speed_error_max_abs_mps", "{:.1f}", 1e3),
        ("bias_relative", "{:+.2%}", 1.0),
        ("wheel_speed_error_mean_mps", "{:+.1f}", 1e3),
        ("wheel_speed_error_std_mps", "{:.1f}", 1e3),
        ("sigma_mean_mps", "{:.2f}", 1e3),
        ("z_mean", "{:+.2f}", 1.0),
        ("z_std", "{:.2f}", 1.0),
        ("nees", "{:.2f}", 1.0),
        ("fraction_abs_z_above_3", "{:.3f}", 1.0),
        ("n_matches_mean", "{:.1f}", 1.0),
        ("ms_per_update_median", "{:.3f}", 1.0),
    ]

    def line(r, label):
        cells = [fmt.format(r.get(k, math.nan) * sc) for k, fmt, sc in keys]
        return "| " + label + " | " + " | ".join(cells) + " |\n"

    out = head
    for r in results:
        out += line(r, f"{r['curvature_radius_m']:g} | {r['slip']:g} | {r['seed']}")
    if results:
        mean = {k: float(np.mean([r.get(k, math.nan) for r in results])) for k, _, _ in keys}
        out += line(mean, "all | all | mean")
    return out


def lidar_odometry_stress(duration_s: float = 30.0, seed: int = 1) -> dict[str, dict]:
    """:func:`bench_lidar_odometry` (slip 0.2 unless named) on harder worlds; name -> result dict.

    Cases: a 2 m gap in all rows; 1 m/s wheel speed with 40 % slip (0.04 m prior error per scan);
    5 weeds/m^2 all taller than the LiDAR plane; 30 % missing hills; 0.15 m lateral start offset;
    rows curved at R = 15 m; driving in reverse; 2 cm range noise with the default (1 cm) parameters
    and with parameters set for it.
    """
    from agrinav.sim.world import WorldParams

    def world(**kw):
        wp = WorldParams()
        for key, value in kw.items():
            section, name = key.split("__")
            setattr(getattr(wp, section), name, value)
        return wp

    noisy = LidarOdometryParams(range_noise_m=0.02, range_jump_m=0.14, background_jump_m=0.14)
    cases = {
        "gap_2m": dict(world_params=world(field__gap_length_m=2.0, field__gap_start_m=3.0)),
        "1.0mps_slip0.4": dict(speed_mps=1.0, slip=0.4),
        "weeds_5_per_m2_tall": dict(world_params=world(field__weed_density_per_m2=5.0, field__weed_height_min_m=0.2)),
        "missing_30pct": dict(world_params=world(field__missing_plant_prob=0.3)),
        "offset_0.15m": dict(world_params=world(vehicle__initial_lateral_offset_m=0.15)),
        "curved_R15": dict(curvature_radius_m=15.0),
        "reverse": dict(speed_mps=-0.3, world_params=world(vehicle__initial_x_m=20.0)),
        "noise_2cm_default_params": dict(world_params=world(lidar__range_noise_m=0.02)),
        "noise_2cm_matched_params": dict(world_params=world(lidar__range_noise_m=0.02), params=noisy),
    }
    out = {}
    for name, kw in cases.items():
        kw.setdefault("slip", 0.2)
        out[name] = bench_lidar_odometry(duration_s=duration_s, seed=seed, **kw)
    return out
