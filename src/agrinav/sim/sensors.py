"""Synthetic sensors: the true state in, ROS 2-shaped messages out (agrinav.msgs types).

Every sensor has a ``*Params`` dataclass (rate, phase, noise) and a class whose ``measure(...)``
takes the true state at time t plus its own seeded ``numpy.random.Generator``. The sensors know
nothing of the vehicle or the executor; :class:`agrinav.sim.world.World` wires them together.

Models (details in the class docstrings and docs/SIMULATION.md):

* 2-D LiDAR: exact ray casting against plants as circles (only plants TALLER than the LiDAR's mount
  height exist in its plane), range noise, dropouts. REP-117 values: +inf = no return (nothing in
  range, or a dropout), -inf = return closer than range_min.
* IMU (AHRS): absolute ENU yaw with white noise, gyro = true yaw rate + random-walk bias + noise,
  accelerometer = specific force in the body frame (includes +g on z).
* Wheel odometry: reports the WHEEL speed and wheel yaw rate (slip is invisible to it), plus an
  odom-frame pose integrated from the reported twist.
* GNSS: ENU position + Gaussian (white or Gauss-Markov) error with sigma = CEP / 1.1774 per axis,
  outages, degraded intervals, multipath jumps; converted to WGS84 with agrinav.geo.LocalFrame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from agrinav.config import check
from agrinav.geo import LocalFrame
from agrinav.msgs.types import (
    Header,
    Imu,
    LaserScan,
    NavSatFix,
    Odometry,
    Point,
    Pose,
    PoseWithCovariance,
    Quaternion,
    Twist,
    TwistWithCovariance,
    Vector3,
)

GRAVITY_MPS2 = 9.80665
CEP_TO_SIGMA = 1.1774  # CEP(50 %) = sqrt(2 ln 2) sigma for a circular Gaussian
UNUSED_VARIANCE = 1e6  # variance put on a message axis the sensor does not measure (ROS convention)


def _check_rate(p, key: str = "rate_hz") -> None:
    check(p.rate_hz > 0, key, "must be > 0")
    check(0.0 <= p.phase_s < 1.0 / p.rate_hz, "phase_s", "must be in [0, 1 / rate_hz)")


def _quat_yaw(yaw: float) -> Quaternion:
    return Quaternion(0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))


# ======================================================================== LiDAR


@dataclass
class LidarParams:
    """A 2-D scanning LiDAR mounted horizontally on base_link (frame ``frame_id``)."""

    rate_hz: float = 10.0  # scans per second (Hz)
    phase_s: float = 0.005  # time of the first scan after start (s); streams interleave
    beams: int = 1080  # beams per scan
    fov_deg: float = 270.0  # field of view (deg), centred on the vehicle's heading; angle_min = -fov/2
    range_min: float = 0.05  # returns closer than this read -inf (m)
    range_max: float = 8.0  # returns farther than this read +inf (m)
    range_noise_m: float = 0.01  # sigma of Gaussian range noise (m)
    dropout_prob: float = 0.01  # probability that a beam returns nothing (+inf) [0, 1]
    mount_height_m: float = 0.2  # height of the scan plane (m): only plants taller than this are seen
    mount_x_m: float = 0.0  # LiDAR ahead of base_link (m); no lateral offset, no rotation
    frame_id: str = "laser"  # base_link translated by (mount_x_m, 0, mount_height_m)

    def validate(self) -> None:
        _check_rate(self)
        check(self.beams >= 2, "beams", "must be >= 2")
        check(0.0 < self.fov_deg <= 360.0, "fov_deg", "must be in (0, 360]")
        check(self.range_min >= 0, "range_min", "must be >= 0")
        check(self.range_max > self.range_min, "range_max", "must be > range_min")
        check(self.range_noise_m >= 0, "range_noise_m", "must be >= 0")
        check(0.0 <= self.dropout_prob <= 1.0, "dropout_prob", "must be in [0, 1]")
        check(self.mount_height_m >= 0, "mount_height_m", "must be >= 0")
        check(math.isfinite(self.mount_x_m), "mount_x_m", "must be finite")

    @property
    def angle_min(self) -> float:
        return -math.radians(self.fov_deg) / 2.0

    @property
    def angle_increment(self) -> float:
        """fov / (beams - 1), so the last beam is at +fov/2; for 360 deg: 2 pi / beams (no repeat)."""
        fov = math.radians(self.fov_deg)
        return fov / self.beams if self.fov_deg >= 360.0 else fov / (self.beams - 1)


def cast_rays(
    cx: np.ndarray,
    cy: np.ndarray,
    cr: np.ndarray,
    ox: float,
    oy: float,
    yaw: float,
    angle_min: float,
    angle_increment: float,
    beams: int,
    max_range: float,
) -> np.ndarray:
    """Exact first-hit ranges of ``beams`` rays from (ox, oy) against circles (cx, cy, cr).

    Beam i points at yaw + angle_min + i * angle_increment. A circle at distance D and bearing b
    (relative to the sensor) with radius r covers the bearings b +/- asin(r / D); a beam at relative
    angle delta from b hits it at

        range = D cos(delta) - sqrt(r^2 - D^2 sin^2(delta))

    Only circles whose near edge is within ``max_range`` are considered; only the beams inside each
    circle's angular interval are evaluated (np.repeat), the nearest hit per beam is kept with
    np.minimum.at. Beams that hit nothing read +inf. Circles containing the origin are ignored.
    """
    ranges = np.full(beams, np.inf)
    dx = cx - ox
    dy = cy - oy
    d2 = dx * dx + dy * dy
    sel = (d2 < (max_range + cr) ** 2) & (d2 > cr * cr)
    if not sel.any():
        return ranges
    dx, dy, r, d2 = dx[sel], dy[sel], cr[sel], d2[sel]
    dist = np.sqrt(d2)
    b = np.arctan2(dy, dx) - yaw
    b = (b + math.pi) % (2.0 * math.pi) - math.pi
    half = np.arcsin(r / dist)
    span = beams * angle_increment
    # circles straddling the +/-pi seam of a (near) full-circle scan: also test them one turn over
    if span > 2.0 * math.pi - 0.2:
        seam = np.abs(b) + half > math.pi
        if seam.any():
            bb = b[seam]
            b = np.concatenate([b, bb - np.copysign(2.0 * math.pi, bb)])
            dist = np.concatenate([dist, dist[seam]])
            half = np.concatenate([half, half[seam]])
            r = np.concatenate([r, r[seam]])
    inv = 1.0 / angle_increment
    lo = np.ceil((b - half - angle_min) * inv).astype(np.int64)
    hi = np.floor((b + half - angle_min) * inv).astype(np.int64)
    np.maximum(lo, 0, out=lo)
    np.minimum(hi, beams - 1, out=hi)
    cnt = hi - lo + 1
    np.maximum(cnt, 0, out=cnt)
    total = int(cnt.sum())
    if total == 0:
        return ranges
    owner = np.repeat(np.arange(cnt.size), cnt)
    start = np.cumsum(cnt) - cnt
    idx = np.arange(total) - np.repeat(start - lo, cnt)
    delta = (angle_min + idx * angle_increment) - b[owner]
    dd = dist[owner]
    perp = dd * np.sin(delta)
    disc = r[owner] ** 2 - perp * perp
    ok = disc >= 0.0
    hit = dd * np.cos(delta) - np.sqrt(np.where(ok, disc, 0.0))
    if not ok.all():
        idx = idx[ok]
        hit = hit[ok]
    np.minimum.at(ranges, idx, hit)
    return ranges


class LidarSensor:
    """Simulated 2-D LiDAR over a field.

    Plants are cylinders; the scan plane is at ``mount_height_m``, so only plants with height >
    mount_height_m are in it (short weeds are invisible). Measurement model per beam:

        z = range_true + N(0, range_noise_m^2)   if it hits within range_max and no dropout
        z = +inf                                 no hit, a hit beyond range_max, or dropout (prob p)
        z = -inf                                 a hit closer than range_min

    The scan is instantaneous (time_increment = 0: no motion distortion).
    """

    def __init__(self, params: LidarParams, plants_x, plants_y, radius, height):
        params.validate()
        self.params = p = params
        tall = np.asarray(height) > p.mount_height_m
        order = np.argsort(np.asarray(plants_x)[tall], kind="stable")
        self._x = np.ascontiguousarray(np.asarray(plants_x, float)[tall][order])
        self._y = np.ascontiguousarray(np.asarray(plants_y, float)[tall][order])
        self._r = np.ascontiguousarray(np.asarray(radius, float)[tall][order])
        self._margin = p.range_max + (float(self._r.max()) if self._r.size else 0.0)
        self.visible_count = int(self._x.size)
        self._amin = p.angle_min
        self._inc = p.angle_increment

    @classmethod
    def from_field(cls, params: LidarParams, field) -> "LidarSensor":
        return cls(params, field.plants_x, field.plants_y, field.radius, field.height)

    def true_ranges(self, x: float, y: float, yaw: float) -> np.ndarray:
        """Noise-free ranges (+inf = no hit within range_max) for base_link pose (x, y, yaw) in map."""
        p = self.params
        ox = x + p.mount_x_m * math.cos(yaw)
        oy = y + p.mount_x_m * math.sin(yaw)
        i0, i1 = np.searchsorted(self._x, (ox - self._margin, ox + self._margin))
        r = cast_rays(
            self._x[i0:i1], self._y[i0:i1], self._r[i0:i1], ox, oy, yaw, self._amin, self._inc, p.beams, p.range_max
        )
        r[r > p.range_max] = np.inf
        return r

    def measure(self, t: float, x: float, y: float, yaw: float, rng: np.random.Generator) -> LaserScan:
        p = self.params
        r = self.true_ranges(x, y, yaw)
        noise = rng.standard_normal(p.beams)
        drop = rng.random(p.beams) < p.dropout_prob
        r = r + noise * p.range_noise_m  # inf stays inf
        r[r > p.range_max] = np.inf
        r[r < p.range_min] = -np.inf
        r[drop] = np.inf
        return LaserScan(
            header=Header(t, p.frame_id),
            angle_min=self._amin,
            angle_max=self._amin + (p.beams - 1) * self._inc,
            angle_increment=self._inc,
            time_increment=0.0,
            scan_time=1.0 / p.rate_hz,
            range_min=p.range_min,
            range_max=p.range_max,
            ranges=r,
            intensities=np.zeros(0),
        )


# ======================================================================== IMU


@dataclass
class ImuParams:
    """An AHRS-type IMU aligned with base_link: absolute yaw (ENU), gyro and accelerometer."""

    rate_hz: float = 50.0  # messages per second (Hz)
    phase_s: float = 0.001  # time of the first message after start (s)
    orientation_noise_rad: float = 0.01  # sigma of the absolute yaw (and roll, pitch) error (rad), white
    yaw_bias_rad: float = 0.0  # constant yaw error (rad), e.g. a magnetic disturbance
    gyro_noise_rps: float = 0.005  # sigma of the white gyro noise per sample (rad/s)
    gyro_bias_initial_rps: float = 0.0  # gyro z bias at start (rad/s)
    gyro_bias_walk_rps_per_sqrt_s: float = 5e-5  # bias random walk density (rad/s/sqrt(s)): sigma grows sqrt(t)
    accel_noise_mps2: float = 0.05  # sigma of the white accelerometer noise per axis (m/s^2)
    frame_id: str = "imu_link"  # coincides with base_link

    def validate(self) -> None:
        _check_rate(self)
        check(self.orientation_noise_rad >= 0, "orientation_noise_rad", "must be >= 0")
        check(math.isfinite(self.yaw_bias_rad), "yaw_bias_rad", "must be finite")
        check(self.gyro_noise_rps >= 0, "gyro_noise_rps", "must be >= 0")
        check(math.isfinite(self.gyro_bias_initial_rps), "gyro_bias_initial_rps", "must be finite")
        check(self.gyro_bias_walk_rps_per_sqrt_s >= 0, "gyro_bias_walk_rps_per_sqrt_s", "must be >= 0")
        check(self.accel_noise_mps2 >= 0, "accel_noise_mps2", "must be >= 0")


class ImuSensor:
    """IMU model (flat ground: true roll = pitch = 0).

        yaw_meas  = psi + yaw_bias + N(0, sigma_o^2)                     (orientation, ENU)
        roll/pitch_meas = N(0, sigma_o^2)
        b_k       = b_{k-1} + sigma_bw sqrt(dt) N(0, 1)                   (gyro bias random walk)
        gyro_z    = r + b_k + N(0, sigma_g^2),  gyro_x = gyro_y = N(0, sigma_g^2)
        acc       = (du/dt, u r, g) + N(0, sigma_a^2 I)                    (specific force, body frame)

    Covariances: diagonal sigma_o^2, sigma_g^2, sigma_a^2 (the bias is not in the covariance).
    """

    def __init__(self, params: ImuParams):
        params.validate()
        self.params = p = params
        self.bias = p.gyro_bias_initial_rps
        self._last_t: float | None = None
        self._cov_o = np.diag([p.orientation_noise_rad**2] * 3).ravel()
        self._cov_g = np.diag([p.gyro_noise_rps**2] * 3).ravel()
        self._cov_a = np.diag([p.accel_noise_mps2**2] * 3).ravel()

    def measure(
        self, t: float, yaw: float, yaw_rate: float, accel_x: float, accel_y: float, rng: np.random.Generator
    ) -> Imu:
        p = self.params
        n = rng.standard_normal(9)
        if self._last_t is not None and t > self._last_t:
            self.bias += p.gyro_bias_walk_rps_per_sqrt_s * math.sqrt(t - self._last_t) * n[0]
        self._last_t = t
        so = p.orientation_noise_rad
        roll, pitch = so * n[1], so * n[2]
        yaw_m = yaw + p.yaw_bias_rad + so * n[3]
        cr, sr = math.cos(roll / 2), math.sin(roll / 2)
        cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
        cy, sy = math.cos(yaw_m / 2), math.sin(yaw_m / 2)
        q = Quaternion(
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        )
        sg, sa = p.gyro_noise_rps, p.accel_noise_mps2
        return Imu(
            header=Header(t, p.frame_id),
            orientation=q,
            orientation_covariance=self._cov_o.copy(),
            angular_velocity=Vector3(sg * n[4], sg * n[5], yaw_rate + self.bias + sg * n[6]),
            angular_velocity_covariance=self._cov_g.copy(),
            linear_acceleration=Vector3(accel_x + sa * n[7], accel_y + sa * n[8], GRAVITY_MPS2),
            linear_acceleration_covariance=self._cov_a.copy(),
        )


# ======================================================================== wheel odometry


@dataclass
class OdomParams:
    """Wheel odometry (nav_msgs/Odometry in ``frame_id`` -> ``child_frame_id``)."""

    rate_hz: float = 20.0  # messages per second (Hz)
    phase_s: float = 0.003  # time of the first message after start (s)
    velocity_noise_mps: float = 0.02  # sigma of the forward and lateral velocity noise (m/s)
    yaw_rate_noise_rps: float = 0.01  # sigma of the yaw-rate noise (rad/s)
    frame_id: str = "odom"  # frame of the dead-reckoned pose (starts at the origin)
    child_frame_id: str = "base_link"  # frame of the twist (the vehicle body)

    def validate(self) -> None:
        _check_rate(self)
        check(self.velocity_noise_mps >= 0, "velocity_noise_mps", "must be >= 0")
        check(self.yaw_rate_noise_rps >= 0, "yaw_rate_noise_rps", "must be >= 0")


class OdomSensor:
    """Wheel odometry: measures what the WHEELS do, so slip is invisible to it.

        twist.linear.x  = v_wheel + N(0, sigma_v^2)
        twist.linear.y  = N(0, sigma_v^2)                 (a unicycle has no lateral velocity)
        twist.angular.z = w_wheel + N(0, sigma_w^2)       (from the wheel speed difference)

    The pose is the odom-frame dead-reckoned integral of the reported twist (starting at the origin,
    midpoint yaw per step) with a covariance grown by (sigma_v dt)^2 and (sigma_w dt)^2 per step.
    Twist covariance: diagonal (sigma_v^2, sigma_v^2, 1e6, 1e6, 1e6, sigma_w^2); 1e6 = not measured.
    """

    def __init__(self, params: OdomParams):
        params.validate()
        self.params = p = params
        self._last_t: float | None = None
        self.x = self.y = self.yaw = 0.0
        self._var_xy = 0.0
        self._var_yaw = 0.0
        sv2, sw2 = p.velocity_noise_mps**2, p.yaw_rate_noise_rps**2
        self._cov_twist = np.diag([sv2, sv2, UNUSED_VARIANCE, UNUSED_VARIANCE, UNUSED_VARIANCE, sw2]).ravel()
        self._prev = (0.0, 0.0, 0.0)

    def measure(self, t: float, wheel_speed: float, wheel_yaw_rate: float, rng: np.random.Generator) -> Odometry:
        p = self.params
        n = rng.standard_normal(3)
        vx = wheel_speed + p.velocity_noise_mps * n[0]
        vy = p.velocity_noise_mps * n[1]
        wz = wheel_yaw_rate + p.yaw_rate_noise_rps * n[2]
        if self._last_t is not None and t > self._last_t:
            dt = t - self._last_t
            pvx, pvy, pwz = self._prev
            ym = self.yaw + 0.5 * pwz * dt
            c, s = math.cos(ym), math.sin(ym)
            self.x += (pvx * c - pvy * s) * dt
            self.y += (pvx * s + pvy * c) * dt
            self.yaw += pwz * dt
            self._var_xy += (p.velocity_noise_mps * dt) ** 2 + (abs(pvx) * dt) ** 2 * self._var_yaw
            self._var_yaw += (p.yaw_rate_noise_rps * dt) ** 2
        self._last_t = t
        self._prev = (vx, vy, wz)
        cov_pose = np.zeros(36)
        cov_pose[0] = cov_pose[7] = self._var_xy
        cov_pose[14] = cov_pose[21] = cov_pose[28] = UNUSED_VARIANCE
        cov_pose[35] = self._var_yaw
        return Odometry(
            header=Header(t, p.frame_id),
            child_frame_id=p.child_frame_id,
            pose=PoseWithCovariance(Pose(Point(self.x, self.y, 0.0), _quat_yaw(self.yaw)), cov_pose),
            twist=TwistWithCovariance(Twist(Vector3(vx, vy, 0.0), Vector3(0.0, 0.0, wz)), self._cov_twist.copy()),
        )


# ======================================================================== GNSS


@dataclass
class GnssParams:
    """A GNSS receiver (antenna at base_link) reporting WGS84 fixes about a datum."""

    rate_hz: float = 1.0  # fixes per second (Hz)
    phase_s: float = 0.007  # time of the first fix after start (s)
    cep_m: float = 0.5  # horizontal CEP (m); sigma per axis = cep_m / 1.1774
    vertical_sigma_factor: float = 2.0  # vertical sigma = this x horizontal sigma
    correlation_time_s: float = 0.0  # Gauss-Markov time constant of the error (s); 0 = white
    datum_lat_deg: float = 10.0  # map-frame origin, WGS84 (deg, north positive; a Mekong-delta paddy)
    datum_lon_deg: float = 105.7  # (deg, east positive)
    datum_alt_m: float = 2.0  # (m, ellipsoidal)
    outages: list[tuple[float, float]] = field(default_factory=list)  # [start_s, end_s): no fix
    publish_no_fix_in_outage: bool = False  # inside an outage, publish status NO_FIX messages instead of nothing
    degraded: list[tuple[float, float, float]] = field(default_factory=list)  # [start_s, end_s, sigma_multiplier]
    multipath_jumps: list[tuple[float, float, float]] = field(default_factory=list)  # [t_s, dx_m, dy_m] (ENU)
    multipath_duration_s: float = 0.5  # a jump lasts this long from t_s, and always hits the first fix at/after t_s
    frame_id: str = "gnss_link"  # coincides with base_link

    def local_frame(self) -> LocalFrame:
        """The map frame (ENU tangent plane) about this receiver's datum."""
        return LocalFrame(self.datum_lat_deg, self.datum_lon_deg, self.datum_alt_m)

    def validate(self) -> None:
        _check_rate(self)
        check(self.cep_m > 0, "cep_m", "must be > 0")
        check(self.vertical_sigma_factor > 0, "vertical_sigma_factor", "must be > 0")
        check(self.correlation_time_s >= 0, "correlation_time_s", "must be >= 0 (0 = white)")
        check(-90.0 <= self.datum_lat_deg <= 90.0, "datum_lat_deg", "must be in [-90, 90]")
        check(-180.0 <= self.datum_lon_deg <= 180.0, "datum_lon_deg", "must be in [-180, 180]")
        for i, o in enumerate(self.outages):
            check(len(o) == 2 and o[0] < o[1], f"outages[{i}]", "must be [start_s, end_s] with start < end")
        for i, d in enumerate(self.degraded):
            check(
                len(d) == 3 and d[0] < d[1] and d[2] > 0,
                f"degraded[{i}]",
                "must be [start_s, end_s, sigma_multiplier] with start < end and multiplier > 0",
            )
        for i, m in enumerate(self.multipath_jumps):
            check(len(m) == 3 and all(math.isfinite(v) for v in m), f"multipath_jumps[{i}]", "must be [t_s, dx_m, dy_m]")
        check(self.multipath_duration_s > 0, "multipath_duration_s", "must be > 0")

    @property
    def sigma_m(self) -> float:
        """Nominal horizontal sigma per axis (m)."""
        return self.cep_m / CEP_TO_SIGMA


class GnssSensor:
    """GNSS model. At fix time t with true ENU position (e, n):

        u_k = phi u_{k-1} + sqrt(1 - phi^2) N(0, I3),  phi = exp(-dt / tau)  (phi = 0 if tau = 0)
        sigma(t) = sigma0 * m(t)    m = product of the multipliers of the ``degraded`` intervals holding t
        (e, n, up)_meas = (e, n, 0) + sigma(t) (u_x, u_y, k_v u_z) + multipath offset (dx, dy, 0)
        covariance = diag(sigma(t)^2, sigma(t)^2, (k_v sigma(t))^2)   (ENU, DIAGONAL_KNOWN)

    A multipath jump [t_s, dx, dy] offsets the first fix at or after t_s and every fix in
    [t_s, t_s + multipath_duration_s) while the reported covariance stays nominal (the receiver
    does not know). Inside an outage [start, end) there is no fix (``None``), or a NO_FIX message if
    ``publish_no_fix_in_outage``. Noise is drawn at every fix time, in or out of an outage, so the
    noise of a fix does not depend on the outage schedule.
    """

    def __init__(self, params: GnssParams):
        params.validate()
        self.params = p = params
        self.frame = p.local_frame()
        self._u = None
        self._last_t: float | None = None
        self._jump_used = [False] * len(p.multipath_jumps)

    def in_outage(self, t: float) -> bool:
        return any(a <= t < b for a, b in self.params.outages)

    def sigma_multiplier(self, t: float) -> float:
        """Product of the multipliers of all ``degraded`` intervals [start, end) holding t (1 if none)."""
        m = 1.0
        for a, b, k in self.params.degraded:
            if a <= t < b:
                m *= k
        return m

    def multipath_offset(self, t: float) -> tuple[float, float]:
        """Offset of a fix at t; marks first-fix jumps as used (call once per fix, in time order)."""
        dx = dy = 0.0
        for i, (ts, jx, jy) in enumerate(self.params.multipath_jumps):
            if t >= ts and (not self._jump_used[i] or t < ts + self.params.multipath_duration_s):
                self._jump_used[i] = True
                dx += jx
                dy += jy
        return dx, dy

    def measure(self, t: float, e: float, n: float, rng: np.random.Generator) -> NavSatFix | None:
        p = self.params
        z = rng.standard_normal(3)
        tau = p.correlation_time_s
        if self._u is None or tau <= 0 or self._last_t is None:
            self._u = z
        else:
            phi = math.exp(-max(t - self._last_t, 0.0) / tau)
            self._u = phi * self._u + math.sqrt(1.0 - phi * phi) * z
        self._last_t = t
        jx, jy = self.multipath_offset(t)
        if self.in_outage(t):
            if not p.publish_no_fix_in_outage:
                return None
            return NavSatFix(
                header=Header(t, p.frame_id),
                status=NavSatFix.STATUS_NO_FIX,
                service=1,
                latitude=math.nan,
                longitude=math.nan,
                altitude=math.nan,
                position_covariance=np.zeros(9),
                position_covariance_type=NavSatFix.COVARIANCE_TYPE_UNKNOWN,
            )
        s = p.sigma_m * self.sigma_multiplier(t)
        sv = s * p.vertical_sigma_factor
        u = self._u
        lat, lon, alt = self.frame.to_geodetic(e + s * u[0] + jx, n + s * u[1] + jy, sv * u[2])
        return NavSatFix(
            header=Header(t, p.frame_id),
            status=NavSatFix.STATUS_FIX,
            service=1,
            latitude=lat,
            longitude=lon,
            altitude=alt,
            position_covariance=np.array([s * s, 0.0, 0.0, 0.0, s * s, 0.0, 0.0, 0.0, sv * sv]),
            position_covariance_type=NavSatFix.COVARIANCE_TYPE_DIAGONAL_KNOWN,
        )
