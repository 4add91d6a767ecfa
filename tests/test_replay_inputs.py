"""`agrinav replay` on inputs it cannot play: topic maps that do not fit the bag, damaged or non-bag files,
a --mask-fix window that drops nothing. Each is one error line (exit status 2), never a traceback."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from agrinav.cli import main
from agrinav.config import ConfigError
from agrinav.msgs import types as T
from agrinav.runtime import bag as B
from agrinav.runtime.executor import Executor


@pytest.fixture(scope="module")
def sim_bag(tmp_path_factory) -> Path:
    """A 12 s `agrinav sim --record` bag (our /imu, /odom, /fix, /scan, ... no GNSS outage)."""
    from agrinav.scenario import load_scenario
    from agrinav.simjob import run_scenario

    out = tmp_path_factory.mktemp("sim")
    sc = load_scenario("spec", ["duration_s=12", "gnss.outages=[]", "detection.enabled=false"])
    run_scenario(sc, out, report=False, record_bag=True)
    return out / "bag"


def _write_bag(path: Path, steps, storage: str = "mcap", extra=None) -> Path:
    """A ROS 2 bag written with rosbags: ``steps`` is a list of (t, [(topic, our message), ...]), each written
    at receive time ``t``; ``extra(w, conns, ts, t)`` may write more at each step."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = B.typestore()
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    conns: dict = {}
    with Writer(path, version=9, storage_plugin=plugin) as w:
        for t, msgs in steps:
            for topic, msg in msgs:
                ros, name = B.to_ros(msg)
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, name, typestore=ts)
                w.write(conns[topic], int(round(t * 1e9)), ts.serialize_cdr(ros, name))
            if extra is not None:
                extra(w, conns, ts, t)
    return path


def _small_bag(path: Path, storage: str = "mcap", with_fix: bool = True, pose_stamped: bool = False) -> Path:
    """/imu and /odom (and /fix) at 20 Hz for 10 s, written with rosbags; a PoseStamped /pose if asked."""

    def step(t):
        msgs = [("/imu", T.Imu(T.Header(t, "base_link"))), ("/odom", T.Odometry(T.Header(t, "odom")))]
        if with_fix:
            msgs.append(("/fix", T.NavSatFix(T.Header(t, "gps"), latitude=35.0, longitude=139.0)))
        return t, msgs

    def pose(w, conns, ts, t):
        if pose_stamped:
            name = "geometry_msgs/msg/PoseStamped"
            c = ts.types
            ros = c[name](header=c["std_msgs/msg/Header"](stamp=c["builtin_interfaces/msg/Time"](
                sec=int(t), nanosec=int(round((t % 1) * 1e9))), frame_id="map"),
                pose=c["geometry_msgs/msg/Pose"](position=c["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                                                 orientation=c["geometry_msgs/msg/Quaternion"](
                                                     x=0.0, y=0.0, z=0.0, w=1.0)))
            if "/pose" not in conns:
                conns["/pose"] = w.add_connection("/pose", name, typestore=ts)
            w.write(conns["/pose"], int(round(t * 1e9)), ts.serialize_cdr(ros, name))

    return _write_bag(path, [step(0.05 * k) for k in range(200)], storage, extra=pose)


def _replay(capsys, *args) -> tuple[int, str, str]:
    rc = main(["replay", *[str(a) for a in args]])
    out, err = capsys.readouterr()
    return rc, out, err


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.startswith("agrinav: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# ---------------------------------------------------------------- topic maps


def test_a_bag_topic_of_another_type_is_refused_naming_both_types(sim_bag, tmp_path, capsys):
    rc, _, err = _replay(capsys, sim_bag, "--topic-map", "/odom=/fix", "--topic-map", "/imu=/imu", "--no-plot",
                         "--out", tmp_path / "o")
    line = _one_error_line(err)
    assert rc == 2
    assert "/odom" in line and "nav_msgs/msg/Odometry" in line and "sensor_msgs/msg/NavSatFix" in line
    assert not (tmp_path / "o" / "metrics.json").exists()


def test_two_bag_topics_onto_one_of_ours_are_refused(sim_bag, tmp_path, capsys):
    rc, _, err = _replay(capsys, sim_bag, "--topic-map", "/odom=/odom", "--topic-map", "/odom/lidar=/odom",
                         "--no-plot", "--out", tmp_path / "o")
    line = _one_error_line(err)
    assert rc == 2 and "/odom/lidar" in line and "both mapped onto /odom" in line


def test_a_type_we_do_not_convert_is_an_error_not_a_silent_run(tmp_path, capsys):
    bag = _small_bag(tmp_path / "b", with_fix=False, pose_stamped=True)
    rc, _, err = _replay(capsys, bag, "--topic-map", "/pose=/fix", "--topic-map", "/imu=/imu", "--no-plot",
                         "--out", tmp_path / "o")
    line = _one_error_line(err)
    assert rc == 2 and "/pose" in line and "geometry_msgs/msg/PoseStamped" in line and "does not convert" in line


def test_a_destination_the_node_does_not_read_is_refused(sim_bag, tmp_path, capsys):
    rc, _, err = _replay(capsys, sim_bag, "--topic-map", "/scan=/scan", "--topic-map", "/imu=/imu", "--no-plot",
                         "--out", tmp_path / "o")
    line = _one_error_line(err)
    assert rc == 2 and "/scan" in line and "/fix, /imu, /odom" in line


def test_nothing_mapped_onto_fix_warns_and_the_summary_says_so(sim_bag, tmp_path, capsys):
    rc, out, err = _replay(capsys, sim_bag, "--topic-map", "/imu=/imu", "--topic-map", "/odom=/odom",
                           "--imu-to-base", "identity", "--no-plot", "--out", tmp_path / "o")
    assert rc == 0, err
    assert "WARNING agrinav.replay: nothing is mapped onto /fix" in err  # the CLI logs to stderr
    assert "no /fix played" in out and "nan" not in out.lower()


def test_check_mapping_in_the_library():
    bag_topics = {"/wheel/odometry": ("nav_msgs/msg/Odometry", 3), "/gps": ("sensor_msgs/NavSatFix", 2),
                  "/twist": ("geometry_msgs/msg/TwistStamped", 1)}
    B.check_mapping({"/gps": "/fix", "/wheel/odometry": "/odom", "/twist": "/cmd_vel"}, bag_topics)  # fits
    B.check_mapping({"/absent": "/fix"}, bag_topics)  # a topic the bag lacks is the caller's to judge
    with pytest.raises(ConfigError, match="/wheel/odometry is nav_msgs/msg/Odometry, but /fix carries"):
        B.check_mapping({"/wheel/odometry": "/fix"}, bag_topics)
    with pytest.raises(ConfigError, match="not one of our topics"):
        B.check_mapping({"/gps": "/gps/fix"}, bag_topics)
    assert set(B.FROM_ROS) == set(B.CONVERTS_TO)  # every converter says what it gives


# ---------------------------------------------------------------- --mask-fix that drops nothing


def test_a_mask_past_the_end_of_the_bag_is_an_error(sim_bag, tmp_path, capsys):
    rc, out, err = _replay(capsys, sim_bag, "--mask-fix", "100:160", "--no-plot", "--out", tmp_path / "o")
    line = _one_error_line(err)
    assert rc == 2 and "100:160 removes no fix" in line and "lasts 12.0 s" in line and "drift" not in out


def test_a_mask_on_a_bag_without_fixes_is_an_error(tmp_path, capsys):
    bag = _small_bag(tmp_path / "b", with_fix=False)
    rc, _, err = _replay(capsys, bag, "--mask-fix", "2:5", "--no-plot", "--out", tmp_path / "o")
    line = _one_error_line(err)
    assert rc == 2 and "2:5 removes no fix" in line and "plays no /fix" in line


def test_the_mask_check_counts_in_the_runs_time_base(tmp_path):
    """/odom from 0 s, /imu and /fix from 0.5 s (fixes at 0.5, 1.5, ... s of the run's clock, which starts
    with the first message of any mapped topic): the window 1.2-1.8 s holds one fix. The check used to count
    on a clock started by /imu and /fix alone (fixes at 0, 1, 2 s there) and refused the window."""
    from agrinav.replay import calibrate_yaw, load_params

    def step(k):
        t = 0.05 * k
        msgs = [("/odom", T.Odometry(T.Header(t, "odom")))]
        if t >= 0.5:
            msgs.append(("/imu", T.Imu(T.Header(t, "base_link"))))
        if t >= 0.5 and k % 20 == 10:
            msgs.append(("/fix", T.NavSatFix(T.Header(t, "gps"), latitude=35.0, longitude=139.0)))
        return t, msgs

    path = _write_bag(tmp_path / "late_imu", [step(k) for k in range(100)])
    tm = {"/imu": "/imu", "/odom": "/odom", "/fix": "/fix"}
    cal = calibrate_yaw(path, tm, load_params([])[0], (1.2, 1.8))
    assert cal["fixes_in_outage"] == 1 and cal["fix_span_s"][0] == pytest.approx(0.5)
    m = B.BagPlayer(path, tm).mask("/fix", [(1.2, 1.8)])
    m.run(Executor())
    assert m.stats["masked"] == {"/fix": 1}  # the run drops exactly that one


# ---------------------------------------------------------------- damaged and non-bag inputs


def _damage(kind: str, tmp_path: Path) -> Path:
    if kind in ("mcap_truncated", "mcap_random_tail", "mcap_random_middle", "bad_metadata", "no_metadata"):
        bag = _small_bag(tmp_path / "b")
        f = bag / "b.mcap"
        data = bytearray(f.read_bytes())
        if kind == "mcap_truncated":
            f.write_bytes(bytes(data[: len(data) // 2]))
        elif kind == "mcap_random_tail":  # the summary section: topics() itself fails
            data[-900:-700] = bytes(range(56, 256))
            f.write_bytes(bytes(data))
        elif kind == "mcap_random_middle":  # the index is fine: the damage is met while playing
            off = int(len(data) * 0.4)
            data[off:off + 2000] = b"\xff" * 2000
            f.write_bytes(bytes(data))
        elif kind == "bad_metadata":
            (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [\n")
        else:
            (bag / "metadata.yaml").unlink()
        return bag
    if kind == "sqlite_damaged":
        bag = _small_bag(tmp_path / "b", storage="sqlite3")
        f = bag / "b.db3"
        data = f.read_bytes()
        f.write_bytes(data[: len(data) // 2])
        return bag
    if kind == "ros1_truncated":
        from rosbags.rosbag1 import Writer

        path = tmp_path / "r.bag"
        with Writer(path) as w:
            ts = B.typestore()
            c = w.add_connection("/fix", "sensor_msgs/msg/NavSatFix", typestore=ts)
            for k in range(100):
                ros, name = B.to_ros(T.NavSatFix(T.Header(float(k), "gps"), latitude=35.0))
                w.write(c, k * 10**9, ts.serialize_ros1(ros, name))
        data = path.read_bytes()
        path.write_bytes(data[: len(data) - 100])
        return path
    path = tmp_path / "notes.txt"
    path.write_text("not a bag\n")
    return path


DAMAGE = ["mcap_truncated", "mcap_random_tail", "mcap_random_middle", "bad_metadata", "no_metadata",
          "sqlite_damaged", "ros1_truncated", "text_file"]


@pytest.mark.parametrize("kind", DAMAGE)
def test_a_damaged_or_non_bag_input_is_one_error_line(kind, tmp_path, capsys):
    path = _damage(kind, tmp_path)
    rc, _, err = _replay(capsys, path, "--no-plot", "--out", tmp_path / "o")
    line = _one_error_line(err)
    assert rc == 2 and str(path) in line, line


def test_damage_met_while_playing_is_a_bag_error(tmp_path):
    path = _damage("mcap_random_middle", tmp_path)
    assert set(B.BagPlayer(path).topics()) == {"/imu", "/odom", "/fix"}  # the index reads fine
    player = B.BagPlayer(path)
    with pytest.raises(B.BagError, match="not a readable bag") as e:
        player.run(Executor())
    assert str(e.value).startswith(str(path)) and player.done and player.error is e.value


def test_a_bag_that_ends_before_its_index_says_is_damaged(tmp_path):
    bag = _small_bag(tmp_path / "b")
    f = bag / "b.mcap"
    data = bytearray(f.read_bytes())
    off = int(len(data) * 0.4)
    data[off:off + 2000] = bytes(2000)  # zero record lengths: the reader stops early without an error
    f.write_bytes(bytes(data))
    with pytest.raises(B.BagError, match="only [0-9]+ of the 600 messages its index lists could be read"):
        B.BagPlayer(bag).run(Executor())


def test_metadata_yaml_stands_for_its_bag_directory(tmp_path):
    bag = _small_bag(tmp_path / "b")
    assert B.BagPlayer(bag / "metadata.yaml").topics() == B.BagPlayer(bag).topics()
    from agrinav.replay import replay_localization

    m = replay_localization(bag / "metadata.yaml", None, plot=False)
    assert m["bag"]["path"] == str(bag) and m["bag"]["delivered"]["/imu"] == 200


def test_a_copy_of_a_good_bag_still_plays(tmp_path):
    # the checks refuse what is damaged, not what is fine: the same bag, undamaged, plays every message
    bag = _small_bag(tmp_path / "b")
    shutil.copytree(bag, tmp_path / "c")
    player = B.BagPlayer(tmp_path / "c")
    player.run(Executor())
    assert player.error is None and player.stats["delivered"] == 600
