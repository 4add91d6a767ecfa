"""End to end: a short closed-loop scenario, its metrics at relaxed bounds, and its outputs."""

import json
import math

import numpy as np

import pytest

from agrinav.scenario import load_scenario
from agrinav.simjob import run_scenario

REQUIRED = [
    "localization.drift_at_outage_end_m", "localization.rmse_m", "localization.max_error_m",
    "localization.nees_mean", "rows.confidence_min", "rows.detection_rate", "control.cross_track_rms_m",
    "control.cross_track_max_m", "gnss.outage_detected_s", "gnss.reacquired_s", "timing.real_time_factor",
    "timing.row_detect_ms_median",
]


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    sc = load_scenario("spec", ["duration_s=25", "gnss.outages=[[12, 20]]", "seed=1"])
    return run_scenario(sc, out, report=True), out


def test_metrics_keys_and_relaxed_bounds(short_run):
    res, out = short_run
    m = json.loads((out / "metrics.json").read_text())
    for key in REQUIRED:
        group, name = key.split(".", 1)
        assert name in m[group], key
    L, R, C, G = m["localization"], m["rows"], m["control"], m["gnss"]
    assert L["drift_at_outage_end_m"] < 0.6
    assert L["rmse_m"] < 0.5
    assert R["confidence_min"] > 0.7 and R["detection_rate"] > 0.9
    assert C["cross_track_rms_m"] < 0.05 and C["cross_track_max_m"] < 0.15
    assert 12.0 < G["outage_detected_s"] <= 15.0  # 2 s switch after the last fix before 12 s
    assert 20.0 <= G["reacquired_s"] <= 23.0
    assert C["speed_mean_mps"] == pytest.approx(0.3, abs=0.03)


def test_outputs_written(short_run):
    _res, out = short_run
    for name in ("report.html", "metrics.json", "series.npz", "scenario.yaml", "position.png", "gnss_status.png",
                 "crop_rows.png", "centerline.png", "controller.png", "field_map.png", "spray_map.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    html = (out / "report.html").read_text()
    assert "drift_at_outage_end_m" in html and "2.46" in html  # our number beside the spec's


def test_spraying_path_runs_in_the_main_job(short_run):
    res, _ = short_run
    sp = res.metrics["spray"]
    assert sp["enabled"] and sp["model"] == "bundled"
    assert sp["frames"] == 50 and sp["frames_used"] == 50  # 2 Hz for 25 s, none dropped
    assert sp["commands"] == 500 and sum(sp["reasons"].values()) == pytest.approx(1.0)
    assert sp["rice_plants_seen"] > 50 and sp["weeds_seen"] > 3
    assert sp["rice_plants_sprayed"] == 0  # the veto, with the real detector on rendered frames
    assert sum(sp["weed_outcomes"].values()) == sp["weeds_under_boom"]  # one outcome per weed under the boom
    assert sp["weed_outcomes"].get("sprayed", 0) <= sp["weeds_sprayed"]
    vc = sp["veto_causes"]  # per weed under the boom that the CNN found in some frame
    assert set(vc) == {"found", "near", "twin", "real_rice", "loose_rice", "other", "true_rice_near", "cnn_only",
                       "frames_unmatched"}
    assert vc["frames_unmatched"] == 0  # every detection frame joined to its camera frame
    assert 1 <= vc["found"] <= sp["weeds_under_boom"] and 1 <= vc["near"] <= vc["found"]
    assert max(vc["twin"], vc["real_rice"], vc["loose_rice"], vc["other"], vc["cnn_only"]) <= vc["near"]


def test_oracle_detector_sprays_weeds_and_never_rice(tmp_path):
    # true boxes as detections: every weed clear of rice is sprayable, rice never is
    sc = load_scenario("spec", ["duration_s=30", "gnss.outages=[]", "seed=2", "detection.model=oracle",
                                "field.weed_density_per_m2=4"])
    res = run_scenario(sc, tmp_path, report=False)
    sp = res.metrics["spray"]
    assert sp["rice_plants_sprayed"] == 0
    assert sp["weeds_under_boom"] >= 6 and sp["weeds_sprayed"] >= 3
    assert 0.0 < sp["sprayed_fraction"] < 0.2  # spot spraying, not broadcast
    vc = sp["veto_causes"]  # true boxes: every weed is found, and no rice box is a false one
    assert vc["found"] >= sp["weeds_under_boom"] - 1 and vc["other"] == vc["loose_rice"] == vc["cnn_only"] == 0
    assert vc["real_rice"] <= vc["true_rice_near"] and vc["frames_unmatched"] == 0
    oc = sp["weed_outcomes"]
    assert sum(oc.values()) == sp["weeds_under_boom"]
    assert oc["sprayed"] == round(sp["weed_hit_rate"] * sp["weeds_under_boom"])  # sprayed and under the boom
    # the GPS-logged spray map: one WGS84 polygon per open nozzle-command, placed with the fused pose
    from agrinav.report.spray import sprayed_patches

    log = json.loads((tmp_path / "spray_log.geojson").read_text())
    feats = log["features"]
    assert len(feats) == int(np.asarray(res.series["spray.open"]).sum()) > 0
    frame = sc.gnss.local_frame()
    est = sprayed_patches(res.series, sc.spray.boom, pose="pose")
    truth = sprayed_patches(res.series, sc.spray.boom)
    for f, q_est, q_true in zip(feats, est, truth):
        ring = f["geometry"]["coordinates"][0]
        assert len(ring) == 5 and ring[0] == ring[-1]
        enu = np.array([frame.to_enu(lat, lon)[:2] for lon, lat in ring[:4]])
        np.testing.assert_allclose(enu, q_est, atol=2e-3)  # lon/lat round trip within 2 mm
        # where the tractor believes it sprayed vs where the liquid landed: the map-frame localization error
        assert np.abs(q_est - q_true).max() < 0.3
        assert 0 <= f["properties"]["nozzle"] < sc.spray.boom.nozzle_count
    assert 0.0 <= sp["log_offset_m_median"] <= sp["log_offset_m_max"] < 0.3


def test_blind_spraying_path_sprays_nothing():
    sc = load_scenario("spec", ["duration_s=12", "gnss.outages=[]", "detection.model=oracle",
                                "camera_sim.rate_hz=0.05"])  # one frame at 13 ms, then nothing
    sp = run_scenario(sc, None, report=False).metrics["spray"]
    assert sp["frames"] == 1 and sp["sprayed_fraction"] == 0.0
    assert sp["reasons"].get("closed: perception stale", 0) > 0.8


def test_deterministic_for_a_seed():
    sc = load_scenario("spec", ["duration_s=6", "gnss.outages=[]", "seed=4"])
    a = run_scenario(sc, None, report=False).metrics
    b = run_scenario(load_scenario("spec", ["duration_s=6", "gnss.outages=[]", "seed=4"]), None, report=False).metrics
    for g in ("localization", "rows", "control", "spray"):
        for k, v in a[g].items():
            if isinstance(v, float) and math.isfinite(v) and not k.endswith(("_ms_median", "_ms_p95")):  # wall clock
                assert b[g][k] == v, (g, k)


def test_lost_rows_stop_the_tractor():
    # rows end 6 m into the run: past their end the rows are lost and the tractor must stop
    sc = load_scenario("spec", ["duration_s=40", "gnss.outages=[]", "field.row_length_m=8", "field.row_start_m=-2",
                                "detection.enabled=false"])
    res = run_scenario(sc, None, report=False)
    s = res.series
    assert "stop: rows lost" in res.metrics["safety"]["stop_reasons"]
    assert abs(s["cmd.v"][-1]) < 1e-9
    assert res.metrics["control"]["stop_episodes"] == 1  # one stop at the rows' end, the start-up wait not counted
    # it stopped near the end of the rows, not far beyond
    assert s["truth.x"][-1] < 8.0


def test_record_bag_of_a_run(tmp_path):
    from agrinav.runtime.bag import BagPlayer

    sc = load_scenario("spec", ["duration_s=3", "gnss.outages=[]", "detection.enabled=false"])
    res = run_scenario(sc, tmp_path, report=False, record_bag=True)
    player = BagPlayer([tmp_path / "bag"])
    try:
        topics_in_bag = player.topics()
    finally:
        player.close()
    for topic in ("/scan", "/imu", "/odom", "/fix", "/crop_row_state", "/cmd_vel", "/localization/pose"):
        assert topic in topics_in_bag, topic
        assert topics_in_bag[topic][1] == res.metrics["messages"][topic], topic
