"""Live DDS transport: ROS 2 naming and wire format, loopback-only network, clocks, nodes over DDS."""

from __future__ import annotations

import itertools
import json
import os
import threading
import time

import numpy as np
import pytest
from messages import assert_same, sample_messages

from agrinav import stack
from agrinav.config import ConfigError
from agrinav.msgs import topics
from agrinav.msgs import types as T
from agrinav.runtime import dds as D

pytest.importorskip("cyclonedds")

# Each xdist worker takes its own block of 10 domain ids (up to 20 workers): tests in parallel
# processes never share a domain; within a worker they run one after another.
_WORKER = os.environ.get("PYTEST_XDIST_WORKER", "")
_BASE = 20 + 10 * ((int(_WORKER[2:]) + 1) % 20 if _WORKER[2:].isdigit() else 0)
_IDS = itertools.count()


@pytest.fixture
def domain(monkeypatch) -> int:
    monkeypatch.delenv("CYCLONEDDS_URI", raising=False)  # the loopback default, whatever the machine says
    return _BASE + next(_IDS) % 10


def wait_until(cond, timeout_s: float = 10.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def connected(pub: D.DdsTransport, topic: str, msg_type: type) -> None:
    pub.advertise(topic, msg_type)
    assert wait_until(lambda: pub.matched(topic) > 0), f"no reader matched {topic}"


# ------------------------------------------------------------------------------------ naming, wire format


def test_ros2_names():
    assert D.dds_topic_name("/scan") == "rt/scan"
    assert D.dds_topic_name("/camera/image") == "rt/camera/image"
    assert D.dds_type_name("sensor_msgs/msg/LaserScan") == "sensor_msgs::msg::dds_::LaserScan_"
    assert D.dds_type_name("agrinav_msgs/msg/CropRowState") == "agrinav_msgs::msg::dds_::CropRowState_"
    for bad in ("scan", "/scan/", "//scan", ""):
        with pytest.raises(D.DdsError, match="absolute ROS 2 name"):
            D.dds_topic_name(bad)
    with pytest.raises(D.DdsError, match="pkg/msg/Type"):
        D.dds_type_name("sensor_msgs/LaserScan")


def test_idl_type_carries_the_ros_layout():
    scan = D.idl_type("sensor_msgs/msg/LaserScan")
    assert scan.__idl_typename__ == "sensor_msgs::msg::dds_::LaserScan_"
    assert list(scan.__annotations__) == ["header", "angle_min", "angle_max", "angle_increment", "time_increment",
                                          "scan_time", "range_min", "range_max", "ranges", "intensities"]
    assert D.idl_type("std_msgs/msg/Header").__idl_typename__ == "std_msgs::msg::dds_::Header_"
    with pytest.raises(D.DdsError, match="not in the ROS 2 type store"):
        D.idl_type("nope_msgs/msg/Nothing")


@pytest.mark.parametrize("topic", sorted(sample_messages(0.0, np.random.default_rng(0))))
def test_payload_is_the_cdr_cyclone_writes_for_the_ros_type(topic):
    """Our bytes (rosbags CDR) == Cyclone's own serialization of the ROS IDL type with the same content,
    and decode(encode(m)) == m: a ROS 2 node with rmw_cyclonedds reads what we write and vice versa."""
    msg = sample_messages(12.25, np.random.default_rng(1))[topic]
    cdr, msgtype = D.encode(msg)
    assert msgtype == D.msgtype_of(topics.TOPICS[topic])
    assert cdr[:4] == b"\x00\x01\x00\x00"  # XCDR1, little endian: what rmw_cyclonedds_cpp writes
    native = D.idl_type(msgtype).deserialize(cdr)
    assert native.serialize() == cdr
    assert_same(msg, D.decode(cdr, msgtype))


def test_every_topic_has_its_ros2_dds_type():
    want = {"/scan": "sensor_msgs::msg::dds_::LaserScan_", "/imu": "sensor_msgs::msg::dds_::Imu_",
            "/odom": "nav_msgs::msg::dds_::Odometry_", "/odom/lidar": "nav_msgs::msg::dds_::Odometry_",
            "/fix": "sensor_msgs::msg::dds_::NavSatFix_", "/camera/image": "sensor_msgs::msg::dds_::Image_",
            "/camera/camera_info": "sensor_msgs::msg::dds_::CameraInfo_",
            "/crop_row_state": "agrinav_msgs::msg::dds_::CropRowState_",
            "/row_centerline": "agrinav_msgs::msg::dds_::RowCenterline_",
            "/localization/pose": "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_",
            "/odometry/local": "nav_msgs::msg::dds_::Odometry_", "/gnss/status": "agrinav_msgs::msg::dds_::GnssStatus_",
            "/cmd_vel": "geometry_msgs::msg::dds_::Twist_", "/weeddet/detections": "vision_msgs::msg::dds_::Detection2DArray_",
            "/spray/command": "agrinav_msgs::msg::dds_::SprayCommand_",
            "/weeddet/label_info": "vision_msgs::msg::dds_::LabelInfo_",
            "/ground_truth/pose": "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_",
            "/rows/reset": "std_msgs::msg::dds_::Empty_",
            "/navigation/status": "agrinav_msgs::msg::dds_::NavigationStatus_"}
    assert set(want) == set(topics.TOPICS)
    for topic, tp in topics.TOPICS.items():
        wt = D.wire_type(D.msgtype_of(tp))
        assert wt.__idl_typename__ == want[topic], topic
        wt.__idl__.populate()
        # final and keyless, as ROS 2 types are (appendable would force XCDR2, which ROS 2 rejects)
        assert wt.__idl__.default_version == 1 and wt.__idl__.keyless, topic
    assert D.wire_type(D.CLOCK_TYPE).__idl_typename__ == "rosgraph_msgs::msg::dds_::Clock_"


def test_payload_bytes_match_hand_built_cdr():
    """Independent of rosbags and Cyclone: the CDR of two messages written out by hand from the ROS 2
    definitions (member order, types, alignment, string length with its NUL)."""
    import struct

    cdr, _ = D.encode(T.Twist(T.Vector3(0.3, -0.1, 0.0), T.Vector3(0.0, 0.0, 0.25)))
    assert cdr == b"\x00\x01\x00\x00" + struct.pack("<6d", 0.3, -0.1, 0.0, 0.0, 0.0, 0.25)
    # agrinav_msgs/RowCenterline: Header (Time: int32 sec, uint32 nanosec; string frame_id), then
    # float64 lateral_offset, heading_error, row_width, confidence, bool valid
    cl = T.RowCenterline(T.Header(12.5, "base_link"), -0.03, 0.01, 0.3, 0.93, True)
    frame = b"base_link\x00"  # 10 bytes: the string ends at offset 4 + 8 + 4 + 10 = 26 -> pad to 32
    body = struct.pack("<iI", 12, 500_000_000) + struct.pack("<I", len(frame)) + frame + b"\x00" * 2
    body += struct.pack("<4d", -0.03, 0.01, 0.3, 0.93) + b"\x01"
    got, _ = D.encode(cl)
    assert got == b"\x00\x01\x00\x00" + body


# ---------------------------------------------------------------------------------------- network


def test_default_configuration_is_loopback_only(monkeypatch):
    monkeypatch.delenv("CYCLONEDDS_URI", raising=False)
    cfg, source = D.effective_config()
    assert source == "loopback default"
    assert '<NetworkInterface name="lo"/>' in cfg and "<AllowMulticast>false</AllowMulticast>" in cfg
    assert '<Peer address="127.0.0.1"/>' in cfg
    monkeypatch.setenv("CYCLONEDDS_URI", "file:///etc/tractor/cyclonedds.xml")
    assert D.effective_config() == (None, "CYCLONEDDS_URI")  # the user's network, used as it is
    assert D.effective_config("<CycloneDDS/>") == ("<CycloneDDS/>", "config argument")


def test_participant_selects_only_the_loopback_interface(tmp_path, monkeypatch):
    monkeypatch.delenv("CYCLONEDDS_URI", raising=False)
    trace = tmp_path / "cdds.log"
    with D.DdsTransport(domain_id=231 - (_BASE % 7), config=D.loopback_config(trace_file=str(trace))) as tr:
        tr.advertise("/scan", T.LaserScan)
        time.sleep(0.2)
    log = trace.read_text()
    selected = [ln for ln in log.splitlines() if "selected interfaces:" in ln]
    assert selected and all("lo (" in ln for ln in selected), selected
    assert not any("eth" in ln or "wlan" in ln for ln in selected)
    assert "AllowMulticast/#text: false" in log


# ------------------------------------------------------------------------------------ pub / sub


def test_messages_of_every_type_cross_between_participants(domain):
    msgs = sample_messages(3.5, np.random.default_rng(2))
    got: dict[str, list] = {}
    with D.DdsTransport(domain) as pub, D.DdsTransport(domain) as sub:
        for tp in msgs:
            sub.subscribe(tp, lambda m, tp=tp: got.setdefault(tp, []).append(m))
        for tp, m in msgs.items():
            connected(pub, tp, type(m))
        for tp, m in msgs.items():
            pub.publish(tp, m)
        sub.spin(until=lambda: len(got) == len(msgs), wall_timeout_s=10)
        assert sub.stats["bad"] == 0
    assert sorted(got) == sorted(msgs)
    for tp, m in msgs.items():
        assert len(got[tp]) == 1, tp
        assert_same(m, got[tp][0], tp)


def test_remap_moves_a_topic_to_the_graph_name(domain):
    got = []
    with D.DdsTransport(domain, remap={"/scan": "/lidar/scan"}) as ours, D.DdsTransport(domain) as theirs:
        ours.subscribe("/scan", got.append)
        theirs.subscribe("/lidar/scan", lambda m: None, T.LaserScan)
        connected(theirs, "/lidar/scan", T.LaserScan)
        theirs.publish("/lidar/scan", T.LaserScan(T.Header(7.0, "laser"), ranges=np.ones(5)))
        ours.spin(until=lambda: bool(got), wall_timeout_s=10)
    assert got and got[0].header.stamp == 7.0


def test_undecodable_sample_is_counted_not_delivered(domain, caplog):
    """Cyclone refuses bytes that are not CDR of the type (at the writer and at the reader); a sample
    that is valid CDR but not a usable message (an image shorter than its size) is dropped and counted."""
    from agrinav.runtime.bag import typestore

    ts = typestore()
    Image = ts.types["sensor_msgs/msg/Image"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    short = Image(header=Header(stamp=Time(sec=1, nanosec=0), frame_id="camera"), height=4, width=5,
                  encoding="rgb8", is_bigendian=0, step=15, data=np.zeros(7, np.uint8))
    cdr = bytes(ts.serialize_cdr(short, "sensor_msgs/msg/Image"))
    got = []
    with D.DdsTransport(domain) as pub, D.DdsTransport(domain, reader_depths={}) as sub:  # keep both images
        sub.subscribe("/camera/image", got.append)
        connected(pub, "/camera/image", T.Image)
        writer = pub._writer("/camera/image", "sensor_msgs/msg/Image")
        wire = D.wire_type("sensor_msgs/msg/Image")
        with pytest.raises(Exception, match="BAD_PARAMETER"):
            writer.write(wire.from_cdr(b"\x00\x01\x00\x00\xff\xff\xff\x7f"))  # not CDR of an Image
        writer.write(wire.from_cdr(cdr))
        pub.publish("/camera/image", T.Image(T.Header(2.0, "camera"), 4, 5, "rgb8", np.zeros((4, 5, 3), np.uint8)))
        sub.spin(until=lambda: bool(got), wall_timeout_s=10)
        sub.spin(wall_timeout_s=0.2)
        assert sub.stats["bad"] == 1 and sub.stats["received"] == 1
    assert [m.header.stamp for m in got] == [2.0]
    assert "malformed sensor_msgs/msg/Image sample on /camera/image" in caplog.text


def test_subscribing_to_an_unknown_topic_names_it(domain):
    with D.DdsTransport(domain) as tr:
        with pytest.raises(D.DdsError, match="'/my/topic'"):
            tr.subscribe("/my/topic", print)
        tr.subscribe("/my/topic", print, T.Twist)  # with its type it is fine


def test_bad_arguments_are_refused():
    with pytest.raises(D.DdsError, match="clock"):
        D.DdsTransport(0, clock="gps")
    with pytest.raises(D.DdsError, match="domain_id"):
        D.DdsTransport(300)


# ------------------------------------------------------------------------------------------ clocks


def test_sim_clock_drives_timers_and_publishes_clock(domain):
    fired: list[float] = []
    seen: list[float] = []
    with D.DdsTransport(domain, clock="sim", rate=0.0, clock_hz=10.0) as sim, \
            D.DdsTransport(domain, clock="ros") as follower:
        follower.add_timer(0.5, lambda: seen.append(follower.now()))
        assert follower.now() == 0.0  # no /clock yet
        sim.add_timer(0.25, lambda: fired.append(sim.now()))
        sim.spin(duration_s=2.0)  # rate 0: simulated time jumps from event to event
        assert fired == pytest.approx([0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0])
        assert sim.now() == pytest.approx(2.0)
        # the follower takes its time from /clock and runs its timers on it
        assert wait_until(lambda: sim.matched(D.CLOCK_TOPIC) > 0)
        for _ in range(3):
            sim.spin(duration_s=1.0)
            follower.spin(wall_timeout_s=0.3)
        assert follower.now() > 2.0
        assert seen and all(t >= 2.0 for t in seen)


def test_sim_clock_catches_up_after_a_stall_event_by_event(domain):
    """A stalled simulator process (a slow callback) catches up with every event at its own time: no two
    samples share a stamp, none is skipped (a live process skips missed periods instead)."""
    fired: list[float] = []

    def cb():
        fired.append(sim.now())
        if len(fired) == 3:
            time.sleep(0.15)  # 15 periods of wall time

    with D.DdsTransport(domain, clock="sim", rate=1.0) as sim:
        sim.add_timer(0.01, cb)
        sim.reset_clock()
        sim.spin(duration_s=0.4)
    assert fired == pytest.approx([0.01 * (k + 1) for k in range(len(fired))])
    assert len(fired) >= 39


def test_ros_clock_timers_wait_for_the_first_clock(domain):
    with D.DdsTransport(domain, clock="ros") as tr:
        calls = []
        tr.add_timer(0.1, lambda: calls.append(tr.now()))
        tr.spin(wall_timeout_s=0.3)
        assert calls == []  # no /clock: no time, no timer
        tr._on_clock(100.0)
        tr._on_clock(100.35)
        tr.spin_once(timeout_s=0.0)
        assert calls == [pytest.approx(100.35)]
        tr._on_clock(99.0)  # a restarted simulator or looping bag: follow it, restart the timers
        assert tr.now() == pytest.approx(99.0) and tr.stats["clock_jumps_back"] == 1
        tr.spin_once(timeout_s=0.0)
        assert len(calls) == 1  # not due again before 99.1
        tr._on_clock(99.1)
        tr.spin_once(timeout_s=0.0)
        assert calls[-1] == pytest.approx(99.1)


def test_ros_clock_slower_than_a_timer_still_gives_every_period(domain):
    """A 20 Hz timer on a 10 Hz /clock (``ros2 bag play --clock 10``) fires twice per clock step."""
    with D.DdsTransport(domain, clock="ros") as tr:
        calls = []
        tr.add_timer(0.05, lambda: calls.append(tr.now()))
        for k in range(11):
            tr._on_clock(k * 0.1)
            for _ in range(5):  # spin() does this: no wait while a timer is overdue
                if tr._timeout() > 0.0:
                    break
                tr.spin_once(timeout_s=0.0)
        assert len(calls) == 20


def test_wall_clock_step_back_does_not_stop_timers(domain, monkeypatch):
    """Timers on the wall clock run on the monotonic clock: an NTP/GNSS step of the system clock keeps
    the spray boom's and the watchdog's timers going."""
    with D.DdsTransport(domain) as tr:
        calls = []
        tr.add_timer(0.02, lambda: calls.append(tr.now()))
        real = time.time
        monkeypatch.setattr(D.time, "time", lambda: real() - 30.0)
        tr.spin(wall_timeout_s=0.3)
    assert len(calls) >= 8


def test_a_raising_callback_does_not_stop_the_others(domain, caplog):
    got = []

    def bad(_msg):
        raise RuntimeError("node bug")

    with D.DdsTransport(domain) as pub, D.DdsTransport(domain) as sub:
        sub.subscribe("/cmd_vel", bad)
        sub.subscribe("/cmd_vel", got.append)
        connected(pub, "/cmd_vel", T.Twist)
        pub.publish("/cmd_vel", T.Twist())
        pub.publish("/cmd_vel", T.Twist())
        sub.spin(until=lambda: len(got) == 2, wall_timeout_s=10)
        assert sub.stats["callback_errors"] == 2
    assert len(got) == 2 and "node bug" in caplog.text


def test_stop_before_spin_and_bad_numbers(domain):
    with D.DdsTransport(domain) as tr:
        tr.stop()
        t0 = time.monotonic()
        tr.spin(wall_timeout_s=5)
        assert time.monotonic() - t0 < 1.0  # the earlier stop() ended it at once
        for bad in (float("nan"), float("inf"), 0.0, -1.0):
            with pytest.raises(D.DdsError, match="timer period"):
                tr.add_timer(bad, print)
    with pytest.raises(D.DdsError, match="rate"):
        D.DdsTransport(domain, clock="sim", rate=float("nan"))


def test_remapping_two_topics_onto_one_is_refused(domain):
    with D.DdsTransport(domain, remap={"/odom": "/wheel/odom", "/odometry/local": "/wheel/odom"}) as tr:
        tr.subscribe("/odom", print)
        with pytest.raises(D.DdsError, match="both map to 'rt/wheel/odom'"):
            tr.subscribe("/odometry/local", print)


# ------------------------------------------------------------------------------------------ graph


def test_expand_groups_and_errors():
    assert stack.expand(["stack"], True) == ["row_detection", "localization", "centerline", "weed_detection", "spray"]
    assert stack.expand(["stack"], False) == ["row_detection", "localization", "centerline"]
    assert stack.expand(["centerline", "sim"], True) == ["simulator", "camera", "centerline"]
    assert stack.expand(["ekf_localization", "spray_boom", "lidar_row_detection", "row_centerline"], True) == [
        "row_detection", "localization", "centerline", "spray"]  # the ROS node names work too
    with pytest.raises(ConfigError, match="unknown node or group 'planner'"):
        stack.expand(["planner"])
    with pytest.raises(ConfigError, match="detection.enabled"):
        stack.expand(["spray"], False)


def test_oracle_detector_needs_the_camera_in_its_process():
    from agrinav.scenario import load_scenario

    sc = load_scenario("spec", ["detection.model=oracle"])
    with pytest.raises(ConfigError, match="same process as camera"):
        stack.build_nodes(sc, ["weed_detection"])


def test_closed_loop_across_two_transports(domain, tmp_path):
    """Simulator on one participant (owning /clock), the navigation stack on another (use_sim_time):
    the tractor drives down the row through DDS."""
    from agrinav.ddsjob import run_nodes
    from agrinav.scenario import load_scenario

    sc = load_scenario("spec", ["detection.enabled=false", "duration_s=14", "gnss.outages=[]"])
    result: dict = {}

    def stack_process():
        result["stack"] = run_nodes(sc, ["navigation"], domain_id=domain, clock="ros", duration_s=13.0,
                                    wall_timeout_s=60)

    th = threading.Thread(target=stack_process, daemon=True)
    th.start()
    sim = run_nodes(sc, ["sim"], domain_id=domain, rate=2.0, duration_s=14.0, wall_timeout_s=60,
                    wait_for=["/scan", "/cmd_vel"], wait_timeout_s=20, out=tmp_path / "sim.json")
    th.join(30)
    assert not th.is_alive()
    assert sim["unmatched_at_start"] == []
    truth = sim["truth"]
    assert truth["cmd_vel_received"] > 50  # 10 Hz control over ~12 s of driving
    assert truth["distance_travelled_m"] > 1.5  # 0.3 m/s once rows and localization are up
    assert truth["cross_track_max_m"] < 0.05
    assert truth["rows_messages_received"] > 50
    assert json.loads((tmp_path / "sim.json").read_text())["truth"]["cmd_vel_received"] == truth["cmd_vel_received"]
    st = result["stack"]
    assert st["messages_published"]["/cmd_vel"] >= truth["cmd_vel_received"]
    assert st["stats"]["bad"] == 0


def test_cli_run_refuses_sim_time_for_the_simulator(capsys):
    from agrinav.cli import main

    assert main(["dds", "run", "sim", "--use-sim-time"]) == 2
    assert "--use-sim-time" in capsys.readouterr().err
    assert main(["dds", "run", "navigation", "--remap", "/scan=/lidar"]) == 2
    assert "/ours:=/theirs" in capsys.readouterr().err
    assert main(["dds", "run", "planner"]) == 2
    assert "unknown node or group 'planner'" in capsys.readouterr().err
    assert main(["dds", "run", "navigation", "--rate", "4"]) == 2
    assert "--rate" in capsys.readouterr().err
    assert main(["dds", "run", "navigation", "--namespace", "tractor/", "--wall-timeout", "0.1"]) == 2
    assert "node_namespace 'tractor/' must be absolute" in capsys.readouterr().err  # passed on, refused


def test_image_reader_keeps_only_the_newest_frame(domain):
    """A detector busy with one frame takes the newest image next, not a backlog of old ones."""
    got = []
    with D.DdsTransport(domain) as pub, D.DdsTransport(domain) as sub:
        sub.subscribe("/camera/image", got.append)
        connected(pub, "/camera/image", T.Image)
        for k in range(5):
            pub.publish("/camera/image", T.Image(T.Header(float(k), "camera"), 2, 2, "rgb8", np.zeros((2, 2, 3), np.uint8)))
        time.sleep(0.3)
        sub.spin_once(timeout_s=0.0)
    assert [m.header.stamp for m in got] == [4.0]


def test_label_info_reaches_a_late_joiner(domain):
    """vision_msgs convention: the class names are published once and kept (transient local), so a
    viewer that starts later still gets them."""
    info = T.LabelInfo(T.Header(1.0, "camera"), [T.VisionClass(1, "rice"), T.VisionClass(2, "weed")], 0.05)
    with D.DdsTransport(domain) as pub:
        pub.publish("/weeddet/label_info", info)
        time.sleep(0.2)
        got = []
        with D.DdsTransport(domain) as late:
            late.subscribe("/weeddet/label_info", got.append)
            late.spin(until=lambda: bool(got), wall_timeout_s=10)
    assert len(got) == 1 and [c.class_name for c in got[0].class_map] == ["rice", "weed"]


def test_own_messages_reach_local_subscribers_at_once_and_once(domain):
    """Inside one process a message is delivered during publish (as the in-process executor does), and
    the DDS copy of it is not delivered a second time; other participants still receive it."""
    local, remote = [], []
    with D.DdsTransport(domain) as a, D.DdsTransport(domain) as b:
        a.subscribe("/cmd_vel", local.append)
        b.subscribe("/cmd_vel", remote.append)
        connected(a, "/cmd_vel", T.Twist)
        a.publish("/cmd_vel", T.Twist(T.Vector3(0.3, 0, 0)))
        assert len(local) == 1  # before any spin
        b.spin(until=lambda: bool(remote), wall_timeout_s=10)
        a.spin(wall_timeout_s=0.3)
    assert len(local) == 1 and len(remote) == 1


def test_cli_run_and_echo(domain, tmp_path, capsys):
    """`agrinav dds run` runs a group on the wall clock and writes its summary; `agrinav dds echo` prints
    a topic's messages one per line."""
    from agrinav.cli import main
    from agrinav.ddsjob import echo

    out = tmp_path / "nav.json"
    assert main(["dds", "run", "navigation", "--domain-id", str(domain), "--wall-timeout", "0.5",
                 "--out", str(out)]) == 0
    summary = json.loads(out.read_text())
    assert summary["nodes"] == ["row_detection", "localization", "centerline"]
    assert summary["clock"] == "wall" and summary["network"] == "loopback default"
    assert summary["messages_published"].get("/cmd_vel", 0) > 0  # the watchdog's stop commands
    # nothing arrived: the follower waits, and says for what
    assert summary["navigation_status"]["state"] == "WAITING" and summary["status_changes"][0]["state"] == "WAITING"
    assert summary["navigation_status"]["reason"].startswith("stop: waiting for rows and localization (")
    assert summary["rows_resets"] == 0 and summary["rows_lost_reason"] == "rows not yet found"
    assert 0.0 <= summary["navigation_status"]["for_s"] < 5.0  # a duration, not a wall-clock stamp
    printed = capsys.readouterr().out
    assert "ran row_detection, localization, centerline" in printed
    assert "navigation at the end: WAITING for 0." in printed

    lines: list[str] = []
    with D.DdsTransport(domain) as pub:
        pub.advertise("/row_centerline", T.RowCenterline)

        def feed():
            wait_until(lambda: pub.matched("/row_centerline") > 0)
            for k in range(3):
                pub.publish("/row_centerline", T.RowCenterline(T.Header(float(k), "base_link"), 0.01 * k))

        th = threading.Thread(target=feed, daemon=True)
        th.start()
        n = echo("/row_centerline", domain_id=domain, count=3, timeout_s=10, printer=lines.append)
        th.join(5)
    assert n == 3 and len(lines) == 3
    assert lines[0].startswith("/row_centerline RowCenterline {header: {stamp: 0")



def test_cli_refuses_a_remap_of_a_topic_the_nodes_do_not_use(domain, capsys):
    """A typo on the left of --remap would silently leave the real topic unmapped: it is refused."""
    from agrinav.cli import main

    assert main(["dds", "run", "navigation", "--domain-id", str(domain), "--wall-timeout", "0.2",
                 "--remap", "/imu/data:=/imu"]) == 2
    err = capsys.readouterr().err
    assert "'/imu/data' is not a topic of row_detection, localization, centerline" in err
    assert "/scan" in err and len(err.strip().splitlines()) == 1


def test_a_clock_remap_counts_as_used_on_a_sim_or_ros_clock(domain):
    """The simulator's /clock writer appears with its first tick, after the remap check."""
    for clock, unused in (("sim", []), ("ros", []), ("wall", ["/clock"])):
        with D.DdsTransport(domain, clock=clock, remap={"/clock": "/sim/clock"}) as tr:
            assert tr.unused_remaps() == unused


def test_cli_echo_of_a_driver_topic(domain, capsys):
    """A driver's topic (not ours) needs --type; an unknown type or a DDS setup error is one line."""
    from agrinav.cli import main
    from agrinav.ddsjob import message_class

    assert main(["dds", "echo", "/imu/data", "--domain-id", str(domain), "--timeout", "0.1"]) == 2
    assert "--type" in capsys.readouterr().err
    assert main(["dds", "echo", "/imu/data", "--type", "sensor_msgs/msg/Foo", "--timeout", "0.1"]) == 2
    assert "sensor_msgs/msg/Imu" in capsys.readouterr().err  # the known types are listed
    with pytest.raises(SystemExit):  # refused by the parser, naming the option
        main(["dds", "echo", "/scan", "--domain-id", "300", "--timeout", "0.1"])
    err = capsys.readouterr().err
    assert "argument --domain-id: a DDS domain id" in err and "must be in 0..232, got 300" in err
    assert "Traceback" not in err
    assert message_class("sensor_msgs/msg/Imu") is T.Imu

    lines: list[str] = []
    from agrinav.ddsjob import echo

    with D.DdsTransport(domain, topic_types={"/imu/data": T.Imu}) as pub:
        pub.advertise("/imu/data", T.Imu)

        def feed():
            wait_until(lambda: pub.matched("/imu/data") > 0)
            pub.publish("/imu/data", T.Imu(T.Header(1.0, "imu_link")))

        th = threading.Thread(target=feed, daemon=True)
        th.start()
        n = echo("/imu/data", domain_id=domain, count=1, timeout_s=10, msg_type=T.Imu, printer=lines.append)
        th.join(5)
    assert n == 1 and lines[0].startswith("/imu/data Imu")


def test_a_network_configuration_cyclone_refuses_is_one_error_line(tmp_path, monkeypatch, capsys):
    """CYCLONEDDS_URI naming an interface the machine lacks: DdsError naming the source, no traceback.
    (Domain 231 is outside the test blocks: the refused configuration stays cached for that id.)"""
    from agrinav.cli import main

    xml = tmp_path / "bad.xml"
    xml.write_text('<CycloneDDS xmlns="https://cdds.io/config"><Domain Id="any"><General><Interfaces>'
                   '<NetworkInterface name="nosuchif0"/></Interfaces></General></Domain></CycloneDDS>')
    monkeypatch.setenv("CYCLONEDDS_URI", f"file://{xml}")
    with pytest.raises(D.DdsError, match="refused the network configuration .CYCLONEDDS_URI."):
        D.DdsTransport(231)
    assert main(["dds", "echo", "/scan", "--domain-id", "231", "--timeout", "0.1"]) == 2
    err = capsys.readouterr().err
    assert "agrinav: error: " in err and "Traceback" not in err

def test_ros2_message_package_declares_every_agrinav_message():
    """ros2/agrinav_msgs builds our own types for ROS 2 from the one copy of the .msg files."""
    import re
    import xml.etree.ElementTree as ET
    from pathlib import Path

    from agrinav.runtime.bag import AGRINAV_MSGS, MSG_DIR

    pkg = Path(__file__).resolve().parent.parent / "ros2" / "agrinav_msgs"
    assert (pkg / "msg").resolve() == MSG_DIR.resolve()
    assert ET.parse(pkg / "package.xml").getroot().findtext("name") == "agrinav_msgs"
    listed = re.findall(r'"msg/(\w+)\.msg"', (pkg / "CMakeLists.txt").read_text())
    assert sorted(listed) == sorted(AGRINAV_MSGS) == sorted(p.stem for p in MSG_DIR.glob("*.msg"))


def test_record_a_live_topic_into_a_bag_and_read_it_back(domain, tmp_path):
    from agrinav.ddsjob import record
    from agrinav.runtime.bag import BagPlayer
    from agrinav.runtime.executor import Executor

    msgs = sample_messages(5.0, np.random.default_rng(3))
    out = tmp_path / "bag"
    with D.DdsTransport(domain) as pub:
        def feed():
            wait_until(lambda: pub.matched("/scan") > 0 and pub.matched("/gnss/status") > 0)
            for k in range(4):
                pub.publish("/scan", msgs["/scan"])
                pub.publish("/gnss/status", msgs["/gnss/status"])
                time.sleep(0.02)

        pub.advertise("/scan", T.LaserScan)
        pub.advertise("/gnss/status", T.GnssStatus)
        th = threading.Thread(target=feed, daemon=True)
        th.start()
        counts = record(["/scan", "/gnss/status"], out, domain_id=domain, wall_timeout_s=2.0)
        th.join(5)
    assert counts == {"/scan": 4, "/gnss/status": 4}
    got = []
    ex = Executor()
    ex.tap("/scan", got.append)
    BagPlayer(out, t0=0.0).run(ex)
    assert len(got) == 4
    assert_same(msgs["/scan"], got[0])
    with pytest.raises(ConfigError, match="already exists"):
        record(["/scan"], out, domain_id=domain, wall_timeout_s=0.1)
    with pytest.raises(ConfigError, match="unknown topic '/nope'"):
        record(["/nope"], tmp_path / "b2", domain_id=domain, wall_timeout_s=0.1)


def test_play_a_bag_onto_the_graph_in_recorded_time(domain, tmp_path):
    """`agrinav dds play`: a bag's messages on DDS with their recorded stamps, /clock following them."""
    from agrinav.ddsjob import play
    from agrinav.runtime.bag import BagRecorder
    from agrinav.runtime.executor import Executor

    ex = Executor(t0=1000.0)
    bag = tmp_path / "bag"
    rec = BagRecorder(ex, bag, ["/scan", "/cmd_vel"])
    for k in range(5):
        t = 1000.0 + 0.1 * k
        ex.schedule(t, lambda t=t: (ex.publish("/scan", T.LaserScan(T.Header(t, "laser"), ranges=np.ones(3))),
                                    ex.publish("/cmd_vel", T.Twist(T.Vector3(0.1 * k)))))
    ex.run_until(1001.0)
    rec.close()

    scans = []
    with D.DdsTransport(domain, clock="ros") as sub:
        sub.subscribe("/scan", scans.append)
        th = threading.Thread(target=lambda: sub.spin(until=lambda: len(scans) == 5, wall_timeout_s=20), daemon=True)
        th.start()
        st = play(bag, {"/scan": "/scan"}, domain_id=domain, rate=2.0, wait_for=["/scan"], wait_timeout_s=10)
        th.join(20)
        assert st["delivered"] == 5 and st["published"]["/scan"] == 5
        assert [m.header.stamp for m in scans] == pytest.approx([1000.0 + 0.1 * k for k in range(5)])
        assert sub.now() == pytest.approx(1000.4, abs=1e-6)  # /clock: the bag's own time
    assert 0.15 <= st["wall_s"] <= 1.5  # 0.4 s of bag at rate 2: paced, not a burst
    # a bag topic mapped onto one of ours of another type is refused before it plays, naming both types
    with pytest.raises(ConfigError, match="/cmd_vel carries geometry_msgs/msg/Twist"):
        play(bag, {"/scan": "/cmd_vel"}, domain_id=domain, rate=10.0)


def test_schedule_runs_one_shots_in_time_order(domain):
    with D.DdsTransport(domain, clock="sim", rate=0.0) as tr:
        order = []
        tr.schedule(0.3, lambda: order.append(("b", tr.now())))
        tr.schedule(0.1, lambda: order.append(("a", tr.now())))
        tr.add_timer(0.2, lambda: order.append(("tick", tr.now())))
        tr.spin(duration_s=0.45)
    assert order == [("a", pytest.approx(0.1)), ("tick", pytest.approx(0.2)), ("b", pytest.approx(0.3)),
                     ("tick", pytest.approx(0.4))]
    with pytest.raises(D.DdsError, match="finite"):
        tr.schedule(float("nan"), print)


def test_bench_dds_counts_log_kinds_and_writes_its_table(tmp_path):
    from agrinav.bench import dds as B

    log = ("2026-12-13 10:00:00,1 WARNING agrinav.spray_boom: local pose at t=1.25 refused (stamp 1.3 is after now 1.2)\n"
           "2026-12-13 10:00:01,2 WARNING agrinav.spray_boom: local pose at t=2.5 refused (stamp 2.6 is after now 2.4)\n"
           "2026-12-13 10:00:02,3 ERROR agrinav.runtime.dds: callback on /scan raised; the process goes on\n"
           "2026-12-13 10:00:03,4 INFO agrinav.dds: interrupted\n")
    kinds = B.warning_kinds(log)
    assert kinds == {"WARNING agrinav.spray_boom: local pose at t=# refused (stamp # is after now #)": 2,
                     "ERROR agrinav.runtime.dds: callback on /scan raised; the process goes on": 1}
    truth = {"cross_track_rms_m": 0.0024, "cross_track_max_m": 0.0048, "distance_travelled_m": 18.0,
             "stopped_fraction": 0.0, "cmd_vel_received": 600, "rows_messages_received": 600,
             "scan_to_rows_delay_ms_median": float("nan"), "scan_to_rows_delay_ms_p95": float("nan")}
    proc = {"returncode": 0, "messages_published": {"/cmd_vel": 600}, "stats": {"received": 10, "bad": 0},
            "warnings": kinds}
    spray = {"weeds_under_boom": 3, "weeds_sprayed": 1,
             "weed_outcomes": {"sprayed": 1, "closed: rice veto": 2}}
    r = {"machine": "test", "scenario": "spec", "overrides": [], "duration_s": 60.0, "domain_id": 201,
         "bench_s": 1.0, "in_process": {"truth": {**truth, "spray": spray}, "wall_s": 10.0},
         "dds": {"sim": {"truth": {**truth, "scan_to_rows_delay_ms_median": 1.6}, "wall_s": 60.0,
                         "messages_published": {"/scan": 600}, "stats": {"received": 5}, "unmatched_at_start": []},
                 "processes": {"navigation": proc, "spraying": {"failed": True, "returncode": 1, "log_tail": "boom"}}}}
    B.write(r, tmp_path)
    md = (tmp_path / "BENCH_DDS.md").read_text()
    assert "| cross-track RMS (cm) | 0.24 | 0.24 |" in md and "| /cmd_vel received | 600 | 600 |" in md
    assert "`spraying`: FAILED (exit 1)" in md and "2 x `WARNING agrinav.spray_boom" in md
    # the weeds' outcomes, most frequent first; n/a for the run that has none
    assert "| weed outcomes (`spray.weed_outcomes`) | 2 closed: rice veto, 1 sprayed | n/a |" in md
    assert json.loads((tmp_path / "bench_dds.json").read_text())["domain_id"] == 201


# ------------------------------------------------------------------------------------ the ROS 2 node graph


def _graph_probe(name="probe_node"):
    """A node with one publisher and two subscriptions of one topic (so one reader)."""
    from agrinav.runtime.node import Node

    n = Node(name)
    n.create_publisher(T.Twist, "/cmd_vel")
    n.create_subscription(T.LaserScan, "/scan", lambda m: None)
    n.create_subscription(T.LaserScan, "/scan", lambda m: None)
    return n


def test_discovery_info_bytes_match_hand_built_cdr(domain):
    """rmw_dds_common/ParticipantEntitiesInfo (Jazzy: 16-byte GIDs) written out by hand: the participant's
    GID, then per node its namespace, name, reader GIDs and writer GIDs; a GID is the entity's DDS GUID."""
    import struct

    from agrinav.runtime.bag import typestore

    with D.DdsTransport(domain) as tr:
        tr.add_node(_graph_probe())
        cdr = bytes(typestore().serialize_cdr(tr.graph_info(), D.DISCOVERY_TYPE))
        part = tr.participant.guid.bytes
        (reader,) = [r for t, _mt, r, _c in tr._readers if t == "/scan"]
        writer = tr._writers["/cmd_vel"][0]
        ns, name = b"/\x00", b"probe_node\x00"  # 2 bytes: ends at 26 -> pad to 28; name 11 bytes: 32 + 11 = 43 -> 44
        body = part + struct.pack("<I", 1) + struct.pack("<I", len(ns)) + ns + b"\x00" * 2
        body += struct.pack("<I", len(name)) + name + b"\x00"
        body += struct.pack("<I", 1) + reader.guid.bytes + struct.pack("<I", 1) + writer.guid.bytes
        assert cdr == b"\x00\x01\x00\x00" + body
        assert len(part) == 16 and part != reader.guid.bytes != writer.guid.bytes


def test_ros_discovery_info_names_our_nodes_to_a_late_joiner(domain):
    """What `ros2 node list` reads: our participant's sample on ros_discovery_info (no rt/ prefix, reliable,
    transient local), with every node added and the GUIDs of its readers and writers."""
    from cyclonedds.qos import Policy, Qos
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic

    from agrinav.runtime.bag import typestore

    with D.DdsTransport(domain, node_namespace="/tractor") as tr:
        tr.add_node(_graph_probe("row_probe"))
        tr.add_node(_graph_probe("spray_probe"))
        time.sleep(0.2)
        with D.DdsTransport(domain, ros_graph=False) as late:
            assert late._graph_writer is None  # ros_graph=False announces nothing
            qos = Qos(Policy.Reliability.Reliable(0), Policy.History.KeepLast(1), Policy.Durability.TransientLocal)
            reader = DataReader(late.participant, Topic(late.participant, D.DISCOVERY_TOPIC,
                                                        D.wire_type(D.DISCOVERY_TYPE)), qos=qos)
            got = []
            assert wait_until(lambda: got.extend(s for s in reader.take(N=10) if hasattr(s, "cdr")) or bool(got))
            info = typestore().deserialize_cdr(got[-1].cdr, D.DISCOVERY_TYPE)
            assert bytes(info.gid.data) == tr.participant.guid.bytes
            nodes = {n.node_name: n for n in info.node_entities_info_seq}
            assert set(nodes) == {"row_probe", "spray_probe"}
            assert {n.node_namespace for n in nodes.values()} == {"/tractor"}
            (scan_reader,) = [r for t, _mt, r, _c in tr._readers if t == "/scan"]
            for n in nodes.values():
                assert [bytes(g.data) for g in n.reader_gid_seq] == [scan_reader.guid.bytes]
                assert [bytes(g.data) for g in n.writer_gid_seq] == [tr._writers["/cmd_vel"][0].guid.bytes]
    with pytest.raises(D.DdsError, match="node_namespace"):
        D.DdsTransport(domain, node_namespace="tractor/")



def test_transports_in_threads_create_the_same_topics_at_once(domain):
    """Two transports of one process creating the same topics at the same moment (as the DDS tests
    and the in-process bench do) both get them: Cyclone refused one now and then when each thread
    built its own copy of a type."""
    D.idl_type.cache_clear()  # the first use of a type in a process is where they raced
    D.wire_type.cache_clear()
    trs = [D.DdsTransport(domain_id=domain, clock="wall") for _ in range(2)]
    barrier, errors = threading.Barrier(2), []

    def create(tr):
        barrier.wait()
        try:
            for topic, cls in topics.TOPICS.items():
                tr._dds_topic(topic, D.msgtype_of(cls))
        except Exception as e:  # noqa: BLE001 - the test reports whatever Cyclone raised
            errors.append(repr(e))

    try:
        threads = [threading.Thread(target=create, args=(tr,)) for tr in trs]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert not errors
        assert trs[0].used_topics() == trs[1].used_topics() == sorted(topics.TOPICS)
    finally:
        for tr in trs:
            tr.close()


class _FakeReader:
    """Stands in for a Cyclone reader: ``take`` hands over what has 'arrived' and runs ``on_take`` first."""

    def __init__(self, on_take=None):
        self.pending, self.on_take = [], on_take

    def arrive(self, cdr: bytes, stamp_ns: int) -> None:
        info = type("Info", (), {"valid_data": True, "source_timestamp": stamp_ns})()
        self.pending.append(type("Sample", (), {"sample_info": info, "cdr": cdr})())

    def take(self, N: int):
        if self.on_take:
            self.on_take()
        got, self.pending = self.pending[:N], self.pending[N:]
        return got


def test_a_clock_arriving_during_a_delivery_is_delivered_before_what_came_with_it(domain):
    """A ``ros``-clock follower reads /clock after its other readers. A clock and a message stamped at it
    that arrive while the readers are being read are then both in the batch, the clock first; read in the
    other order, the message reached its node while the node's clock was still at the old time."""
    from agrinav.runtime.bag import s_to_stamp, typestore

    ts = typestore()
    Clock, Time = ts.types[D.CLOCK_TYPE], ts.types["builtin_interfaces/msg/Time"]

    def clock_cdr(t):
        sec, nsec = s_to_stamp(t)
        return bytes(ts.serialize_cdr(Clock(clock=Time(sec=sec, nanosec=nsec)), D.CLOCK_TYPE))

    with D.DdsTransport(domain, clock="ros") as tr:
        seen = []
        tr.subscribe(topics.LOCAL_ODOM, lambda m: seen.append((m.header.stamp, tr.now())))
        clock = _FakeReader()
        clock.arrive(clock_cdr(1.0), 1_000)

        def a_new_clock_and_a_pose_stamped_at_it_arrive():
            if not seen and not pose.pending:
                clock.arrive(clock_cdr(2.0), 2_000)
                odom = sample_messages(2.0, np.random.default_rng(0))["/odom"]  # the local pose: an Odometry
                pose.arrive(D.encode(odom)[0], 2_001)

        pose = _FakeReader(on_take=a_new_clock_and_a_pose_stamped_at_it_arrive)
        tr._readers = [(t, mt, clock if t == D.CLOCK_TOPIC else pose, c) for t, mt, _r, c in tr._readers]
        assert [t for t, *_ in tr._readers] == [D.CLOCK_TOPIC, topics.LOCAL_ODOM]  # the clock's reader is made first
        tr._deliver()
        assert seen == [(pytest.approx(2.0), pytest.approx(2.0))]


def test_reset_rows_reaches_the_row_detection_node(domain, capsys):
    """`agrinav dds reset-rows`: one /rows/reset, delivered reliably to a row detection node on another
    participant, which forgets its corridor; with no reader nothing is sent and the exit status is 1."""
    from agrinav.cli import main
    from agrinav.nodes.row_detection import RowDetectionNode

    assert main(["dds", "reset-rows", "--domain-id", str(domain), "--timeout", "0.3"]) == 1
    assert "no reader of /rows/reset matched" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["dds", "reset-rows", "--domain-id", str(domain), "--timeout", "inf"])
    assert "--timeout" in capsys.readouterr().err
    with D.DdsTransport(domain) as tr:
        node = RowDetectionNode()
        tr.add_node(node)
        th = threading.Thread(target=lambda: tr.spin(until=lambda: node.resets > 0, wall_timeout_s=15), daemon=True)
        th.start()
        assert main(["dds", "reset-rows", "--domain-id", str(domain), "--timeout", "10"]) == 0
        out = capsys.readouterr().out.splitlines()
        assert out[0] == "dds: /rows/reset sent to 1 reader of /rows/reset (acknowledged)"
        assert "no /navigation/status on the graph" in out[1]  # only the row node runs here
        th.join(15)
    assert node.resets == 1
    from agrinav.nodes.centerline import CenterlineNode

    with D.DdsTransport(domain) as tr:  # with the row follower: what it says after the reset is printed
        node = RowDetectionNode()
        tr.add_node(node)
        tr.add_node(CenterlineNode())
        th = threading.Thread(target=lambda: tr.spin(until=lambda: node.resets > 0, wall_timeout_s=15), daemon=True)
        th.start()
        assert main(["dds", "reset-rows", "--domain-id", str(domain), "--timeout", "10"]) == 0
        out = capsys.readouterr().out.splitlines()
        th.join(15)
    assert out[1].startswith("  navigation now: WAITING for ") and "(stop: waiting for rows and localization" in out[1]
    assert float(out[1].split(" for ")[1].split(" s ")[0]) < 30.0  # how long, not a wall-clock stamp
