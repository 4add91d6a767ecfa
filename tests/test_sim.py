"""Tests of the field / vehicle / sensor simulator (agrinav.sim)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agrinav.config import ConfigError, from_dict
from agrinav.msgs.types import NavSatFix, Twist, yaw_from_quaternion
from agrinav.runtime.executor import Executor
from agrinav.runtime.node import Node, Recorder
from agrinav.sim.field import KIND_CROP, KIND_WEED, Field, FieldParams
from agrinav.sim.node import SimulatorNode
from agrinav.sim.sensors import (
    GnssParams,
    GnssSensor,
    LidarParams,
    LidarSensor,
    cast_rays,
)
from agrinav.sim.vehicle import Vehicle, VehicleParams
from agrinav.sim.world import World, WorldParams

# ------------------------------------------------------------------ helpers


def _lidar_one_plant(px, py, r=0.1, h=0.45, **kw):
    p = LidarParams(beams=1081, fov_deg=270.0, range_noise_m=0.0, dropout_prob=0.0, **kw)  # 0.25 deg steps
    return LidarSensor(p, np.array([px]), np.array([py]), np.array([r]), np.array([h])), p


def _run(world: World, t_end: float, extra: list[Node] = ()):
    ex = Executor()
    sim = ex.add_node(SimulatorNode(world))
    for n in extra:
        ex.add_node(n)
    got: dict[str, list] = {}
    for topic in ("/scan", "/imu", "/odom", "/fix", "/ground_truth/pose"):
        ex.tap(topic, lambda m, topic=topic: got.setdefault(topic, []).append(m))
    ex.run_until(t_end)
    return ex, sim, got


def _fix_enu(world: World, msg: NavSatFix):
    return world.gnss_sensor.frame.to_enu(msg.latitude, msg.longitude, msg.altitude)


# ------------------------------------------------------------------ determinism


def test_same_seed_same_messages_and_streams_are_independent():
    def record(params, seed):
        w = World(params, seed)
        out = []
        for k in range(30):
            t = 0.1 * k + 0.001
            out.append(
                (
                    w.scan(t).ranges.copy(),
                    w.imu(t).angular_velocity.z,
                    w.odom(t).twist.twist.linear.x,
                    w.fix(t).latitude if k % 10 == 0 else None,
                )
            )
        return out

    a = record(WorldParams(), 7)
    b = record(WorldParams(), 7)
    c = record(WorldParams(), 8)
    for ma, mb in zip(a, b):
        np.testing.assert_array_equal(ma[0], mb[0])
        assert ma[1:] == mb[1:]
    assert any(not np.array_equal(ma[0], mc[0]) for ma, mc in zip(a, c))
    assert a[3][1] != c[3][1]

    # a faster LiDAR, scanning between IMU samples, changes nothing in the IMU stream
    w1, w2 = World(WorldParams(), 3), World(WorldParams(lidar=LidarParams(rate_hz=40.0)), 3)
    imu1 = [w1.imu(0.02 * k).angular_velocity.z for k in range(50)]
    imu2 = []
    for k in range(50):
        w2.scan(0.02 * k)
        imu2.append(w2.imu(0.02 * k).angular_velocity.z)
        w2.scan(0.02 * k + 0.01)
    assert imu1 == imu2


# ------------------------------------------------------------------ field


def test_field_rows_and_weeds():
    f = Field.generate(FieldParams(), seed=0)
    crop = f.kind == KIND_CROP
    assert set(np.unique(f.row[crop])) == set(range(6))
    assert np.all(f.row[~crop] == -1) and np.all(f.kind[~crop] == KIND_WEED)
    d, _h = f.corridor_offset(f.plants_x, f.plants_y)
    left = f.row == f.left_row_index
    right = f.row == f.right_row_index
    assert abs(np.mean(d[left]) - 0.38) < 0.005 and abs(np.mean(d[right]) + 0.38) < 0.005
    # hills 0.15 m apart over 40 m (267 places), 5 % missing
    n_row = np.sum(left)
    assert abs(n_row - 267 * 0.95) < 4 * math.sqrt(267 * 0.05)
    # weeds: density 1 / m^2 over 5 bands x 40 m x (0.76 - 0.1) m
    n_w = np.sum(~crop)
    assert abs(n_w - 132) < 4 * math.sqrt(132)
    offs = np.abs(d[~crop][:, None] - f.row_offsets_m[None, :]).min(axis=1)
    assert offs.min() >= 0.05 - 1e-9
    h = f.height[~crop]
    assert h.min() >= 0.05 and h.max() <= 0.35


def test_gap_removes_crop_only():
    f = Field.generate(FieldParams(gap_start_m=10.0, gap_length_m=2.0, weed_density_per_m2=5.0), seed=1)
    s, _d, _h = f.corridor_coordinates(f.plants_x, f.plants_y)
    crop = f.kind == KIND_CROP
    in_gap = (s > 10.05) & (s < 11.95)
    assert not np.any(crop & in_gap)
    assert np.any(~crop & in_gap)
    assert np.any(crop & (s > 12.05) & (s < 13.0))


def test_curved_corridor_offset():
    fp = FieldParams(row_curvature_radius_m=20.0)
    f = Field.generate(fp, seed=0)
    s = np.linspace(-2.0, 38.0, 41)
    x, y, hd = f.corridor_point(s)
    d0, h0 = f.corridor_offset(x, y)
    np.testing.assert_allclose(d0, 0.0, atol=1e-9)
    np.testing.assert_allclose(h0, s / 20.0, atol=1e-12)
    np.testing.assert_allclose(hd, s / 20.0, atol=1e-12)
    # the arc of radius 20 about (0, 20): a quarter turn at s = 10 pi
    xq, yq, hq = f.corridor_point(10 * math.pi)
    assert xq == pytest.approx(20.0) and yq == pytest.approx(20.0) and hq == pytest.approx(math.pi / 2)
    # a point displaced 0.3 m left (towards the centre) of the centreline at s = 15
    xs, ys, hs = f.corridor_point(15.0)
    px, py = xs - 0.3 * math.sin(hs), ys + 0.3 * math.cos(hs)
    d1, h1 = f.corridor_offset(px, py)
    assert d1 == pytest.approx(0.3, abs=1e-9) and h1 == pytest.approx(15.0 / 20.0, abs=1e-12)
    assert math.hypot(px, py - 20.0) == pytest.approx(19.7)
    # hills of the central rows sit at +/- spacing/2 all along the arc
    dl, _ = f.corridor_offset(f.plants_x[f.row == f.left_row_index], f.plants_y[f.row == f.left_row_index])
    assert abs(np.mean(dl) - 0.38) < 0.005 and np.std(dl) < 0.03


def test_straight_corridor_offset_and_point():
    f = Field.generate(FieldParams(), seed=0)
    assert f.corridor_offset(3.0, -0.2) == (pytest.approx(-0.2), pytest.approx(0.0))
    assert f.corridor_point(5.0) == (pytest.approx(5.0), pytest.approx(0.0), pytest.approx(0.0))


def test_validate_rejects_bad_field():
    with pytest.raises(ConfigError) as e:
        FieldParams(row_spacing_m=-0.76).validate()
    assert e.value.key == "row_spacing_m"
    with pytest.raises(ConfigError) as e:
        from_dict(WorldParams, {"field": {"row_spacing_m": -1.0}})
    assert e.value.key == "field.row_spacing_m"
    with pytest.raises(ConfigError) as e:
        FieldParams(row_curvature_radius_m=1.0).validate()
    assert e.value.key == "row_curvature_radius_m"
    with pytest.raises(ConfigError) as e:
        World(WorldParams(gnss=GnssParams(outages=[(35.0, 15.0)])))
    assert e.value.key == "gnss.outages[0]"


# ------------------------------------------------------------------ LiDAR


def test_ray_cast_single_plant_hand_computed():
    lid, p = _lidar_one_plant(3.0, 0.0, r=0.1)
    assert p.angle_increment == pytest.approx(math.radians(0.25))
    scan = lid.measure(1.5, 0.0, 0.0, 0.0, np.random.default_rng(0))
    r = scan.ranges
    assert scan.header.stamp == 1.5 and scan.angle_min == pytest.approx(-math.radians(135))
    assert scan.angle_max == pytest.approx(math.radians(135))
    assert r[540] == pytest.approx(2.9, abs=1e-12)  # beam 540 points straight ahead
    # beam 541 at 0.25 deg: 3 cos(d) - sqrt(0.1^2 - 9 sin^2(d))
    dl = math.radians(0.25)
    assert r[541] == pytest.approx(3 * math.cos(dl) - math.sqrt(0.01 - 9 * math.sin(dl) ** 2), abs=1e-12)
    assert r[541] == pytest.approx(2.90083, abs=1e-5)
    # half width asin(0.1 / 3) = 1.910 deg: beams 540 +/- 7 hit, nothing else
    hit = np.flatnonzero(np.isfinite(r))
    assert hit.tolist() == list(range(533, 548))
    assert np.all(np.isinf(r[~np.isfinite(r)]) & (r[~np.isfinite(r)] > 0))


def test_ray_cast_pose_and_mount_offset():
    # vehicle at (1, 1) heading north; plant 2 m north of it -> straight ahead
    lid, _ = _lidar_one_plant(1.0, 3.0, r=0.1)
    r = lid.true_ranges(1.0, 1.0, math.pi / 2)
    assert r[540] == pytest.approx(1.9, abs=1e-12)
    # a plant to the vehicle's left: bearing +90 deg = beam 540 + 360
    r = lid.true_ranges(1.0, 3.0 - 1.5, 0.0)
    assert np.argmin(r) == 900 and r[900] == pytest.approx(1.4, abs=1e-12)
    lid2, _ = _lidar_one_plant(3.0, 0.0, r=0.1, mount_x_m=0.5)
    assert lid2.true_ranges(0.0, 0.0, 0.0)[540] == pytest.approx(2.4, abs=1e-12)


def test_short_plants_are_invisible_to_the_2d_lidar():
    lid, _ = _lidar_one_plant(2.0, 0.0, r=0.1, h=0.15)  # below the 0.2 m scan plane
    assert np.all(np.isinf(lid.true_ranges(0.0, 0.0, 0.0)))
    lid, _ = _lidar_one_plant(2.0, 0.0, r=0.1, h=0.25)
    assert np.isfinite(lid.true_ranges(0.0, 0.0, 0.0)).sum() > 0


def test_near_plant_occludes_far_plant():
    # near: D = 1, r = 0.1 (half width 5.74 deg); far: D = 3, r = 0.6 (half width 11.54 deg)
    r = cast_rays(
        np.array([1.0, 3.0]), np.zeros(2), np.array([0.1, 0.6]), 0.0, 0.0, 0.0, -math.pi / 2, math.pi / 180, 181, 8.0
    )
    assert r[90] == pytest.approx(0.9)  # straight ahead: the near plant
    d8 = math.radians(8.0)
    assert r[98] == pytest.approx(3 * math.cos(d8) - math.sqrt(0.36 - 9 * math.sin(d8) ** 2))  # far one
    assert math.isinf(r[90 + 12]) and math.isinf(r[90 - 12])


def _brute_force(cx, cy, cr, yaw, amin, inc, n, rmax):
    """Per beam, per circle: solve |t u - c| = r for the smallest t > 0.

    Returns (ranges, tangent): ``tangent`` marks beams that graze a circle (discriminant within 1e-9
    of 0), where hit or miss is decided by rounding; they are not compared."""
    out = np.full(n, np.inf)
    tangent = np.zeros(n, bool)
    for i in range(n):
        a = yaw + amin + i * inc
        ux, uy = math.cos(a), math.sin(a)
        for x, y, r in zip(cx, cy, cr):
            b = x * ux + y * uy
            disc = b * b - (x * x + y * y - r * r)
            tangent[i] |= abs(disc) < 1e-9 and b > 0
            if disc >= 0 and b > 0:
                out[i] = min(out[i], b - math.sqrt(disc))
    out[out > rmax] = np.inf
    return out, tangent


@settings(max_examples=25, deadline=None)
@given(
    pts=st.lists(st.tuples(st.floats(-7, 7), st.floats(-7, 7), st.floats(0.02, 0.4)), min_size=1, max_size=12),
    yaw=st.floats(-math.pi, math.pi),
    fov=st.sampled_from([90.0, 270.0, 360.0]),
)
def test_ray_cast_matches_brute_force(pts, yaw, fov):
    pts = [p for p in pts if math.hypot(p[0], p[1]) > p[2] + 0.01]  # the sensor is outside every plant
    if not pts:
        return
    cx, cy, cr = (np.array(v, float) for v in zip(*pts))
    lp = LidarParams(beams=181, fov_deg=fov)
    got = cast_rays(cx, cy, cr, 0.0, 0.0, yaw, lp.angle_min, lp.angle_increment, lp.beams, 8.0)
    got[got > 8.0] = np.inf
    want, tangent = _brute_force(cx, cy, cr, yaw, lp.angle_min, lp.angle_increment, lp.beams, 8.0)
    np.testing.assert_allclose(got[~tangent], want[~tangent], atol=1e-9)


def test_lidar_noise_and_dropout_statistics():
    w = World(WorldParams(), seed=5)
    truth = w.lidar.true_ranges(5.0, 0.0, 0.0)
    hit = np.isfinite(truth)
    rng = np.random.default_rng(11)
    errs, drops, n_hit = [], 0, 0
    for _ in range(60):
        z = w.lidar.measure(0.0, 5.0, 0.0, 0.0, rng).ranges
        drops += int(np.sum(np.isinf(z[hit])))
        n_hit += int(hit.sum())
        ok = hit & np.isfinite(z)
        errs.append(z[ok] - truth[ok])
        assert np.all(np.isinf(z[~hit]))
    e = np.concatenate(errs)
    assert abs(np.std(e) - 0.01) < 0.001 and abs(np.mean(e)) < 0.0005
    rate = drops / n_hit
    assert 0.007 < rate < 0.013


# ------------------------------------------------------------------ IMU / odom / vehicle


def test_imu_noise_and_orientation():
    w = World(WorldParams(), seed=2)
    msgs = [w.imu(0.02 * k) for k in range(1500)]
    yaw = np.array([yaw_from_quaternion(m.orientation) for m in msgs])
    assert abs(np.std(yaw) - 0.01) < 0.001 and abs(np.mean(yaw)) < 0.001
    assert msgs[0].orientation_covariance[0] == pytest.approx(1e-4)
    assert msgs[0].angular_velocity_covariance[8] == pytest.approx(0.005**2)
    assert msgs[0].linear_acceleration.z == pytest.approx(9.80665)


def test_slip_ground_speed_and_odom_reports_wheel_speed():
    vp = VehicleParams(speed_mps=0.5, wheel_slip=0.2, slip_start_s=2.0)
    w = World(WorldParams(vehicle=vp), seed=4)
    w.advance(2.0)
    x_before = w.vehicle.x
    assert x_before == pytest.approx(1.0)
    odo = []
    for k in range(1, 201):
        odo.append(w.odom(2.0 + 0.05 * k).twist.twist.linear.x)
    veh = w.vehicle
    assert veh.wheel_speed == pytest.approx(0.5)
    assert veh.ground_speed == pytest.approx(0.8 * 0.5)
    assert veh.x - x_before == pytest.approx(0.8 * 0.5 * 10.0, abs=1e-9)
    assert np.mean(odo) == pytest.approx(0.5, abs=0.01)  # wheel speed, slip is invisible
    # a gyro sees the true (slipping) yaw rate, the odometry the wheel one
    w.set_cmd(0.5, 0.2)
    w.advance(w.t + 2.0)
    assert w.vehicle.yaw_rate == pytest.approx(0.8 * 0.2) and w.vehicle.wheel_yaw_rate == pytest.approx(0.2)


def test_vehicle_acceleration_limits_and_exact_integration():
    v = Vehicle(VehicleParams(speed_mps=0.3))
    v.set_cmd(1.0, 0.0)
    v.advance(0.5)
    assert v.v == pytest.approx(0.55) and v.x == pytest.approx(0.3 * 0.5 + 0.5 * 0.5 * 0.5**2)
    v.set_cmd(5.0, 3.0)  # clipped to the limits
    assert v.v_cmd == 1.0 and v.w_cmd == 0.5
    # constant turn: the arc of radius v / w, however often advance() is called
    a = Vehicle(VehicleParams(speed_mps=0.4, max_yaw_accel_rps2=1e9))
    a.set_cmd(0.4, 0.2)
    for k in range(1, 501):
        a.advance(k * 0.0317)
    T, R = a.t, 2.0
    assert a.x == pytest.approx(R * math.sin(0.2 * T), abs=1e-7)
    assert a.y == pytest.approx(R * (1 - math.cos(0.2 * T)), abs=1e-7)
    b = Vehicle(VehicleParams(speed_mps=0.3))
    c = Vehicle(VehicleParams(speed_mps=0.3))
    b.set_cmd(0.9, -0.4)
    c.set_cmd(0.9, -0.4)
    for k in range(1, 401):
        b.advance(k * 0.0125)
    c.advance(5.0)
    assert (b.x, b.y, b.yaw) == pytest.approx((c.x, c.y, c.yaw), abs=1e-12)
    with pytest.raises(ValueError):
        c.advance(4.0)


def test_initial_offset_and_cmd_timeout():
    vp = VehicleParams(initial_lateral_offset_m=0.1, initial_heading_error_rad=0.05, cmd_timeout_s=1.0)
    w = World(WorldParams(vehicle=vp), seed=0)
    d, he = w.corridor_error()
    assert d == pytest.approx(0.1) and he == pytest.approx(0.05)
    w.advance(1.0 + 0.3 / 0.5 + 0.5)
    assert w.vehicle.v == 0.0  # no command within 1 s -> decelerated to a stop


# ------------------------------------------------------------------ GNSS


def test_gnss_sigma_from_cep():
    gp = GnssParams(cep_m=0.5)
    g = GnssSensor(gp)
    rng = np.random.default_rng(0)
    enu = []
    for k in range(3000):
        m = g.measure(float(k), 10.0, -3.0, rng)
        enu.append(g.frame.to_enu(m.latitude, m.longitude, m.altitude))
    e = np.array(enu)
    sigma = 0.5 / 1.1774
    assert gp.sigma_m == pytest.approx(sigma)
    assert np.std(e[:, 0]) == pytest.approx(sigma, rel=0.05) and np.std(e[:, 1]) == pytest.approx(sigma, rel=0.05)
    assert np.mean(e[:, 0]) == pytest.approx(10.0, abs=0.03) and np.mean(e[:, 1]) == pytest.approx(-3.0, abs=0.03)
    inside = np.hypot(e[:, 0] - 10.0, e[:, 1] + 3.0) < 0.5
    assert 0.47 < inside.mean() < 0.53  # CEP: half the fixes within 0.5 m
    assert m.position_covariance[0] == pytest.approx(sigma**2) and m.position_covariance[4] == pytest.approx(sigma**2)
    assert m.position_covariance_type == NavSatFix.COVARIANCE_TYPE_DIAGONAL_KNOWN


def test_gnss_outage_produces_no_fixes():
    w = World(WorldParams(gnss=GnssParams(outages=[(15.0, 35.0)])), seed=1)
    _ex, _sim, got = _run(w, 60.0)
    stamps = [m.header.stamp for m in got["/fix"]]
    assert len(stamps) == 40
    assert not any(15.0 <= s < 35.0 for s in stamps)
    assert any(14.0 < s < 15.0 for s in stamps) and any(35.0 <= s < 36.0 for s in stamps)
    # NO_FIX flavour: one message per second, status -1 inside the outage
    w2 = World(WorldParams(gnss=GnssParams(outages=[(15.0, 35.0)], publish_no_fix_in_outage=True)), seed=1)
    _ex, _sim, got2 = _run(w2, 60.0)
    st_ = [(m.header.stamp, m.status) for m in got2["/fix"]]
    assert len(st_) == 60
    assert all((s == NavSatFix.STATUS_NO_FIX) == (15.0 <= t < 35.0) for t, s in st_)
    # the fixes outside the outage are identical in both runs
    a = [(m.latitude, m.longitude) for m in got["/fix"]]
    b = [(m.latitude, m.longitude) for m in got2["/fix"] if m.status == NavSatFix.STATUS_FIX]
    assert a == b


def test_multipath_jump_hits_the_right_fix_with_nominal_covariance():
    gp = GnssParams(cep_m=0.01, multipath_jumps=[(20.3, 5.0, -2.0)])
    w = World(WorldParams(gnss=gp, vehicle=VehicleParams(speed_mps=0.0)), seed=2)
    errs = {}
    for k in range(30):
        t = k + gp.phase_s
        m = w.fix(t)
        e, n, _u = _fix_enu(w, m)
        errs[k] = (e - w.vehicle.x, n - w.vehicle.y, m.position_covariance[0])
    assert errs[21][0] == pytest.approx(5.0, abs=0.05) and errs[21][1] == pytest.approx(-2.0, abs=0.05)
    assert errs[21][2] == pytest.approx((0.01 / 1.1774) ** 2)
    for k in (19, 20, 22, 23):
        assert math.hypot(errs[k][0], errs[k][1]) < 0.05


def test_gnss_degraded_interval_scales_sigma_and_covariance():
    gp = GnssParams(degraded=[(10.0, 20.0, 4.0)])
    g = GnssSensor(gp)
    rng = np.random.default_rng(0)
    m_in = g.measure(15.0, 0.0, 0.0, rng)
    m_out = g.measure(25.0, 0.0, 0.0, rng)
    assert m_in.position_covariance[0] == pytest.approx(16 * m_out.position_covariance[0])


# ------------------------------------------------------------------ node + executor


class _Steer(Node):
    """Publishes a constant left turn after each scan (a stand-in controller)."""

    def __init__(self):
        super().__init__("steer")
        self.pub = self.create_publisher(Twist, "/cmd_vel")
        self.create_subscription(object, "/scan", self._on_scan)

    def _on_scan(self, _msg):
        tw = Twist()
        tw.linear.x = 0.3
        tw.angular.z = 0.1
        self.pub.publish(tw)


def test_node_publishes_right_counts_and_stamps_in_60s():
    w = World(WorldParams(), seed=0)
    ex, sim, got = _run(w, 60.0)
    assert ex.message_counts == {"/scan": 600, "/imu": 3000, "/odom": 1200, "/fix": 60, "/ground_truth/pose": 1200}
    for topic, rate, phase in (("/scan", 10, 0.005), ("/imu", 50, 0.001), ("/odom", 20, 0.003), ("/fix", 1, 0.007)):
        st_ = np.array([m.header.stamp for m in got[topic]])
        np.testing.assert_allclose(st_, phase + np.arange(st_.size) / rate, atol=1e-9)
    truth = got["/ground_truth/pose"][-1]
    assert truth.header.frame_id == "map"
    assert truth.pose.pose.position.x == pytest.approx(0.3 * truth.header.stamp, abs=1e-9)
    assert sim.cmd_count == 0


def test_node_follows_cmd_vel_and_works_with_recorder():
    w = World(WorldParams(), seed=0)
    _ex, sim, got = _run(w, 10.0, extra=[_Steer()])
    assert sim.cmd_count == 100
    last = got["/ground_truth/pose"][-1]
    yaw = yaw_from_quaternion(last.pose.pose.orientation)
    # turning from the first scan (t = 0.005) on; w ramps to 0.1 rad/s at 1 rad/s^2 (loses 0.005 rad)
    assert yaw == pytest.approx(0.1 * (last.header.stamp - 0.005) - 0.5 * 0.1 * 0.1, abs=1e-9)
    # without a transport that takes start_s, the node falls back to the plain Node timers
    rec = Recorder()
    node = SimulatorNode(World(WorldParams(), seed=0))
    node.attach(rec)
    assert [round(p, 6) for p, _cb in rec.timers] == [0.1, 0.02, 0.05, 1.0, 0.05]
    rec.t = 0.5
    for _p, cb in rec.timers:
        cb()
    assert rec.last("/scan").header.stamp == 0.5 and rec.last("/fix").header.stamp == 0.5


def test_params_roundtrip_through_config_loader():
    data = {
        "field": {"row_curvature_radius_m": 25.0, "gap_length_m": 1.0},
        "vehicle": {"wheel_slip": 0.1},
        "lidar": {"beams": 720},
        "gnss": {"outages": [[15, 35]], "multipath_jumps": [[40, 3, 0]], "degraded": [[5, 10, 3]]},
    }
    wp = from_dict(WorldParams, data)
    assert wp.gnss.outages == [(15.0, 35.0)] and wp.lidar.beams == 720
    w = World(wp, seed=0)
    assert w.scan(0.0).ranges.size == 720
    assert dataclasses.asdict(wp)["field"]["row_curvature_radius_m"] == 25.0


def test_ray_cast_grazing_beam_example():
    """The case hypothesis found: a beam exactly tangent to a plant (30 deg to a 0.25 m circle 0.5 m
    away) may hit or miss by rounding; every other beam must agree with the brute force."""
    lp = LidarParams(beams=181, fov_deg=90.0)
    cx, cy, cr = np.array([0.5]), np.array([0.0]), np.array([0.25])
    got = cast_rays(cx, cy, cr, 0.0, 0.0, 0.0, lp.angle_min, lp.angle_increment, lp.beams, 8.0)
    got[got > 8.0] = np.inf
    want, tangent = _brute_force(cx, cy, cr, 0.0, lp.angle_min, lp.angle_increment, lp.beams, 8.0)
    assert tangent.sum() == 2  # +-30 deg
    np.testing.assert_allclose(got[~tangent], want[~tangent], atol=1e-9)
    assert np.isfinite(want[~tangent]).sum() > 100
