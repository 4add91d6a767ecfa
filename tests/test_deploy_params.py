"""Parameters a tractor deployment sets: the map datum, the IMU yaw mode and the cruise speed."""

import math

import numpy as np
import pytest

from agrinav import stack
from agrinav.config import ConfigError
from agrinav.geo import LocalFrame
from agrinav.msgs import Header, Imu, NavSatFix, quaternion_from_yaw, topics
from agrinav.navigation.localization import LocalizationParams
from agrinav.nodes.localization import LocalizationNode
from agrinav.runtime.node import Recorder
from agrinav.scenario import load_scenario

SIM_DATUM = (10.0, 105.7)  # GnssParams' default datum


def _localization(sc, names):
    return stack.build_nodes(sc, names)["localization"]


def test_live_graph_takes_its_datum_from_the_first_fix():
    """Without the simulator in the process (a tractor's drivers), the map origin is the first fix,
    not the simulated receiver's Mekong-delta datum."""
    sc = load_scenario("spec", ["detection.enabled=false"])
    assert _localization(sc, ["navigation"]).frame is None
    assert _localization(sc, ["sim", "navigation"]).frame == sc.gnss.local_frame()


@pytest.mark.parametrize("value,expect", [
    ("first_fix", None),
    ("gnss", LocalFrame(*SIM_DATUM, 2.0)),
    ("35.5,139.25", LocalFrame(35.5, 139.25)),
    (" 35.5, 139.25, 40 ", LocalFrame(35.5, 139.25, 40.0)),
])
def test_map_datum_values(value, expect):
    sc = load_scenario("spec", ["detection.enabled=false", f"map_datum={value}"])
    assert _localization(sc, ["navigation"]).frame == expect
    if value == "gnss":
        assert _localization(sc, ["sim", "navigation"]).frame == expect


@pytest.mark.parametrize("value,why", [
    ("tokyo", "expected auto, first_fix, gnss"), ("35.5 139.25", "expected auto"), ("95,10", "latitude 95.0"),
    ("10,190", "longitude 190.0"), ("nan,1", "expected auto"), ("1,2,3,4", "expected auto"),
])
def test_bad_map_datum_names_the_key(value, why):
    with pytest.raises(ConfigError) as e:
        load_scenario("spec", [f"map_datum={value}"])
    assert e.value.key == "map_datum" and why in str(e.value)


@pytest.mark.parametrize("value", ["first_fix", "35.5,139.25"])
def test_a_datum_other_than_the_simulators_is_refused_next_to_the_simulator(value):
    """The simulator's truth, the metrics and the spray log are in its own map frame."""
    sc = load_scenario("spec", ["detection.enabled=false", f"map_datum={value}"])
    with pytest.raises(ConfigError) as e:
        stack.build_nodes(sc, ["sim", "navigation"])
    assert e.value.key == "map_datum"
    assert stack.build_nodes(sc, ["simulator"])  # no localization here: nothing to disagree with


def test_configured_datum_is_used_for_the_first_fix():
    """map_datum=LAT,LON: a live graph's fixes are placed about that datum, not about the first fix."""
    frame = LocalFrame(35.5, 139.25)
    node = _localization(load_scenario("spec", ["detection.enabled=false", "map_datum=35.5,139.25"]),
                         ["navigation"])
    rec = Recorder()
    node.attach(rec)
    lat, lon, alt = frame.to_geodetic(12.0, -3.0, 0.0)
    f = NavSatFix(header=Header(0.1, "gnss_link"), latitude=lat, longitude=lon, altitude=alt)
    f.position_covariance[:] = np.diag([0.18, 0.18, 0.72]).ravel()
    rec.feed(topics.FIX, f)
    assert node.frame == frame
    _t, e, n, _accepted = node.fix_log[-1]
    assert math.isclose(e, 12.0, abs_tol=1e-6) and math.isclose(n, -3.0, abs_tol=1e-6)


def _imu(t, yaw):
    m = Imu(header=Header(t, "imu_link"), orientation=quaternion_from_yaw(yaw))
    m.orientation_covariance[:] = np.diag([1e-4] * 3).ravel()
    m.angular_velocity_covariance[:] = np.diag([2.5e-5] * 3).ravel()
    return m


@pytest.mark.parametrize("mode", ["absolute", "rate"])
def test_imu_yaw_mode(mode):
    """absolute: every AHRS yaw is fused, so a yaw that jumps to 1 rad pulls the heading there;
    rate: the first yaw initialises the heading and later yaws are ignored (the gyro says 0 rad/s)."""
    node = LocalizationNode(LocalizationParams(imu_yaw_mode=mode))
    rec = Recorder()
    node.attach(rec)
    t = 0.0
    for k in range(100):
        t = 0.02 * k
        rec.t = t
        rec.feed(topics.IMU, _imu(t, 0.3 if k < 10 else 1.0))
    heading = node.ekf.state[2]
    if mode == "absolute":
        assert heading > 0.8
    else:
        assert abs(heading - 0.3) < 0.02


def test_rate_mode_waits_for_a_yaw_the_filter_accepts():
    """A refused first yaw (a non-finite orientation) does not count as the initial heading."""
    node = LocalizationNode(LocalizationParams(imu_yaw_mode="rate"))
    rec = Recorder()
    node.attach(rec)
    rec.t = 0.02
    nan = _imu(0.02, 0.3)
    nan.orientation.z = math.nan
    rec.feed(topics.IMU, nan)
    for k in range(2, 60):
        rec.t = 0.02 * k
        rec.feed(topics.IMU, _imu(rec.t, 1.0 if k < 10 else 0.2))
    assert abs(node.ekf.state[2] - 1.0) < 0.02  # set by the first accepted yaw (1.0), later yaws ignored


def test_imu_yaw_mode_is_checked():
    with pytest.raises(ConfigError) as e:
        load_scenario("spec", ["localization.imu_yaw_mode=magnetic"])
    assert e.value.key == "localization.imu_yaw_mode" and "must be absolute or rate" in str(e.value)


def test_replay_refuses_the_live_yaw_mode():
    """Replay has its own yaw_mode (with the GNSS-track offset); the node's would silently override it."""
    from agrinav import config
    from agrinav.replay import ReplayParams

    p = ReplayParams()
    p.localization.imu_yaw_mode = "rate"
    with pytest.raises(ConfigError, match="yaw_mode"):
        config.validate(p)


def test_cruise_speed_follows_the_vehicle_unless_given():
    assert load_scenario("spec", ["vehicle.speed_mps=0.5"]).control.speed_mps == 0.5
    sc = load_scenario("spec", ["vehicle.speed_mps=0.5", "control.speed_mps=0.33"])
    assert sc.control.speed_mps == 0.33 and sc.vehicle.speed_mps == 0.5


def test_the_tractor_example_builds_the_live_stack():
    """ros2/tractor_example.yaml (DDS.md's checklist as a file) loads and builds the graph without the
    simulator: first-fix datum, the camera size given to the detector, the keys it sets applied."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "ros2" / "tractor_example.yaml"
    sc = load_scenario(str(path), ["camera.width=320", "camera.height=240"])
    assert sc.rows.expected_row_spacing_m == 0.76 and sc.row_tracker.default_row_width_m == 0.76
    nodes = stack.build_nodes(sc, ["stack"])
    assert set(nodes) == {"row_detection", "localization", "centerline", "weed_detection", "spray"}
    assert nodes["localization"].frame is None
    assert nodes["weed_detection"].image_size == (320, 240)
    assert nodes["centerline"].params.speed_mps == 0.3
