"""The LiDAR term of the weed gate (agrinav.fusion.lidar_evidence) and its use in the spray node."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agrinav.config import ConfigError
from agrinav.fusion.camera import CameraParams, GroundCamera
from agrinav.fusion.lidar_evidence import (CONTRADICTED, NEUTRAL, SUPPORTED, LidarEvidenceParams, fuse_weed_scores,
                                           in_corridor, row_lines_odom, scan_evidence, scan_problem, weed_evidence)
from agrinav.msgs import CropRowState, Header, LaserScan, RowLine, topics
from agrinav.nodes.spray import SprayNode, SprayNodeParams
from agrinav.runtime.node import Recorder
from agrinav.sim.sensors import LidarParams, LidarSensor
from agrinav.spray import geometry
from agrinav.spray.boom import BoomParams
from agrinav.spray.discrimination import DiscriminationParams
from messages import ground_detections, local_pose

ROW_Y = 0.38  # rows at y = +-0.38 m (a 0.76 m corridor)
WEED = (1.2, 0.05)  # a tall weed in the corridor, odom = base_link at the start
ON = LidarEvidenceParams(boost=0.2, penalty=0.3)


def _field(weed_height=0.3, world=(0.0, 0.0, 0.0), mount_x=0.0):
    """Two rows of rice hills (0.45 m tall) and one weed, in a local frame placed at ``world`` (x, y, yaw)
    in odom; the LiDAR sees plants taller than 0.2 m."""
    xs = np.arange(-2.0, 6.0, 0.17)
    px = np.concatenate([xs, xs, [WEED[0]]])
    py = np.concatenate([np.full_like(xs, ROW_Y), np.full_like(xs, -ROW_Y), [WEED[1]]])
    radius = np.concatenate([np.full(2 * len(xs), 0.04), [0.025]])
    height = np.concatenate([np.full(2 * len(xs), 0.45), [weed_height]])
    pw = geometry.transform(np.stack([px, py], axis=1), *world)
    return LidarSensor(LidarParams(range_noise_m=0.0, dropout_prob=0.0, mount_x_m=mount_x), pw[:, 0], pw[:, 1],
                       radius, height)


def _scan(sensor, t, x, y=0.0, yaw=0.0):
    p = sensor.params
    return LaserScan(header=Header(t, "laser"), angle_min=p.angle_min, angle_increment=p.angle_increment,
                     range_min=p.range_min, range_max=p.range_max, ranges=sensor.true_ranges(x, y, yaw))


def _evidence(sensor, pose, rows=((ROW_Y, 0.0), (-ROW_Y, 0.0)), params=ON):
    sc = _scan(sensor, 0.0, *pose)
    left, right = row_lines_odom(rows[0], rows[1], pose)
    return scan_evidence(0.0, sc.ranges, sc.angle_min, sc.angle_increment, sc.range_min, sc.range_max, pose,
                         sensor.params.mount_x_m, left, right, params)


def _square(cx, cy, h=0.03):
    return geometry.rectangles(cx - h, cx + h, cy - h, cy + h)


# in the field's local frame: on the weed | free corridor ground | beyond the left row | beyond max_range_m
PROBES = [WEED, (1.2, -0.2), (1.2, 0.6), (4.0, 0.05)]
EXPECTED = [SUPPORTED, CONTRADICTED, NEUTRAL, NEUTRAL]


def test_corridor_and_candidates_of_a_scan():
    left, right = (np.array([0.0, 1.0]), ROW_Y), (np.array([0.0, 1.0]), -ROW_Y)
    pts = np.array([[1.0, 0.0], [1.0, 0.33], [1.0, 0.29], [1.0, -0.5]])
    assert in_corridor(pts, left, right, 0.08).tolist() == [True, False, True, False]
    ev = _evidence(_field(), (0.0, 0.0, 0.0))
    # the rows' returns are not candidates; the weed's are, on its near side
    assert len(ev.candidates) >= 1
    assert np.all(np.hypot(ev.candidates[:, 0] - WEED[0], ev.candidates[:, 1] - WEED[1]) < 0.03)


def test_weed_evidence_supported_contradicted_neutral():
    ev = _evidence(_field(), (0.0, 0.0, 0.0))
    fps = np.concatenate([_square(*p) for p in PROBES] + [np.full((1, 4, 2), np.nan)])
    assert weed_evidence(fps, [ev], ON).tolist() == EXPECTED + [NEUTRAL]  # the last: unplaceable
    assert weed_evidence(fps, [], ON).tolist() == [NEUTRAL] * 5
    # a weed shorter than the scan plane is invisible: "contradicted" - the penalty's price
    low = _evidence(_field(weed_height=0.1), (0.0, 0.0, 0.0))
    assert weed_evidence(_square(*WEED), [low], ON).tolist() == [CONTRADICTED]
    # a return within the rice margin of a remembered rice box supports nothing
    rice = _square(*WEED, 0.03)  # a rice box on the same plant (the detector's class confusion)
    assert weed_evidence(_square(*WEED), [ev], ON, rice=rice, rice_margin_m=0.05).tolist() != [SUPPORTED]


@pytest.mark.parametrize("world, mount_x, heading", [
    ((10.0, -4.0, 0.7), 0.0, 0.0),  # the whole field elsewhere in odom, turned
    ((-3.0, 2.0, -2.5), 0.35, 0.0),  # and a LiDAR ahead of base_link
    ((5.0, 5.0, 1.2), 0.2, 0.25),  # and the vehicle turned 0.25 rad against the rows
])
def test_evidence_is_the_same_wherever_the_field_and_the_lidar_are(world, mount_x, heading):
    """Frames: the field in odom at ``world``, the vehicle at the field's origin with its heading turned by
    ``heading`` against the rows, so that in base_link the rows run at angle -heading."""
    sensor = _field(world=world, mount_x=mount_x)
    pose = (world[0], world[1], world[2] + heading)
    ev = _evidence(sensor, pose, rows=((ROW_Y, -heading), (-ROW_Y, -heading)))
    fps = geometry.transform(np.concatenate([_square(*p) for p in PROBES]), *world)
    assert weed_evidence(fps, [ev], ON).tolist() == EXPECTED


def test_unusable_scans_are_named():
    ok = (1080, -2.3, 0.004, 0.05, 8.0)
    assert scan_problem(*ok) is None
    assert "2 beams" in scan_problem(1, *ok[1:])
    assert "angle_increment" in scan_problem(1080, -2.3, 0.0, 0.05, 8.0)
    assert "angle_increment" in scan_problem(1080, -2.3, -0.004, 0.05, 8.0)
    assert "full turn" in scan_problem(1080, -2.3, 0.01, 0.05, 8.0)
    assert "range" in scan_problem(1080, -2.3, 0.004, 0.05, 0.01)
    # returns outside [range_min, range_max] are neither returns nor free space
    r = np.full(1080, np.inf)
    r[540] = -1.2  # straight ahead, behind the sensor if it were read as a range
    r[541] = 0.01  # below range_min
    left, right = row_lines_odom((ROW_Y, 0.0), (-ROW_Y, 0.0), (0.0, 0.0, 0.0))
    ev = scan_evidence(0.0, r, -math.radians(135), math.radians(270) / 1079, 0.05, 2.0, (0.0, 0.0, 0.0), 0.0,
                       left, right, ON)
    assert len(ev.candidates) == 0 and ev.free[540] == 0 and ev.free[541] == 0 and ev.free[0] == 2.0


def test_fused_scores_stay_in_range_and_params_are_checked():
    s = fuse_weed_scores(np.array([0.9, 0.2, 0.5]), np.array([SUPPORTED, CONTRADICTED, NEUTRAL]), ON)
    assert s.tolist() == pytest.approx([1.0, 0.0, 0.5])
    assert not LidarEvidenceParams().enabled and ON.enabled
    with pytest.raises(ConfigError, match="penalty"):
        LidarEvidenceParams(penalty=1.5).validate()
    with pytest.raises(ConfigError, match="boost"):
        LidarEvidenceParams(boost=0.6).validate()


# ------------------------------------------------------------------------------------------ the node

CAM = CameraParams()
BOOM = BoomParams(nozzle_count=8, nozzle_spacing_m=0.1)
_VIEW = GroundCamera(CAM).image_footprint()
NEAR, FAR = _VIEW[:, 0].min() + 0.02, _VIEW[:, 0].max() - 0.02  # items this far inside the view: whole boxes


def _rows(t):
    return CropRowState(header=Header(t, "base_link"), left=RowLine(distance=ROW_Y, tracked=True, detected=True),
                        right=RowLine(distance=-ROW_Y, tracked=True, detected=True), row_width=2 * ROW_Y,
                        confidence=1.0, lost=False)


def _frame(t, x, items):
    """items: ((x, y) in odom, label, score); the vehicle at (x, 0) looking +x."""
    return ground_detections(t, CAM, [((gx - x, gy), label, score) for (gx, gy), label, score in items])


def _drive(evidence: LidarEvidenceParams, items, weed_height=0.3, t_end=3.0, speed=0.5, row_lag=0.0,
           scan_lag=0.0, bad_scans=False):
    params = SprayNodeParams(boom=BOOM, discrimination=DiscriminationParams(rice_margin_m=0.03),
                             lidar_evidence=evidence)
    node = SprayNode(params, CAM)
    rec = Recorder()
    node.attach(rec)
    sensor = _field(weed_height)
    opened = []
    for i in range(int(t_end * 100) + 1):
        t = i / 100.0
        x = speed * t
        rec.t = t
        rec.feed(topics.LOCAL_ODOM, local_pose(t, x, v=speed))
        if i % 10 == 0:
            rec.feed(topics.CROP_ROW_STATE, _rows(t - row_lag))
            if bad_scans:
                rec.feed(topics.SCAN, LaserScan(header=Header(t, "laser"), angle_increment=0.01, range_max=8.0,
                                                ranges=np.zeros(0)))
            ts = t - scan_lag
            if ts >= 0:
                rec.feed(topics.SCAN, _scan(sensor, ts, speed * ts))
            seen = [it for it in items if NEAR < it[0][0] - x < FAR]
            rec.feed(topics.DETECTIONS, _frame(t, x, seen))
        if i % 5 == 0:
            node.on_timer()
            opened.append(np.array(rec.last(topics.SPRAY_COMMAND).nozzle_open))
    assert not node.frames_dropped, node.frames_dropped  # every frame well-formed: no veto from elsewhere
    return node, any(o.any() for o in opened)


def test_off_by_default_and_no_scan_subscription():
    node, sprayed = _drive(LidarEvidenceParams(), [(WEED, 2, 0.45)])
    assert not sprayed and node.evidence_counts == {"supported": 0, "contradicted": 0, "neutral": 0}
    assert topics.SCAN not in {s[0] for s in node.subscriptions}


def test_supported_weed_below_the_gate_is_boosted_over_it():
    node, sprayed = _drive(LidarEvidenceParams(boost=0.2), [(WEED, 2, 0.45)])
    assert sprayed and node.evidence_counts["supported"] > 0


def test_contradicted_weed_is_downweighted_below_the_gate():
    assert _drive(LidarEvidenceParams(), [(WEED, 2, 0.7)], weed_height=0.1)[1]  # sprayed without the term
    node, sprayed = _drive(LidarEvidenceParams(penalty=0.3), [(WEED, 2, 0.7)], weed_height=0.1)
    assert not sprayed and node.evidence_counts["contradicted"] > 0


def test_lidar_support_never_lifts_the_rice_veto():
    # rice right next to a weed that the LiDAR supports: the veto still closes the nozzle
    node, sprayed = _drive(ON, [(WEED, 2, 0.45), ((WEED[0], WEED[1] + 0.04), 1, 0.06)])
    assert not sprayed and node.evidence_counts["supported"] > 0


def test_scans_need_a_fresh_row_state_and_must_be_near_the_frame():
    # rows 0.3 s older than the scans: no scan is kept, nothing is boosted
    node, sprayed = _drive(LidarEvidenceParams(boost=0.2), [(WEED, 2, 0.45)], row_lag=0.3)
    assert not sprayed and node.evidence_counts["supported"] == 0
    assert node.scans_dropped.get("row state too old or too new", 0) > 0
    # scans 0.7 s older than the frames (window 0.5 s) give no evidence either
    node, sprayed = _drive(LidarEvidenceParams(boost=0.2), [(WEED, 2, 0.45)], scan_lag=0.7)
    assert not sprayed and node.evidence_counts["supported"] == 0


def test_bad_scans_are_counted_and_change_nothing():
    node, sprayed = _drive(LidarEvidenceParams(boost=0.2), [(WEED, 2, 0.45)], bad_scans=True)
    assert sprayed  # the good scans still count
    assert node.scans_dropped.get("fewer than 2 beams", 0) > 0
    # a scan whose ranges are not numbers at all: dropped and counted, the node goes on
    node.on_scan(LaserScan(header=Header(3.0, "laser"), angle_increment=0.01, range_max=8.0, ranges=["x", "y"]))
    assert node.scans_dropped.get("malformed scan", 0) == 1


def test_failing_evidence_leaves_scores_and_rice_in_place(monkeypatch):
    import agrinav.nodes.spray as spray_mod

    def boom(*a, **k):
        raise RuntimeError("broken")

    monkeypatch.setattr(spray_mod, "weed_evidence", boom)
    node, sprayed = _drive(LidarEvidenceParams(boost=0.2), [(WEED, 2, 0.7), ((1.0, -0.2), 1, 0.3)], t_end=1.0)
    assert node.evidence_counts.get("failed", 0) > 0 and node.frames_used > 0
    assert len(node.map.det.rice()) > 0  # the frames' rice still reached the map


def test_verdicts_are_matched_to_the_plant_they_were_on():
    from types import SimpleNamespace

    from agrinav.simjob import _evidence_by_truth

    field = SimpleNamespace(plants_x=np.array([1.0, 2.0, 3.0]), plants_y=np.zeros(3), kind=np.array([1, 1, 0]),
                            height=np.array([0.3, 0.1, 0.45]))
    # the vehicle at x = 0.5 t, heading 0: a box centre at base_link (1.0 - 0.5 t, 0) is on plant 0, ...
    series = {"pose.t": np.array([0.0, 10.0]), "truth.x": np.array([0.0, 5.0]), "truth.y": np.zeros(2),
              "truth.yaw": np.zeros(2)}
    log = [(0.0, 1.0, 0.0, SUPPORTED), (2.0, 1.0, 0.02, CONTRADICTED), (2.0, 2.0, 0.0, NEUTRAL),
           (0.0, 5.0, 1.0, CONTRADICTED)]
    out = _evidence_by_truth(log, field, series, 0.2)
    assert out == {"supported": {"weed above the scan plane": 1}, "contradicted": {"weed below the scan plane": 1,
                                                                                     "no plant": 1},
                   "neutral": {"rice": 1}}
