"""The bridge's region of interest (agrinav.fusion.roi): the corridor on the ground, and its use in the spray node."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agrinav.config import ConfigError
from agrinav.fusion import roi
from agrinav.fusion.camera import CameraParams, GroundCamera
from agrinav.msgs import CropRowState, Header, RowLine, topics
from agrinav.nodes.spray import SprayNode, SprayNodeParams
from agrinav.runtime.node import Recorder
from agrinav.spray import geometry
from agrinav.spray.boom import BoomParams
from agrinav.spray.discrimination import DiscriminationParams
from messages import ground_detections, local_pose

ROW_Y = 0.38
LEFT, RIGHT = geometry.row_line(ROW_Y, 0.0), geometry.row_line(-ROW_Y, 0.0)


def _square(cx, cy, h=0.03):
    return geometry.rectangles(cx - h, cx + h, cy - h, cy + h)


# ------------------------------------------------------------------------------------------ the core


def test_corridor_quad_of_straight_and_angled_rows():
    q = roi.corridor_quad(LEFT, RIGHT, 0.5, 1.7)
    np.testing.assert_allclose(q, [[0.5, -ROW_Y], [1.7, -ROW_Y], [1.7, ROW_Y], [0.5, ROW_Y]], atol=1e-12)
    q = roi.corridor_quad(LEFT, RIGHT, 0.5, 1.7, margin_m=0.1)
    np.testing.assert_allclose(q[:, 1], [-0.48, -0.48, 0.48, 0.48], atol=1e-12)
    # rows at 0.1 rad to the heading: y = d / cos(a) + x tan(a) on both lines
    a = 0.1
    q = roi.corridor_quad(geometry.row_line(ROW_Y, a), geometry.row_line(-ROW_Y, a), 0.0, 2.0)
    np.testing.assert_allclose(q[:, 1], [-ROW_Y / math.cos(a), -ROW_Y / math.cos(a) + 2 * math.tan(a),
                                         ROW_Y / math.cos(a) + 2 * math.tan(a), ROW_Y / math.cos(a)], atol=1e-12)


def test_no_corridor_when_the_lines_cross_run_across_or_are_not_numbers():
    # lines converging ahead: at x = 1.7 the "left" line is right of the right one
    assert roi.corridor_quad(geometry.row_line(0.1, -0.2), geometry.row_line(-0.1, 0.2), 0.5, 1.7) is None
    assert roi.corridor_quad(geometry.row_line(ROW_Y, math.radians(89.5)), RIGHT, 0.5, 1.7) is None
    assert roi.corridor_quad((np.array([np.nan, 1.0]), ROW_Y), RIGHT, 0.5, 1.7) is None
    assert roi.corridor_quad(RIGHT, LEFT, 0.5, 1.7) is None  # swapped sides
    assert roi.corridor_quad(LEFT, RIGHT, 1.7, 0.5) is None  # empty x range
    assert not roi.in_roi(_square(1.0, 0.0), None).any()


def test_weed_footprints_in_and_out_of_the_corridor():
    q = roi.corridor_quad(LEFT, RIGHT, 0.5, 1.7)
    fps = np.concatenate([_square(1.0, 0.0), _square(1.0, 0.40), _square(1.0, 0.45), _square(1.0, -0.45),
                          _square(2.0, 0.0), np.full((1, 4, 2), np.nan)])
    # inside | straddling the left row (reaches in) | beyond the left row | beyond the right row |
    # beyond the view's far edge | not on the ground: never a weed in the ROI
    assert roi.in_roi(fps, q).tolist() == [True, True, False, False, False, False]
    wide = roi.corridor_quad(LEFT, RIGHT, 0.5, 1.7, margin_m=0.1)
    assert roi.in_roi(fps, wide).tolist() == [True, True, True, True, False, False]
    assert roi.in_roi(np.zeros((0, 4, 2)), q).shape == (0,)


def test_row_lines_move_between_frames_exactly():
    rng = np.random.default_rng(3)
    for _ in range(20):
        d, a = rng.uniform(-1, 1), rng.uniform(-1, 1)
        pose_a, pose_b = rng.uniform(-3, 3, 3), rng.uniform(-3, 3, 3)
        ln = geometry.line_to_child(geometry.line_to_parent(geometry.row_line(d, a), *pose_a), *pose_b)
        # a point on the line in frame a, carried to frame b through the parent, lies on the moved line
        s = rng.uniform(-2, 2)
        n, dd = geometry.row_line(d, a)
        p_a = n * dd + s * np.array([n[1], -n[0]])
        p_parent = geometry.transform(p_a, *pose_a)
        c, si = math.cos(pose_b[2]), math.sin(pose_b[2])
        rel = p_parent - pose_b[:2]
        p_b = np.array([c * rel[0] + si * rel[1], -si * rel[0] + c * rel[1]])
        assert ln[0] @ p_b == pytest.approx(ln[1], abs=1e-9)
        assert np.hypot(*ln[0]) == pytest.approx(1.0)
    # the row state 0.05 m to the left of where the vehicle is now: the left row is 0.05 m closer
    moved = geometry.line_to_child(geometry.line_to_parent(LEFT, 0.0, 0.0, 0.0), 0.1, 0.05, 0.0)
    assert moved[1] == pytest.approx(ROW_Y - 0.05)


def test_image_share_of_the_corridor():
    cam = GroundCamera(CameraParams())
    view = cam.image_footprint()
    x0, x1 = view[:, 0].min(), view[:, 0].max()
    whole = geometry.rectangles(x0 - 1, x1 + 1, -5, 5)[0]
    assert roi.image_share(cam, whole) == pytest.approx(1.0)
    share = roi.image_share(cam, roi.corridor_quad(LEFT, RIGHT, x0, x1))
    assert 0.3 < share < 0.9  # the 0.76 m corridor in a view 1.155 m across at its near edge


def test_params_are_checked():
    with pytest.raises(ConfigError, match="margin_m"):
        roi.RoiParams(margin_m=2.0).validate()
    with pytest.raises(ConfigError, match="row_max_age_s"):
        roi.RoiParams(row_max_age_s=0.0).validate()
    assert not roi.RoiParams().enabled


# ------------------------------------------------------------------------------------------ the node

CAM = CameraParams()
BOOM = BoomParams(nozzle_count=10, nozzle_spacing_m=0.1)  # 1.0 m: wider than the 0.76 m corridor
_VIEW = GroundCamera(CAM).image_footprint()
NEAR, FAR = _VIEW[:, 0].min() + 0.02, _VIEW[:, 0].max() - 0.02  # items this far inside the view: whole boxes
IN_ROW = (1.2, 0.05)
BEYOND_LEFT = (1.2, 0.45)


def _rows(t):
    return CropRowState(header=Header(t, "base_link"), left=RowLine(distance=ROW_Y, tracked=True, detected=True),
                        right=RowLine(distance=-ROW_Y, tracked=True, detected=True), row_width=2 * ROW_Y,
                        confidence=1.0, lost=False)


def _drive(params: roi.RoiParams, items, rows=True, row_lag=0.0, t_end=3.0, speed=0.5):
    """Drive along x at ``speed``; items: ((x, y) in odom, label, score). Returns (node, nozzles ever opened)."""
    node = SprayNode(SprayNodeParams(boom=BOOM, discrimination=DiscriminationParams(rice_margin_m=0.03), roi=params),
                     CAM)
    rec = Recorder()
    node.attach(rec)
    opened = np.zeros(BOOM.nozzle_count, bool)
    for i in range(int(t_end * 100) + 1):
        t = i / 100.0
        x = speed * t
        rec.t = t
        rec.feed(topics.LOCAL_ODOM, local_pose(t, x, v=speed))
        if i % 10 == 0:
            if rows and t - row_lag >= 0:
                rec.feed(topics.CROP_ROW_STATE, _rows(t - row_lag))
            seen = [((gx - x, gy), label, score) for (gx, gy), label, score in items if NEAR < gx - x < FAR]
            rec.feed(topics.DETECTIONS, ground_detections(t, CAM, seen))
        if i % 5 == 0:
            node.on_timer()
            opened |= np.array(rec.last(topics.SPRAY_COMMAND).nozzle_open)
    assert not node.frames_dropped, node.frames_dropped  # every frame well-formed: no veto from elsewhere
    return node, opened


def test_off_by_default_sprays_beyond_the_rows():
    node, opened = _drive(roi.RoiParams(), [(BEYOND_LEFT, 2, 0.7)])
    assert opened.any() and topics.CROP_ROW_STATE not in {s[0] for s in node.subscriptions}


def test_weeds_beyond_the_rows_are_dropped_and_those_between_kept():
    node, opened = _drive(roi.RoiParams(enabled=True), [(BEYOND_LEFT, 2, 0.7)])
    assert not opened.any()
    assert node.roi_counts["weeds_outside"] > 0 and node.roi_counts["weeds_kept"] == 0
    node, opened = _drive(roi.RoiParams(enabled=True), [(IN_ROW, 2, 0.7)])
    assert opened.any() and node.roi_counts["weeds_kept"] > 0 and node.roi_counts["weeds_outside"] == 0
    # widened by 0.1 m, the corridor reaches the weed beyond the left row again
    node, opened = _drive(roi.RoiParams(enabled=True, margin_m=0.1), [(BEYOND_LEFT, 2, 0.7)])
    assert opened.any()


def test_without_a_usable_corridor_no_weed_counts_but_rice_still_vetoes():
    for kwargs in ({"rows": False}, {"row_lag": 0.8}):  # no row state at all | one older than row_max_age_s
        node, opened = _drive(roi.RoiParams(enabled=True), [(IN_ROW, 2, 0.7), ((1.2, -0.25), 1, 0.3)], **kwargs)
        assert not opened.any(), kwargs
        assert node.roi_counts["frames_without_corridor"] > 0 and node.roi_counts["weeds_kept"] == 0
        assert len(node.map.det.rice()) > 0  # the ROI never drops rice: it still reaches the veto
        assert node.frames_used > 0  # and the frames' ground still counts as observed


def test_the_roi_never_lifts_the_rice_veto():
    # rice beside a corridor weed: the weed is in the ROI, the veto still closes its nozzle
    _, opened_alone = _drive(roi.RoiParams(enabled=True), [(IN_ROW, 2, 0.7)])
    _, opened = _drive(roi.RoiParams(enabled=True), [(IN_ROW, 2, 0.7), ((IN_ROW[0], IN_ROW[1] + 0.04), 1, 0.06)])
    assert opened_alone.any() and not opened.any()


def test_rice_beyond_the_rows_still_vetoes_a_weed_the_roi_keeps():
    # a weed straddling the left row line (kept) and rice just beyond the row (outside the corridor)
    _, alone = _drive(roi.RoiParams(enabled=True), [((1.2, 0.39), 2, 0.7)])
    node, opened = _drive(roi.RoiParams(enabled=True), [((1.2, 0.39), 2, 0.7), ((1.2, 0.42), 1, 0.3)])
    assert alone.any() and not opened.any()
    assert node.roi_counts["weeds_kept"] > 0


def test_the_roi_keeps_every_rice_box():
    items = [(IN_ROW, 2, 0.7), ((1.2, 0.42), 1, 0.3), ((1.2, -0.25), 1, 0.3), ((1.4, -0.5), 1, 0.3)]
    off, _ = _drive(roi.RoiParams(), items)
    for kwargs in ({}, {"rows": False}):
        on, _ = _drive(roi.RoiParams(enabled=True), items, **kwargs)
        assert len(on.map.det.rice()) == len(off.map.det.rice()) > 0, kwargs


def _still_node(poses, rows_t=0.0):
    node = SprayNode(SprayNodeParams(boom=BOOM, roi=roi.RoiParams(enabled=True)), CAM)
    node.poses.extend(poses)
    node.pose_valid = True
    node.rows = _rows(rows_t)
    return node


def test_row_lines_are_moved_from_their_stamp_to_the_frames():
    # drifting left at 0.1 m/s: at t = 0.4 the vehicle is 0.04 m left of where the rows were measured,
    # so in its base_link the left row is at 0.34 m and the right one at -0.42 m
    node = _still_node([(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.1, 0.0, 0.0, 0.0)])
    pose = node.pose_at(0.4)
    fps = np.concatenate([_square(1.2, 0.36, 0.01), _square(1.2, -0.40, 0.01)])
    assert node._roi_keep(0.4, pose, fps, np.array([False, False])).tolist() == [False, True]
    # turned by 0.1 rad left since the rows were measured: the rows now run at -0.1 rad in base_link,
    # so 1.2 m ahead they are 0.12 m further right
    node = _still_node([(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.2, 0.0, 0.2)])
    pose = node.pose_at(0.5)
    off = 1.2 * math.tan(0.1)
    fps = np.concatenate([_square(1.2, ROW_Y - off + 0.02, 0.01), _square(1.2, -ROW_Y - off + 0.02, 0.01)])
    assert node._roi_keep(0.5, pose, fps, np.array([False, False])).tolist() == [False, True]
    # a refused pose between the rows' stamp and the frame's: no corridor, no weed
    node = _still_node([(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0, 0.0, 0.0)])
    node.refusals.append((0.0, 0.0))
    keep = node._roi_keep(0.5, node.pose_at(0.5), _square(1.2, 0.0, 0.01), np.array([False]))
    assert keep.tolist() == [False] and node.roi_counts["frames_without_corridor"] == 1


def test_a_failing_roi_keeps_the_frames_rice_and_drops_its_weeds(monkeypatch):
    def broken(*a, **k):
        raise RuntimeError("broken")

    monkeypatch.setattr(roi, "corridor_quad", broken)
    node, opened = _drive(roi.RoiParams(enabled=True), [(IN_ROW, 2, 0.7), ((1.2, -0.25), 1, 0.3)])
    assert not opened.any() and node.roi_counts.get("failed", 0) > 0
    assert len(node.map.det.rice()) > 0 and node.frames_used > 0
