"""`agrinav replay-rows`: a bag's scans and wheel odometry through the unchanged row detection node. A
recording of the simulator replays to the row states the simulator's own run measured; bad maps and
bags without scans are one error line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agrinav.cli import main
from agrinav.config import ConfigError
from agrinav.replay_rows import replay_rows


@pytest.fixture(scope="module")
def gap_recording(tmp_path_factory):
    """A 30 s closed-loop run over a 5 m gap, recorded as a ROS 2 bag (the tractor stops: rows lost)."""
    out = tmp_path_factory.mktemp("rec")
    assert main(["sim", "--scenario", "gap", "--record", "--set", "detection.enabled=false",
                 "--set", "field.gap_length_m=5", "--set", "duration_s=30", "--set", "gnss.outages=[]",
                 "--quiet", "--no-report", "--out", str(out)]) == 0
    return out


def test_a_recording_replays_to_the_simulators_own_row_states(gap_recording, tmp_path, capsys):
    sim_rows = json.loads((gap_recording / "metrics.json").read_text())["rows"]
    assert main(["replay-rows", str(gap_recording / "bag"), "--out", str(tmp_path / "r")]) == 0
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())
    r = m["rows"]
    assert r["scans"] == sim_rows["scans"] == 300
    # the same scans and odometry in the same order: the same row states (ranges are float32 in a bag)
    assert r["detection_rate"] == sim_rows["detection_rate"] and r["lost_fraction"] == sim_rows["lost_fraction"]
    assert r["confidence_mean"] == pytest.approx(sim_rows["confidence_mean"], abs=1e-5)
    assert m["bag"]["topic_map"] == {"/scan": "/scan", "/odom": "/odom"} and m["bag"]["odometry"]
    ep = m["lost_episodes"]
    assert len(ep) == 1 and ep[0]["t_s"] > 6.0 / 0.3 and ep[0]["reason"].startswith("rows lost:")  # past the gap
    assert ep[0]["open"] and ep[0]["end_s"] is None  # the tractor stopped in the gap: lost to the end
    assert 0.0 < m["rows_found_s"] < 2.0  # the start-up before the rows were found is not an episode
    assert m["bag"]["odom_messages"] > 0 and m["bag"]["scan_stamps"] == {"zero_stamp": 0, "backwards": 0}
    assert sum(m["refused_lines"].values()) > 0 and m["row_detect_ms_median"] > 0
    assert (tmp_path / "r" / "rows.png").is_file()
    out = capsys.readouterr().out
    assert "replayed rec" in out and "300 scans" in out  # the recording's folder names it, not "bag"
    assert "corridor lost 1 time after the rows were found; first at" in out and "still lost at the end" in out


def test_parameters_come_from_the_scenario(gap_recording):
    """Each group the node reads, changed alone against the recording's own scenario, moves what it drives."""
    bag = gap_recording / "bag"
    base = replay_rows(bag, _scenario([]))
    spacing = replay_rows(bag, _scenario(["rows.expected_row_spacing_m=0.3"]))
    assert spacing["parameters"]["rows"]["expected_row_spacing_m"] == 0.3
    assert spacing["rows"]["detection_rate"] != base["rows"]["detection_rate"]
    strict = replay_rows(bag, _scenario(["row_tracker.max_angle_jump_rad=0.01"]))  # row_tracker.*
    assert strict["parameters"]["row_tracker"]["max_angle_jump_rad"] == 0.01
    assert sum(strict["refused_lines"].values()) > sum(base["refused_lines"].values())
    ahead = replay_rows(bag, _scenario(["lidar.mount_x_m=0.5"]))  # the LiDAR's mounting
    assert ahead["parameters"]["lidar_mount_x_m"] == 0.5
    assert ahead["rows"]["confidence_mean"] != base["rows"]["confidence_mean"]


def _scenario(overrides):
    from agrinav.scenario import load_scenario

    return load_scenario("gap", overrides)


def test_bad_maps_and_bags_without_scans_are_one_error(gap_recording, tmp_path, capsys):
    bag = gap_recording / "bag"
    with pytest.raises(ConfigError, match="/lidar/scan not in the bag .its topics: .*/scan"):
        replay_rows(bag, topic_map={"/lidar/scan": "/scan"})
    with pytest.raises(ConfigError, match="nothing plays onto /scan"):
        replay_rows(bag, topic_map={"/odom": "/odom"})
    with pytest.raises(ConfigError, match="/imu"):  # a destination the node does not read
        replay_rows(bag, topic_map={"/scan": "/imu"})
    with pytest.raises(ConfigError, match="nav_msgs/msg/Odometry"):  # the wrong type onto /scan
        replay_rows(bag, topic_map={"/odom": "/scan"})
    assert main(["replay-rows", str(tmp_path / "nothing")]) == 2
    assert "no such file or directory" in capsys.readouterr().err
    (tmp_path / "afile").write_text("")
    assert main(["replay-rows", str(bag), "--out", str(tmp_path / "afile")]) == 2  # before anything plays
    assert "--out" in capsys.readouterr().err


def _rewrite(src, dst, keep, edit=None):
    """A copy of bag ``src`` with the topics ``keep`` ({bag topic: its name in the copy}); ``edit(topic, msg)``
    may change or drop (None) a message."""
    from agrinav.runtime.bag import BagPlayer, BagRecorder
    from agrinav.runtime.executor import Executor

    ex = Executor()
    rec = BagRecorder(ex, dst, sorted(set(keep.values())))
    player = BagPlayer(src, keep)
    if edit is not None:
        for topic in keep.values():
            player.transform(topic, lambda m, t=topic: edit(t, m))
    player.run(ex)
    rec.close()
    return dst


def test_a_loss_the_rows_recover_from_has_its_end_and_a_driver_topic_needs_a_map(tmp_path):
    """Scans blanked for 2.5 s mid-run: one episode, closed when the rows are found again; the scans under a
    driver's name play only with a map, and the error names the bag's own LaserScan topic."""
    rec = tmp_path / "rec"
    assert main(["sim", "--record", "--set", "detection.enabled=false", "--set", "duration_s=20",
                 "--set", "gnss.outages=[]", "--quiet", "--no-report", "--out", str(rec)]) == 0
    def blank(topic, msg):
        if topic == "/front/scan" and 8.0 <= msg.header.stamp < 10.5:
            msg.ranges = np.full_like(msg.ranges, np.inf)  # nothing in range
        return msg

    bag = _rewrite(rec / "bag", tmp_path / "front", {"/scan": "/front/scan", "/odom": "/odom"}, blank)
    with pytest.raises(ConfigError, match="map one of its LaserScan topics: --topic-map /front/scan=/scan"):
        replay_rows(bag)
    m = replay_rows(bag, topic_map={"/front/scan": "/scan", "/odom": "/odom"})
    (ep,) = m["lost_episodes"]
    assert 8.0 < ep["t_s"] < 10.5 < ep["end_s"] < 13.0 and not ep.get("open")
    only_scans = _rewrite(rec / "bag", tmp_path / "scans", {"/scan": "/scan"})
    m = replay_rows(only_scans)
    assert not m["bag"]["odometry"] and m["bag"]["odom_messages"] == 0
