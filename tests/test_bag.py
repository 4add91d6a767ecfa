"""Bag transport: converters, BagRecorder -> BagPlayer round trips, ordering, masking, real-data replay."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import real_data
from messages import assert_same, sample_messages
from hypothesis import given, settings
from hypothesis import strategies as st

from agrinav.msgs import types as T
from agrinav.nodes.localization import LocalizationNode
from agrinav.runtime import bag as B
from agrinav.runtime.executor import Executor


def record(path: Path, batches: list[tuple[float, dict]], storage: str = "mcap") -> None:
    """Publish each batch {topic: msg} at its time on a fresh executor and record every topic."""
    ex = Executor()
    topics = sorted({t for _, msgs in batches for t in msgs})
    rec = B.BagRecorder(ex, path, topics, storage=storage)
    for t, msgs in batches:
        ex.schedule(t, lambda msgs=msgs: [ex.publish(k, v) for k, v in msgs.items()])
    ex.run_until(max(t for t, _ in batches) + 1.0)
    rec.close()


def play(path, topic_map=None, **kw) -> tuple[dict[str, list], B.BagPlayer, Executor]:
    """Play ``path`` with absolute times (t0=0) and collect (executor time, msg) per topic."""
    ex = Executor()
    got: dict[str, list] = {}
    player = B.BagPlayer(path, topic_map, t0=kw.pop("t0", 0.0), **kw)
    topics = set(topic_map.values()) if topic_map else set(B.default_topic_types()) | {"/a", "/b", "/x"}
    for tp in topics:
        ex.tap(tp, lambda m, tp=tp: got.setdefault(tp, []).append((ex.now(), m)))
    player.run(ex)
    return got, player, ex


# ---------------------------------------------------------------- converters


@settings(max_examples=200, deadline=None)
@given(st.floats(min_value=-1e6, max_value=4e9, allow_nan=False))
def test_stamp_round_trip(t):
    sec, nsec = B.s_to_stamp(t)
    assert 0 <= nsec < 1_000_000_000
    back = sec + nsec * 1e-9
    assert abs(back - t) <= 1e-9 + 4e-16 * abs(t)


def test_typestore_has_our_types_with_the_dataclass_fields():
    ts = B.typestore()
    for cls in (T.CropRowState, T.RowCenterline, T.GnssStatus, T.SprayCommand, T.RowLine):
        name = f"agrinav_msgs/msg/{cls.__name__}"
        ros_fields = [f for f in ts.types[name].__dataclass_fields__ if f != "__msgtype__"
                      and not f.isupper()]
        assert ros_fields == [f.name for f in dataclasses.fields(cls)], name
    assert "vision_msgs/msg/Detection2DArray" in ts.types
    assert ts.types["agrinav_msgs/msg/GnssStatus"].OUTAGE == T.GnssStatus.OUTAGE


def test_to_ros_from_ros_each_type():
    rng = np.random.default_rng(0)
    for topic, msg in sample_messages(12.25, rng).items():
        ros, name = B.to_ros(msg)
        assert name == B.ROS_TYPE[type(msg)]
        ts = B.typestore()
        back = B.from_ros(ts.deserialize_cdr(ts.serialize_cdr(ros, name), name), name)
        assert_same(msg, back, topic)


def test_image_encodings_convert_to_rgb8():
    ts = B.typestore()
    Img = ts.types["sensor_msgs/msg/Image"]
    hdr = B._Builder(ts).header(T.Header(1.0, "cam"))
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    bgr = rgb[:, :, ::-1]
    padded = np.zeros((2, 12), np.uint8)
    padded[:, :9] = bgr.reshape(2, 9)
    m = B.from_ros(Img(header=hdr, height=2, width=3, encoding="bgr8", is_bigendian=0, step=12,
                       data=padded.reshape(-1)), "sensor_msgs/msg/Image")
    assert np.array_equal(m.data, rgb) and m.encoding == "rgb8"
    mono = B.from_ros(Img(header=hdr, height=2, width=3, encoding="mono8", is_bigendian=0, step=3,
                          data=np.arange(6, dtype=np.uint8)), "sensor_msgs/msg/Image")
    assert mono.data.shape == (2, 3, 3) and np.array_equal(mono.data[:, :, 1], np.arange(6).reshape(2, 3))
    with pytest.raises(B.UnsupportedMessage):
        B.from_ros(Img(header=hdr, height=2, width=3, encoding="16UC1", is_bigendian=0, step=6,
                       data=np.zeros(12, np.uint8)), "sensor_msgs/msg/Image")


def test_imu_to_base_husky_mounting():
    """R = Rz(-90 deg) Rx(+90 deg): imu x = -y_base, imu y = +z_base (up), imu z = -x_base; gravity -> base +z.

    (The data README's "imu x = -z_base" is a typo: x and y cannot both map to z.)
    """
    hook = B.imu_to_base(B.HUSKY_IMU_MOUNT)
    cov = np.diag([1.0, 2.0, 3.0]).reshape(-1)
    m = T.Imu(T.Header(1.0, "imu_link"), T.Quaternion(*B.HUSKY_IMU_MOUNT), cov, T.Vector3(0.0, 0.0, 0.5), cov.copy(),
              T.Vector3(0.0, 9.81, 0.0), cov.copy())
    b = hook(m)
    assert b.header.frame_id == "base_link" and b.header.stamp == 1.0
    assert np.allclose([b.linear_acceleration.x, b.linear_acceleration.y, b.linear_acceleration.z], [0, 0, 9.81])
    assert np.allclose([b.angular_velocity.x, b.angular_velocity.y, b.angular_velocity.z], [-0.5, 0, 0])
    q = b.orientation  # the IMU reports its mounting rotation: base_link is aligned with the world
    assert abs(abs(q.w) - 1.0) < 1e-12
    # variance on imu z (3) goes to base x, imu x (1) to base y, imu y (2) to base z
    assert np.allclose(np.diag(b.angular_velocity_covariance.reshape(3, 3)), [3.0, 1.0, 2.0])
    m.angular_velocity = T.Vector3(0.2, 0.0, 0.0)
    assert np.allclose([hook(m).angular_velocity.x, hook(m).angular_velocity.y], [0.0, -0.2])
    m.orientation_covariance = np.array([-1.0] + [0.0] * 8)
    assert hook(m).orientation_covariance[0] == -1.0


# ---------------------------------------------------------------- recorder -> player round trips


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_round_trip_every_type(tmp_path, storage):
    rng = np.random.default_rng(1)
    times = [10.0, 10.5, 11.25]
    batches = [(t, sample_messages(t, rng)) for t in times]
    path = tmp_path / f"run_{storage}"
    record(path, batches, storage)
    got, player, _ = play(path)
    assert player.stats["unknown_type"] == {} and player.stats["backwards"] == {}
    for topic, sent in ((tp, [b[1][tp] for b in batches]) for tp in batches[0][1]):
        recv = got.get(topic, [])
        assert len(recv) == len(sent), topic
        for (t_ex, m), s, t in zip(recv, sent, times):
            assert_same(s, m, topic)
            assert t_ex == pytest.approx(t, abs=1e-9), topic  # header stamp, or receive time for Twist


def test_recorded_bag_has_ros2_type_names_and_definitions(tmp_path):
    from rosbags.highlevel import AnyReader

    path = tmp_path / "run"
    record(path, [(1.0, sample_messages(1.0, np.random.default_rng(2)))])
    with AnyReader([path]) as r:  # no default type store: the bag carries its own message definitions
        types = {c.topic: c.msgtype for c in r.connections}
        for c, t_ns, raw in r.messages():
            r.deserialize(raw, c.msgtype)
            assert t_ns == 1_000_000_000
    assert types["/crop_row_state"] == "agrinav_msgs/msg/CropRowState"
    assert types["/gnss/status"] == "agrinav_msgs/msg/GnssStatus"
    assert types["/weeddet/detections"] == "vision_msgs/msg/Detection2DArray"
    assert types["/scan"] == "sensor_msgs/msg/LaserScan"
    assert types["/cmd_vel"] == "geometry_msgs/msg/Twist"
    assert types["/localization/pose"] == "geometry_msgs/msg/PoseWithCovarianceStamped"


def test_recorder_time_offset_restores_absolute_stamps(tmp_path):
    ex = Executor()
    rec = B.BagRecorder(ex, tmp_path / "bag", ["/fix"], time_offset_s=1.7e9)
    fix = T.NavSatFix(T.Header(2.5, "gps"), latitude=35.0, longitude=139.0)
    ex.schedule(2.5, lambda: ex.publish("/fix", fix))
    ex.run_until(3.0)
    rec.close()
    assert fix.header.stamp == 2.5  # the published message is not modified
    got, _, _ = play(tmp_path / "bag", {"/fix": "/fix"})
    assert got["/fix"][0][1].header.stamp == pytest.approx(1.7e9 + 2.5, abs=1e-6)
    got, player, _ = play(tmp_path / "bag", {"/fix": "/fix"}, t0=None)  # rebased: the first stamp is t = 0
    assert got["/fix"][0][0] == 0.0 and got["/fix"][0][1].header.stamp == 0.0
    assert player.offset_s == pytest.approx(1.7e9 + 2.5)


def test_twist_stamped_plays_as_twist(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = B.typestore()
    b = B._Builder(ts)
    tw = b.twist(T.Twist(T.Vector3(0.4, 0, 0), T.Vector3(0, 0, 0.1)))
    msg = ts.types["geometry_msgs/msg/TwistStamped"](header=b.header(T.Header(5.0, "base_link")), twist=tw)
    with Writer(tmp_path / "b", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/cmd_vel_stamped", "geometry_msgs/msg/TwistStamped", typestore=ts)
        w.write(c, 5_100_000_000, ts.serialize_cdr(msg, "geometry_msgs/msg/TwistStamped"))
    got, _, _ = play(tmp_path / "b", {"/cmd_vel_stamped": "/cmd_vel"})
    (t, tw), = got["/cmd_vel"]
    assert t == pytest.approx(5.0) and isinstance(tw, T.Twist) and tw.linear.x == 0.4


# ---------------------------------------------------------------- player: ordering, mapping, filters


def _write_raw(path: Path, items: list[tuple[str, float, float, object]], extra=()) -> None:
    """Write (topic, receive time, -, our msg) in the given order with rosbags' Writer (+ extra raw items)."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = B.typestore()
    conns = {}
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        for topic, recv, _, msg in items:
            ros, name = B.to_ros(msg)
            if topic not in conns:
                conns[topic] = w.add_connection(topic, name, typestore=ts)
            w.write(conns[topic], int(round(recv * 1e9)), ts.serialize_cdr(ros, name))
        for topic, msgtype, recv, ros in extra:
            c = w.add_connection(topic, msgtype, typestore=ts)
            w.write(c, int(round(recv * 1e9)), ts.serialize_cdr(ros, msgtype))


def test_player_orders_by_header_stamp_and_maps_topics(tmp_path):
    # /imu/data stamps lead their receive time by 30 ms (driver latency); /wheel/odom by 1 ms
    items = []
    for k in range(20):
        t = 100.0 + 0.02 * k
        items.append(("/imu/data", t + 0.030, 0, T.Imu(T.Header(t, "imu"))))
        if k % 2 == 0:
            items.append(("/wheel/odom", t + 0.011, 0, T.Odometry(T.Header(t + 0.01, "odom"))))
    items.append(("/ignored", 101.0, 0, T.NavSatFix(T.Header(101.0))))
    items.sort(key=lambda x: x[1])  # bag order = receive time
    _write_raw(tmp_path / "b", items)
    ex = Executor()
    order: list[tuple[float, str, float]] = []
    for tp in ("/imu", "/odom"):
        ex.tap(tp, lambda m, tp=tp: order.append((ex.now(), tp, m.header.stamp)))
    player = B.BagPlayer(tmp_path / "b", {"/imu/data": "/imu", "/wheel/odom": "/odom"}, t0=0.0)
    player.run(ex)
    assert sum(tp == "/imu" for _, tp, _ in order) == 20 and sum(tp == "/odom" for _, tp, _ in order) == 10
    assert player.stats["unmapped"] == {"/ignored": 1}
    stamps = [s for _, _, s in order]
    assert stamps == sorted(stamps)  # stamp order across topics, although the bag is in receive order
    assert all(t == pytest.approx(s) for t, _, s in order)  # delivered at the header stamp


def test_player_skips_and_counts_unknown_types(tmp_path):
    ts = B.typestore()
    extra = [("/chatter", "std_msgs/msg/String", 1.0, ts.types["std_msgs/msg/String"](data="x")),
             ("/chatter2", "std_msgs/msg/String", 1.1, ts.types["std_msgs/msg/String"](data="y"))]
    _write_raw(tmp_path / "b", [("/fix", 1.05, 0, T.NavSatFix(T.Header(1.05, "gps"), latitude=1.0))], extra)
    got, player, _ = play(tmp_path / "b")
    assert player.stats["unknown_type"] == {"std_msgs/msg/String": 2}
    assert [m.latitude for _, m in got["/fix"]] == [1.0]
    assert B.BagPlayer(tmp_path / "b").topics()["/chatter"] == ("std_msgs/msg/String", 1)


def test_zero_stamp_scheduled_at_receive_time(tmp_path):
    _write_raw(tmp_path / "b", [("/fix", 3.0, 0, T.NavSatFix(T.Header(0.0, "gps"), latitude=1.0)),
                                ("/fix", 3.5, 0, T.NavSatFix(T.Header(3.4, "gps"), latitude=2.0))])
    got, player, _ = play(tmp_path / "b", {"/fix": "/fix"})
    assert [(round(t, 6), m.header.stamp) for t, m in got["/fix"]] == [(3.0, 0.0), (3.4, 3.4)]
    assert player.stats["zero_stamp"] == {"/fix": 1}


def test_backwards_stamp_is_delivered_as_is_and_the_node_rejects_it(tmp_path, caplog):
    items = []
    for k in range(60):  # 3 s of IMU at 20 Hz and odometry at 10 Hz, one IMU stamp 0.5 s in the past
        t = 10.0 + 0.05 * k
        stamp = t - 0.5 if k == 30 else t
        imu = T.Imu(T.Header(stamp, "base_link"), angular_velocity=T.Vector3(0, 0, 0.1),
                    orientation_covariance=np.eye(3).reshape(-1) * 0.01,
                    angular_velocity_covariance=np.eye(3).reshape(-1) * 1e-4)
        items.append(("/imu", t + 0.001, 0, imu))
        if k % 2 == 0:
            tw = T.TwistWithCovariance(T.Twist(T.Vector3(0.5, 0, 0), T.Vector3(0, 0, 0.1)),
                                       np.eye(6).reshape(-1) * 1e-3)
            items.append(("/odom", t + 0.002, 0, T.Odometry(T.Header(t, "odom"), twist=tw)))
    _write_raw(tmp_path / "b", items)
    ex = Executor()
    node = ex.add_node(LocalizationNode())
    stamps = []
    ex.tap("/imu", lambda m: stamps.append(m.header.stamp))
    player = B.BagPlayer(tmp_path / "b", {"/imu": "/imu", "/odom": "/odom"}, t0=0.0)
    with caplog.at_level(logging.INFO, logger="agrinav"):
        player.run(ex)
    assert player.stats["backwards"] == {"/imu": 1}
    assert stamps[30] == pytest.approx(stamps[29] - 0.45)  # in bag order, with its own (older) stamp
    assert node.ekf.rejected["stamp"] == 1
    assert node.ekf.accepted["imu"] == 59


def test_mask_transform_and_filter(tmp_path):
    items = [("/gps/fix", 5.0 + 0.1 * k + 0.001, 0, T.NavSatFix(T.Header(5.0 + 0.1 * k, "gps"), latitude=float(k)))
             for k in range(40)]
    _write_raw(tmp_path / "b", items)
    ex = Executor()
    got = []
    ex.tap("/fix", lambda m: got.append(m))
    player = B.BagPlayer(tmp_path / "b", {"/gps/fix": "/fix"})  # t0 = the first stamp (5.0 here)
    player.mask("/fix", [(0.95, 1.95), (2.95, 3.25)])

    def halve(m):
        m.altitude = m.latitude / 2
        return None if m.latitude == 39 else m

    player.transform("/fix", halve).add_filter(lambda topic, m, t: m.latitude != 0)
    player.run(ex)
    lats = [int(m.latitude) for m in got]
    assert lats == [k for k in range(1, 39) if not (10 <= k < 20 or 30 <= k < 33)]
    assert all(m.altitude == m.latitude / 2 for m in got)
    assert player.stats["masked"] == {"/fix": 13}
    assert player.stats["dropped"] == {"/fix": 2}
    with pytest.raises(ValueError):
        player.mask("/fix", [(2.0, 1.0)])


def test_start_end_window(tmp_path):
    items = [("/fix", 1.0 + 0.5 * k, 0, T.NavSatFix(T.Header(1.0 + 0.5 * k, "gps"), latitude=float(k)))
             for k in range(10)]
    _write_raw(tmp_path / "b", items)
    got, player, _ = play(tmp_path / "b", {"/fix": "/fix"}, start_s=1.0, end_s=3.0, t0=None)
    assert [int(m.latitude) for _, m in got["/fix"]] == [2, 3, 4, 5]
    assert got["/fix"][0][0] == 0.0 and player.t0 == pytest.approx(2.0)


def test_ros1_bag(tmp_path):
    """A ROS 1 bag (rosbags' ROS 1 writer, Noetic types) plays like a ROS 2 one."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts1 = get_typestore(Stores.ROS1_NOETIC)
    Imu, Hdr = ts1.types["sensor_msgs/msg/Imu"], ts1.types["std_msgs/msg/Header"]
    Time, Q, V = ts1.types["builtin_interfaces/msg/Time"], ts1.types["geometry_msgs/msg/Quaternion"], \
        ts1.types["geometry_msgs/msg/Vector3"]
    path = tmp_path / "r1.bag"
    with Writer(path) as w:
        c = w.add_connection("/imu/data", "sensor_msgs/msg/Imu", typestore=ts1)
        for k in range(3):
            m = Imu(header=Hdr(seq=k, stamp=Time(sec=7, nanosec=100_000_000 * k), frame_id="imu_link"),
                    orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=np.full(9, 0.5),
                    angular_velocity=V(x=0.0, y=0.0, z=0.1 * k), angular_velocity_covariance=np.zeros(9),
                    linear_acceleration=V(x=0.0, y=0.0, z=9.8), linear_acceleration_covariance=np.zeros(9))
            w.write(c, 7_000_000_000 + 100_000_000 * k + 5_000_000, ts1.serialize_ros1(m, "sensor_msgs/msg/Imu"))
    got, player, _ = play(path, {"/imu/data": "/imu"})
    assert [round(t, 6) for t, _ in got["/imu"]] == [7.0, 7.1, 7.2]
    assert got["/imu"][2][1].angular_velocity.z == pytest.approx(0.2)


# ---------------------------------------------------------------- replay CLI


def test_replay_cli_arguments():
    from agrinav import replay

    ap = argparse.ArgumentParser(prog="agrinav")
    sub = ap.add_subparsers()
    p = replay.register(sub)
    args = ap.parse_args(["replay", "x.bag", "--mask-fix", "170:230", "--topic-map", "/gps=/fix",
                          "--imu-to-base", "identity", "--set", "yaw_mode=offset"])
    assert args.mask_fix == (170.0, 230.0) and args.topic_map == [("/gps", "/fix")]
    assert args.imu_to_base == (0.0, 0.0, 0.0, 1.0) and args.func is replay.cmd_replay
    assert "--mask-fix" in p.format_help()
    with pytest.raises(SystemExit):
        ap.parse_args(["replay", "x.bag", "--mask-fix", "230:170"])
    from agrinav.config import ConfigError

    with pytest.raises(ConfigError):
        replay.load_params(["yaw_mode=magnetic"])
    assert replay.load_params({"localization.gnss_std_m": 0.8})[0].localization.gnss_std_m == 0.8


def test_replay_topic_map_parsing_defaults_and_missing_topics():
    from agrinav import replay
    from agrinav.config import ConfigError

    assert replay._parse_mapping("/gps/fix:=/fix") == ("/gps/fix", "/fix")  # ROS's remap syntax too
    assert replay._parse_mapping("/gps/fix=/fix") == ("/gps/fix", "/fix")
    with pytest.raises(argparse.ArgumentTypeError):
        replay._parse_mapping("/gps/fix:=")
    assert replay.default_topic_map(["/imu", "/odom", "/fix", "/scan"]) == (replay.OWN_TOPIC_MAP, "own")
    assert replay.default_topic_map(["/imu/data", "/husky_velocity_controller/odom", "/fix"]) == (
        replay.HUSKY_TOPIC_MAP, "husky")
    assert replay.default_topic_map(["/gps/fix"])[1] == "husky"
    assert replay.check_topic_map({"/imu/data": "/imu", "/fix": "/fix"}, ["/fix"]) == ["/imu/data"]
    with pytest.raises(ConfigError) as e:
        replay.check_topic_map({"/gps/fix": "/fix"}, ["/navsat", "/imu"])
    assert "/gps/fix" in str(e.value) and "/navsat" in str(e.value)


def test_a_recorded_sim_run_replays_without_flags(tmp_path):
    from agrinav.replay import IDENTITY_MOUNT, OWN_TOPIC_MAP, replay_localization
    from agrinav.scenario import load_scenario
    from agrinav.simjob import run_scenario

    sc = load_scenario("spec", ["duration_s=12", "gnss.outages=[]", "detection.enabled=false"])
    run_scenario(sc, tmp_path / "sim", report=False, record_bag=True)
    m = replay_localization(tmp_path / "sim" / "bag", None, plot=False)
    assert m["bag"]["topic_map"] == OWN_TOPIC_MAP
    assert tuple(m["params"]["imu_mount"]) == IDENTITY_MOUNT
    assert m["bag"]["delivered"]["/imu"] > 100 and m["bag"]["delivered"]["/odom"] > 40
    assert m["reference"]["accepted"] >= 8  # 1 Hz fixes over 12 s
    assert m["reference"]["fix_residual"]["rms_m"] < 2.0
    # a mount the caller chose is kept, and the caller's params object is not changed
    from agrinav.replay import ReplayParams

    p = ReplayParams(imu_mount=(0.0, 0.0, 0.7071068, 0.7071068))
    m = replay_localization(tmp_path / "sim" / "bag", None, params=p, plot=False)
    assert tuple(m["params"]["imu_mount"]) == (0.0, 0.0, 0.7071068, 0.7071068)
    assert p.imu_mount == (0.0, 0.0, 0.7071068, 0.7071068)


# ---------------------------------------------------------------- real data


def _test1_bag() -> Path:
    return real_data("robot_localization_bags/test1.bag", "the real-data replay")


def test_replay_test1_bag_with_a_60s_gnss_outage(tmp_path):
    from agrinav.replay import replay_localization

    m = replay_localization(_test1_bag(), tmp_path, outage=(170.0, 230.0))
    assert m["bag"]["player"]["delivered"] == 11865 + 3952 + 989
    assert m["bag"]["player"]["backwards"] == {}
    ref, o = m["reference"], m["outage"]
    assert ref["accepted_fraction"] >= 0.9  # measured 0.979 (968 / 989)
    assert ref["fix_residual"]["rms_m"] < 3.0  # SBAS-grade fixes vs the fused track: measured 1.24 m
    # the Microstrain yaw is not ENU-referenced (measured offset ~133 deg): the check must find it,
    # and with yaw_mode "rate" the fused heading must follow the GPS track
    assert abs(m["yaw"]["offset_deg"]) > 90.0
    assert abs(m["yaw"]["fused_heading_vs_track"]["median_deg"]) < 10.0
    assert o["fixes_masked"] == 150
    assert math.isfinite(o["drift_m"]) and 0.1 < o["drift_m"] < 15.0  # measured 6.17 m over 61 m
    assert math.isfinite(o["ekf_position_std_m"]) and o["ekf_position_std_m"] > 0.5  # grew while dead reckoning
    assert o["reacquired_after_s"] < 10.0 and o["deviation_30s_after_m"] < 2.0
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["outage"]["drift_m"] == pytest.approx(o["drift_m"])
    assert (tmp_path / "tracks.png").stat().st_size > 10_000


def test_play_starts_at_the_executor_time(tmp_path):
    _write_raw(tmp_path / "b", [("/fix", 1000.0 + k, 0, T.NavSatFix(T.Header(1000.0 + k, "gps"))) for k in range(3)])
    ex = Executor(t0=50.0)
    got = []
    ex.tap("/fix", lambda m: got.append((ex.now(), m.header.stamp)))
    player = B.BagPlayer(tmp_path / "b", {"/fix": "/fix"})
    player.play(ex)
    assert player.offset_s == pytest.approx(950.0)
    player.run(ex, until=51.5)  # plays up to executor time 51.5 only
    assert [round(t, 6) for t, _ in got] == [50.0, 51.0] and not player.done
    player.run(ex)
    assert [round(s, 6) for _, s in got] == [50.0, 51.0, 52.0] and player.done


def test_bag_error_cause_leaves_words_that_contain_the_bag_name():
    """The bag's own folder is left out of a cause, as a whole path only: a bag called `a` or `bag` (as in
    `agrinav replay bag`) must not turn "rosbag2" into "rosit2" or "data" into "ditit"."""
    from pathlib import Path

    from agrinav.runtime.bag import _cause

    assert _cause(ValueError("Unable to read data: rosbag2 metadata is invalid"), [Path("a")]) == \
        "ValueError: Unable to read data: rosbag2 metadata is invalid"
    assert _cause(ValueError("not a valid rosbag2: bag/bag_0.mcap missing"), [Path("bag")]) == \
        "ValueError: not a valid rosbag2: bag_0.mcap missing"
    assert _cause(OSError(f"cannot open {Path('bag').resolve()}/bag_0.mcap in bag"), [Path("bag")]) == \
        "OSError: cannot open bag_0.mcap in it"
