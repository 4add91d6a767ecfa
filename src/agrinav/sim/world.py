"""The simulated world: one field, one vehicle, five sensor streams, deterministic per seed.

Seeding: ``SeedSequence(seed).spawn(5)`` gives, in this fixed order, the field generator and the
LiDAR, IMU, odometry and GNSS generators. Each stream draws only from its own generator, a fixed
number of values per message, so changing one sensor's rate (or the GNSS outage schedule) does
not change any other stream's noise.

Time: every query (``scan(t)``, ``imu(t)``, ...) first advances the vehicle to t; queries must come
in non-decreasing time order (the executor guarantees this). ``set_cmd`` applies from the current
time (or from ``t`` if given, after advancing to it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from dataclasses import field as dc_field

import numpy as np

from agrinav.config import check, validate
from agrinav.msgs.types import (
    Header,
    Imu,
    LaserScan,
    NavSatFix,
    Odometry,
    Point,
    Pose,
    PoseWithCovariance,
    PoseWithCovarianceStamped,
    Quaternion,
)
from agrinav.sim.field import Field, FieldParams
from agrinav.sim.sensors import (
    GnssParams,
    GnssSensor,
    ImuParams,
    ImuSensor,
    LidarParams,
    LidarSensor,
    OdomParams,
    OdomSensor,
)
from agrinav.sim.vehicle import Vehicle, VehicleParams


@dataclass
class WorldParams:
    """Everything the simulator needs (a scenario's ``world:`` section)."""

    field: FieldParams = dc_field(default_factory=FieldParams)
    vehicle: VehicleParams = dc_field(default_factory=VehicleParams)
    lidar: LidarParams = dc_field(default_factory=LidarParams)
    imu: ImuParams = dc_field(default_factory=ImuParams)
    odom: OdomParams = dc_field(default_factory=OdomParams)
    gnss: GnssParams = dc_field(default_factory=GnssParams)
    truth_rate_hz: float = 20.0  # /ground_truth/pose messages per second (Hz); metrics interpolate between them
    truth_phase_s: float = 0.009  # time of the first ground-truth message after start (s)
    truth_frame_id: str = "map"  # frame of /ground_truth/pose

    def validate(self) -> None:
        check(self.truth_rate_hz > 0, "truth_rate_hz", "must be > 0")
        check(0.0 <= self.truth_phase_s < 1.0 / self.truth_rate_hz, "truth_phase_s", "must be in [0, 1 / truth_rate_hz)")


class World:
    """Field + vehicle + sensors. ``World(params, seed)``; same seed and params -> same messages."""

    def __init__(self, params: WorldParams | None = None, seed: int = 0):
        self.params = p = params if params is not None else WorldParams()
        validate(p)
        self.seed = seed
        ss = np.random.SeedSequence(seed)
        g_field, g_lidar, g_imu, g_odom, g_gnss = (np.random.default_rng(c) for c in ss.spawn(5))
        self.field = Field.generate(p.field, g_field)
        self.vehicle = Vehicle(p.vehicle)
        self.lidar = LidarSensor.from_field(p.lidar, self.field)
        self.imu_sensor = ImuSensor(p.imu)
        self.odom_sensor = OdomSensor(p.odom)
        self.gnss_sensor = GnssSensor(p.gnss)
        self._rng_lidar, self._rng_imu, self._rng_odom, self._rng_gnss = g_lidar, g_imu, g_odom, g_gnss
        self._truth_cov = np.zeros(36)

    # -- time and command
    @property
    def t(self) -> float:
        return self.vehicle.t

    def advance(self, t: float) -> None:
        """Move the vehicle to time ``t`` (s, >= the current time)."""
        self.vehicle.advance(t)

    def set_cmd(self, v: float, w: float, t: float | None = None) -> None:
        """Command wheel speed v (m/s) and yaw rate w (rad/s) from time t (default: now)."""
        if t is not None:
            self.vehicle.advance(t)
        self.vehicle.set_cmd(v, w)

    # -- sensors
    def scan(self, t: float) -> LaserScan:
        self.vehicle.advance(t)
        veh = self.vehicle
        return self.lidar.measure(t, veh.x, veh.y, veh.yaw, self._rng_lidar)

    def imu(self, t: float) -> Imu:
        self.vehicle.advance(t)
        veh = self.vehicle
        r = veh.yaw_rate
        return self.imu_sensor.measure(t, veh.yaw, r, veh.ground_accel(), veh.ground_speed * r, self._rng_imu)

    def odom(self, t: float) -> Odometry:
        self.vehicle.advance(t)
        return self.odom_sensor.measure(t, self.vehicle.wheel_speed, self.vehicle.wheel_yaw_rate, self._rng_odom)

    def fix(self, t: float) -> NavSatFix | None:
        """A GNSS fix at t, or None inside an outage (unless gnss.publish_no_fix_in_outage)."""
        self.vehicle.advance(t)
        return self.gnss_sensor.measure(t, self.vehicle.x, self.vehicle.y, self._rng_gnss)

    def ground_truth(self, t: float) -> PoseWithCovarianceStamped:
        """True base_link pose in ``map`` at t (covariance zero)."""
        self.vehicle.advance(t)
        veh = self.vehicle
        yaw = veh.yaw
        return PoseWithCovarianceStamped(
            header=Header(t, self.params.truth_frame_id),
            pose=PoseWithCovariance(
                Pose(Point(veh.x, veh.y, 0.0), Quaternion(0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))),
                self._truth_cov.copy(),
            ),
        )

    # -- evaluation helpers
    def corridor_error(self, t: float | None = None) -> tuple[float, float]:
        """True (lateral_offset_m, heading_error_rad) of base_link relative to the corridor centreline.

        lateral_offset_m: + = vehicle left of the centreline (RowCenterline convention);
        heading_error_rad: vehicle heading minus centreline direction, wrapped to (-pi, pi].
        """
        if t is not None:
            self.vehicle.advance(t)
        d, h = self.field.corridor_offset(self.vehicle.x, self.vehicle.y)
        e = self.vehicle.yaw - h
        return d, math.atan2(math.sin(e), math.cos(e))

    def progress(self) -> float:
        """Corridor arc length s of the vehicle now (m)."""
        s, _d, _h = self.field.corridor_coordinates(self.vehicle.x, self.vehicle.y)
        return s
