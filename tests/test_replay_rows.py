"""`agrinav replay-rows`: a bag's scans and wheel odometry through the unchanged row detection node. A
recording of the simulator replays to the row states the simulator's own run measured; bad maps and
bags without scans are one error line."""

from __future__ import annotations

import json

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
    assert ep and ep[0]["t_s"] > 6.0 / 0.3 and ep[0]["reason"].startswith("rows lost:")  # past the gap's start
    assert sum(m["refused_lines"].values()) > 0 and m["row_detect_ms_median"] > 0
    assert (tmp_path / "r" / "rows.png").is_file()
    out = capsys.readouterr().out
    assert "300 scans" in out and "corridor lost 1 time; first at" in out


def test_parameters_come_from_the_scenario(gap_recording):
    # a spacing far from the field's: the detector's band filter keeps other points, the figures move
    base = replay_rows(gap_recording / "bag")["rows"]
    other = replay_rows(gap_recording / "bag", _scenario(["rows.expected_row_spacing_m=0.3"]))
    assert other["parameters"]["expected_row_spacing_m"] == 0.3
    assert other["rows"]["detection_rate"] != base["detection_rate"]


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
