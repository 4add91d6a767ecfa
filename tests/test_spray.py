"""The spraying path: ground geometry, camera projection, discrimination + rice veto, and the two nodes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agrinav.fusion.camera import CameraParams, GroundCamera
from agrinav.msgs import Header, Image, Odometry, quaternion_from_yaw, topics
from agrinav.config import ConfigError
from agrinav.nodes.spray import LOCALIZATION_INVALID, PERCEPTION_STALE, REVERSING, SprayNode, SprayNodeParams
from agrinav.nodes.weed_detection import WeedDetectionNode
from agrinav.runtime.node import Recorder
from agrinav.spray import geometry
from agrinav.spray.boom import BoomParams, nozzle_footprints, nozzle_offsets
from agrinav.spray.discrimination import (NO_WEED, SPRAY, UNOBSERVED, VETO, DiscriminationParams, GroundDetections,
                                          rice_veto, sort_boxes, spray_command)
from agrinav.spray.ground_map import GroundMap, GroundMapParams
from messages import ground_detections, local_pose

R = geometry.rectangles


# ------------------------------------------------------------------------------------------ geometry


def test_overlaps_separating_axes_and_margin():
    a = R(0, 1, 0, 1)
    b = R([1.05, 0.5, 2.0, -1.0], [2.0, 0.6, 3.0, -0.01], [0.0, 0.5, 2.0, 0.0], [1.0, 0.6, 3.0, 1.0])
    assert geometry.overlaps(a, b, 0.0).tolist() == [[False, True, False, False]]
    assert geometry.overlaps(a, b, 0.1).tolist() == [[True, True, False, True]]
    # a diamond off the square's corner: apart only along the diagonal axis (the diamond's edge normal)
    square = np.array([[[1.35, 1.35], [1.85, 1.35], [1.85, 1.85], [1.35, 1.85]]])
    rot = geometry.transform(square - 1.6, 1.3, 1.3, math.pi / 4)  # a diamond centred at (1.3, 1.3)
    assert rot[..., 0].min() < 1.0 and rot[..., 1].min() < 1.0  # the x and y projections overlap ...
    assert not geometry.overlaps(a, rot, 0.0)[0, 0]  # ... only the diamond's edge normal separates them
    assert geometry.overlaps(a, rot, 0.2)[0, 0]  # gap 0.6 / sqrt(2) - 0.354 = 0.07
    assert geometry.overlaps(a, rot + np.array([-0.2, -0.2]), 0.0)[0, 0]


def test_nan_quadrilateral_overlaps_everything_and_contains_nothing():
    nan = np.full((1, 4, 2), np.nan)
    far = R(100, 101, 100, 101)
    assert geometry.overlaps(far, nan).all() and geometry.overlaps(nan, far).all()
    assert not geometry.contains(nan, far).any() and not geometry.contains(far, nan).any()



def _sat_pair(p: np.ndarray, q: np.ndarray, margin: float) -> bool:
    """Reference: one pair of convex quadrilaterals, separating-axis test written out axis by axis."""
    if not (np.isfinite(p).all() and np.isfinite(q).all()):
        return True
    axes = [np.array([1.0, 0.0]), np.array([0.0, 1.0])]
    for poly in (p, q):
        for k in range(4):
            e = poly[(k + 1) % 4] - poly[k]
            n = np.array([-e[1], e[0]])
            if np.hypot(*n) > 0:
                axes.append(n / np.hypot(*n))
    for n in axes:
        sp, sq = p @ n, q @ n
        if max(sq.min() - sp.max(), sp.min() - sq.max()) > margin:
            return False
    return True


def test_overlaps_matches_the_pairwise_separating_axis_test():
    rng = np.random.default_rng(7)
    centres = rng.uniform(-1.5, 1.5, (90, 2))
    half = rng.uniform(0.02, 0.4, (90, 2))
    quads = R(centres[:, 0] - half[:, 0], centres[:, 0] + half[:, 0],
              centres[:, 1] - half[:, 1], centres[:, 1] + half[:, 1])
    quads = np.stack([geometry.transform(q - c, c[0], c[1], yaw) for q, c, yaw in
                      zip(quads, centres, rng.uniform(-np.pi, np.pi, 90))])
    quads[:60] += rng.normal(0.0, 0.03, (60, 4, 2))  # general convex-ish quadrilaterals, not only rectangles
    quads[5, 2] = np.nan
    quads[11, 0, 1] = np.inf
    quads[40, 3, 0] = -np.inf  # non-finite quadrilaterals on both sides
    quads[50] = quads[50, :1]  # degenerate: all four corners on one point
    quads[55, 2:] = quads[55, 1]  # degenerate: a segment
    a, b = quads[:30], quads[30:]
    for margin in (0.0, 0.05, 0.3):
        got = geometry.overlaps(a, b, margin)
        want = np.array([[_sat_pair(p, q, margin) for q in b] for p in a])
        assert got.shape == (30, 60)
        assert (got == want).all(), f"margin {margin}: {np.argwhere(got != want)[:5].tolist()}"
        assert 0 < want.sum() < want.size  # both outcomes occur

def test_contains_either_orientation():
    outer = R(0, 2, 0, 2)
    inner = R([0.5, 1.5], [1.0, 2.5], [0.5, 0.5], [1.0, 1.0])
    assert geometry.contains(outer, inner).tolist() == [[True, False]]
    assert geometry.contains(outer[:, ::-1], inner).tolist() == [[True, False]]  # clockwise outer


# ------------------------------------------------------------------------------------------ camera


def test_nadir_camera_axes_and_round_trip():
    cam = GroundCamera(CameraParams(width=400, height=300, hfov_deg=60, x_m=1.0, y_m=0.2, z_m=1.5, pitch_deg=90))
    centre = cam.pixel_to_ground(np.array([[200.0, 150.0]]))[0]
    assert centre == pytest.approx([1.0, 0.2])
    left, top = cam.pixel_to_ground(np.array([[0.0, 150.0], [200.0, 0.0]]))
    assert left[1] > 0.2 and left[1] - 0.2 == pytest.approx(1.5 * math.tan(math.radians(30)))  # image left = +y
    assert top[0] > 1.0  # image top = forward
    uv = np.array([[13.0, 17.0], [390.0, 280.0]])
    assert cam.ground_to_pixel(cam.pixel_to_ground(uv)) == pytest.approx(uv)


def test_oblique_camera_rays_above_horizon_miss_the_ground():
    cam = GroundCamera(CameraParams(width=200, height=200, hfov_deg=90, z_m=1.0, pitch_deg=20))
    g = cam.pixel_to_ground(np.array([[100.0, 0.0], [100.0, 199.0]]))
    assert np.isnan(g[0]).all()  # 45 deg above the axis, 25 deg above the horizon
    assert np.isfinite(g[1]).all() and g[1, 0] > 0
    assert np.isnan(cam.image_footprint()).any()


def test_camera_from_camera_info():
    from agrinav.msgs import CameraInfo

    info = CameraInfo(width=640, height=480, k=np.array([500.0, 0, 320, 0, 500, 240, 0, 0, 1]))
    cam = GroundCamera.from_camera_info(info, CameraParams(x_m=0.5, z_m=1.0))
    assert cam.fx == 500 and cam.cy == 240
    assert cam.pixel_to_ground(np.array([[320.0, 240.0]]))[0] == pytest.approx([0.5, 0.0])


# ------------------------------------------------------------------------------------------ boom + discrimination


def test_boom_layout_and_lead():
    p = BoomParams(nozzle_count=4, nozzle_spacing_m=0.2, x_m=0.5, footprint_length_m=0.1, valve_delay_s=0.1,
                   rate_hz=10.0)
    assert nozzle_offsets(p).tolist() == pytest.approx([0.3, 0.1, -0.1, -0.3])
    fp = nozzle_footprints(p, speed_mps=1.0)  # T = 0.1 s delay + 0.1 s until the next command
    assert fp[:, :, 0].min() == pytest.approx(0.45) and fp[:, :, 0].max() == pytest.approx(0.75)
    fp = nozzle_footprints(p, speed_mps=1.0, pose_age_s=0.05)
    assert fp[:, :, 0].max() == pytest.approx(0.80)
    back = nozzle_footprints(p, speed_mps=-1.0)  # reversing: stretched backwards instead
    assert back[:, :, 0].min() == pytest.approx(0.25) and back[:, :, 0].max() == pytest.approx(0.55)
    turn = nozzle_footprints(p, yaw_rate_rps=0.5)  # outer nozzles sweep 0.5 * 0.3 * 0.2 = 0.03 m each way
    assert turn[0, :, 0].min() == pytest.approx(0.42) and turn[0, :, 0].max() == pytest.approx(0.58)
    assert turn[1, :, 0].max() == pytest.approx(0.56)


def _scene():
    nozzles = R(0.0, 0.1, [0.0, 0.1, 0.2, 0.3], [0.1, 0.2, 0.3, 0.4])
    observed = R(-1, 1, -0.1, 0.35)  # nozzle 3 sticks out of the camera's view
    det = GroundDetections(np.concatenate([R(0.02, 0.08, 0.02, 0.08), R(0.02, 0.08, 0.12, 0.18),
                                           R(0.02, 0.08, 0.32, 0.38), R(0.0, 0.1, 0.225, 0.28)]),
                           np.array([2, 2, 2, 1]), np.array([0.9, 0.3, 0.9, 0.05]))
    return nozzles, observed, det


def test_spray_command_rules():
    nozzles, observed, det = _scene()
    opened, reasons = spray_command(nozzles, observed, det, DiscriminationParams(weed_gate=0.5, rice_margin_m=0.0))
    # 0: weed 0.9 -> spray; 1: weed 0.3 below the gate; 2: only a (low-score) rice; 3: unobserved
    assert opened.tolist() == [True, False, False, False]
    assert reasons == [SPRAY, NO_WEED, NO_WEED, UNOBSERVED]
    opened, reasons = spray_command(nozzles, observed, det, DiscriminationParams(weed_gate=0.2, rice_margin_m=0.0))
    assert opened.tolist() == [True, True, False, False]
    # a rice plant at score 0.05 still vetoes the nozzle next to it once the margin reaches it
    opened, reasons = spray_command(nozzles, observed, det, DiscriminationParams(weed_gate=0.2, rice_margin_m=0.06))
    assert opened.tolist() == [True, False, False, False] and reasons[1] == VETO


def test_rice_veto_only_closes():
    nozzles = R(0, 0.1, [0.0, 0.1], [0.1, 0.2])
    rice = R(0.0, 0.1, 0.15, 0.16)
    out, reasons = rice_veto(nozzles, np.array([False, True]), [NO_WEED, SPRAY], rice, 0.0)
    assert out.tolist() == [False, False] and reasons == [NO_WEED, VETO]
    out, _ = rice_veto(nozzles, np.array([False, False]), [NO_WEED, NO_WEED], np.zeros((0, 4, 2)), 0.0)
    assert not out.any()
    with pytest.raises(ValueError):
        rice_veto(nozzles, np.array([True]), [SPRAY], rice, 0.0)


def _rect_distance(a, b) -> float:
    """Exact distance between two axis-aligned rectangles given as quads."""
    ax0, ay0, ax1, ay1 = a[:, 0].min(), a[:, 1].min(), a[:, 0].max(), a[:, 1].max()
    bx0, by0, bx1, by1 = b[:, 0].min(), b[:, 1].min(), b[:, 0].max(), b[:, 1].max()
    dx = max(0.0, bx0 - ax1, ax0 - bx1)
    dy = max(0.0, by0 - ay1, ay0 - by1)
    return math.hypot(dx, dy)


def test_no_open_nozzle_ever_comes_near_rice_random_scenes():
    rng = np.random.default_rng(7)
    params = DiscriminationParams(weed_gate=0.3, rice_margin_m=0.04)
    opened_any = 0
    for _ in range(200):
        nozzles = nozzle_footprints(BoomParams(nozzle_count=12), speed_mps=rng.uniform(0, 2))
        n = rng.integers(0, 12)
        c = rng.uniform([-0.3, -0.7], [0.3, 0.7], size=(n, 2))
        h = rng.uniform(0.01, 0.08, size=(n, 2))
        fp = R(c[:, 0] - h[:, 0], c[:, 0] + h[:, 0], c[:, 1] - h[:, 1], c[:, 1] + h[:, 1]) if n else np.zeros((0, 4, 2))
        det = GroundDetections(fp, rng.integers(1, 3, size=n), rng.uniform(0, 1, size=n))
        # the code sees the scene under a random rigid motion; distances are checked in the original frame
        pose = (rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-np.pi, np.pi))
        moved = GroundDetections(geometry.transform(fp, *pose), det.labels, det.scores)
        opened, reasons = spray_command(geometry.transform(nozzles, *pose), geometry.transform(R(-1, 1, -1, 1), *pose),
                                        moved, params)
        opened_any += int(opened.sum())
        for k in np.flatnonzero(opened):
            assert reasons[k] == SPRAY
            for r in det.rice():
                assert _rect_distance(nozzles[k], r) > params.rice_margin_m
    assert opened_any > 50  # the test exercised open valves, not only closed ones


def test_sort_boxes_reads_rice_first_and_names_problems():
    boxes = np.array([[0, 0, 10, 10], [20, 20, 30, 30], [40, 40, 50, 50]], float)
    fb = sort_boxes(boxes, [[("2", 0.9)], [("2", 0.55), ("1", 0.45)], [("1", 0.06)]], 100, 100)
    assert fb.problem is None
    assert fb.rice.tolist() == [False, True, True]  # a rice hypothesis outweighs a higher weed one
    assert fb.weed_score.tolist() == pytest.approx([0.9, 0.0, 0.0])
    fb = sort_boxes(boxes, [[("2", 0.9)], [("7", 0.9)], [("1", 0.5)]], 100, 100)
    assert "unknown class" in fb.problem and fb.rice.tolist() == [False, True, True]  # unknown: veto only
    assert "score" in sort_boxes(boxes, [[("2", 1.5)], [("1", 0.5)], [("1", 0.5)]], 100, 100).problem
    assert "score" in sort_boxes(boxes, [[("2", float("nan"))], [], [("1", 0.5)]], 100, 100).problem
    assert "without a class" in sort_boxes(boxes, [[("2", 0.5)], [], [("1", 0.5)]], 100, 100).problem
    out = sort_boxes(np.array([[90, 90, 130, 120]], float), [[("1", 0.5)]], 100, 100)
    assert "outside the image" in out.problem and out.boxes[0].tolist() == [90, 90, 100, 100]  # clipped, kept
    nan = sort_boxes(np.array([[np.nan, 0, 1, 1]]), [[("2", 0.5)]], 100, 100)
    assert "non-finite" in nan.problem and np.isnan(nan.boxes).all()


def test_grow_offsets_every_edge():
    q = geometry.transform(R(0, 1, 0, 2), 3.0, -1.0, 0.7)  # a rotated rectangle
    g = geometry.grow(q, 0.1)
    assert geometry.contains(g, q).all() and not geometry.contains(q, g).any()
    assert geometry.overlaps(g, geometry.grow(q, 0.0), 0.0).all()
    for i in range(4):  # each grown edge lies 0.1 out from the original edge's line
        e = q[0, (i + 1) % 4] - q[0, i]
        n = np.array([e[1], -e[0]]) / np.linalg.norm(e)
        assert abs(abs(np.dot(g[0, i] - q[0, i], n)) - 0.1) < 1e-9


def test_ground_map_keeps_covered_rice_and_drops_the_future():
    gm = GroundMap(GroundMapParams(memory_s=2.0))
    view = R(-1, 1, -1, 1)[0]
    rice = GroundDetections(R(0, 0.1, 0, 0.1), np.array([1]), np.array([0.3]))
    weed = GroundDetections(R(0.2, 0.3, 0, 0.1), np.array([2]), np.array([0.9]))
    gm.add_frame(0.0, (0, 0, 0), view, rice)
    for t in np.arange(0.5, 6.0, 0.5):  # later frames of the same ground miss the rice
        gm.add_frame(float(t), (0, 0, 0), view, weed)
        gm.prune(float(t))
    assert (gm.det.labels == 1).sum() == 1  # still vetoing while the ground is observed
    gm.prune(20.0)  # no frame covers it any more
    assert len(gm.det) == 0 and len(gm.frames) == 0
    gm.add_frame(30.0, (0, 0, 0), view, rice)
    gm.prune(29.0)  # the clock went back: what is stamped later is dropped
    assert len(gm.frames) == 0 and len(gm.det) == 0
    gm.add_vetoes(1.0, (0.5, 0.0, 0.0), np.concatenate([R(0, 0.1, 0, 0.1), np.full((1, 4, 2), np.nan)]))
    assert len(gm.det) == 1 and len(gm.frames) == 0 and gm.det.footprints[0, 0, 0] == pytest.approx(0.5)


# ------------------------------------------------------------------------------------------ nodes

CAM = CameraParams(width=200, height=200, hfov_deg=70, x_m=1.0, z_m=1.0, pitch_deg=90)
BOOM = BoomParams(nozzle_count=8, nozzle_spacing_m=0.1, x_m=0.0, footprint_length_m=0.1, valve_delay_s=0.0,
                  rate_hz=20)


_pose = local_pose


def _dets(t, items):
    """items: (x, y) ground point in base_link at time t -> a 6 px box around its pixel, label, score."""
    return ground_detections(t, CAM, items)


def _drive(node_params, frames, t_end=2.0, speed=0.5, pose_ok=lambda t: True, ahead_s=0.0):
    """Drive forward at ``speed`` along +x; frames: {t: items}; returns (times, open arrays, reasons).
    ``ahead_s``: poses and frames are stamped this much after the node's clock (a sensor clock ahead)."""
    node = SprayNode(node_params, CAM)
    rec = Recorder()
    node.attach(rec)
    out = []
    for i in range(int(t_end * 100) + 1):
        t = i / 100.0
        rec.t = t
        if pose_ok(t):
            rec.feed(topics.LOCAL_ODOM, _pose(t + ahead_s, speed * (t + ahead_s)))
        if round(t * 100) in frames:
            rec.feed(topics.DETECTIONS, _dets(t + ahead_s, frames[round(t * 100)]))
        if i % 5 == 0:
            node.on_timer()
            cmd = rec.last(topics.SPRAY_COMMAND)
            out.append((t, np.array(cmd.nozzle_open), list(cmd.reasons)))
    return node, out


def _frames_every(dt, items_at, t_end=2.0):
    """A frame every ``dt`` s; ``items_at(t)`` -> detections in base_link at that time."""
    return {round(k * dt * 100): items_at(k * dt) for k in range(int(t_end / dt) + 1)}


def test_spray_node_opens_over_a_weed_when_the_boom_reaches_it():
    # a weed at odom (0.9, 0.05): seen by the camera ahead, reached by the boom (x = 0) after ~1.7 s at 0.5 m/s
    weed_world = (0.9, 0.05)
    frames = _frames_every(0.1, lambda t: [((weed_world[0] - 0.5 * t, weed_world[1]), 2, 0.9)]
                           if abs(weed_world[0] - 0.5 * t - 1.0) < 0.55 else [])
    params = SprayNodeParams(boom=BOOM, discrimination=DiscriminationParams(rice_margin_m=0.03))
    node, out = _drive(params, frames, t_end=2.4)
    opened_at = [t for t, o, _ in out if o.any()]
    assert opened_at, "the nozzle over the weed never opened"
    assert min(opened_at) == pytest.approx(weed_world[0] / 0.5 - 0.1, abs=0.11)
    which = {int(k) for t, o, _ in out for k in np.flatnonzero(o)}
    assert which == {3}  # y = 0.05 lies under nozzle 3 (offsets 0.35 ... -0.35)
    assert node.frames_used > 5


def test_spray_node_vetoes_a_weed_next_to_rice():
    weed, rice = (0.9, 0.05), (0.9, 0.09)
    frames = _frames_every(0.1, lambda t: [((weed[0] - 0.5 * t, weed[1]), 2, 0.95),
                                           ((rice[0] - 0.5 * t, rice[1]), 1, 0.26)]
                           if abs(weed[0] - 0.5 * t - 1.0) < 0.55 else [])
    params = SprayNodeParams(boom=BOOM, discrimination=DiscriminationParams(rice_margin_m=0.03))
    _, out = _drive(params, frames, t_end=2.4)
    assert not any(o.any() for _, o, _ in out)
    assert any(VETO in r for _, _, r in out)


def test_spray_node_closes_everything_without_perception_or_localization():
    weed = (0.9, 0.05)
    items = lambda t: [((weed[0] - 0.5 * t, weed[1]), 2, 0.95)]  # noqa: E731
    params = SprayNodeParams(boom=BOOM, max_frame_age_s=0.5)
    # the camera stops at t = 1.0 s, before the boom reaches the weed
    frames = {k: v for k, v in _frames_every(0.1, items).items() if k <= 100}
    _, out = _drive(params, frames, t_end=2.4)
    assert not any(o.any() for t, o, _ in out if t > 1.0 + params.max_frame_age_s)
    assert any(r[0] == PERCEPTION_STALE for _, _, r in out)
    # localization stops at t = 1.5 s
    frames = _frames_every(0.1, items, t_end=2.4)
    _, out = _drive(params, frames, t_end=2.4, pose_ok=lambda t: t < 1.5)
    assert all(not o.any() and r[0] == LOCALIZATION_INVALID for t, o, r in out if t > 1.5 + params.max_pose_age_s)


def _node(params=None):
    node = SprayNode(params or SprayNodeParams(boom=BOOM, max_frame_age_s=0.5), CAM)
    rec = Recorder()
    node.attach(rec)
    return node, rec


def test_spray_node_drops_malformed_frames_but_keeps_their_rice():
    node, rec = _node()
    for t, x in ((0.0, 0.0), (0.1, 0.05)):
        rec.t = t
        rec.feed(topics.LOCAL_ODOM, _pose(t, x))
    rec.feed(topics.DETECTIONS, _dets(0.1, [((1.0, 0.0), 7, 0.9)]))  # unknown class id: vetoes only
    rec.feed(topics.DETECTIONS, _dets(0.1, [((1.0, 0.3), 2, 1.7), ((1.0, -0.2), 1, 0.3)]))  # bad score + rice
    assert node.frames_used == 0 and sum(node.frames_dropped.values()) == 2
    assert len(node.map.frames) == 0 and (node.map.det.labels == 1).sum() == 2 and (node.map.det.labels == 2).sum() == 0
    rec.feed(topics.DETECTIONS, _dets(5.0, [((1.0, 0.0), 2, 0.9)]))  # stamped after now
    rec.feed(topics.DETECTIONS, _dets(0.0 - 0.2, [((1.0, 0.0), 2, 0.9)]))  # before the pose history
    assert node.frames_used == 0 and sum(node.frames_dropped.values()) == 4
    rec.feed(topics.DETECTIONS, _dets(0.1, [((1.0, 0.0), 2, 0.9)]))
    assert node.frames_used == 1 and len(node.map.frames) == 1


def test_spray_node_clears_on_jumps_gaps_and_time_going_back():
    node, rec = _node()
    for t, x in ((0.0, 0.0), (0.1, 0.05)):
        rec.t = t
        rec.feed(topics.LOCAL_ODOM, _pose(t, x))
    rec.feed(topics.DETECTIONS, _dets(0.1, [((1.0, 0.0), 2, 0.9)]))
    rec.t = 0.2
    rec.feed(topics.LOCAL_ODOM, _pose(0.2, 0.6))  # 0.55 m in 0.1 s at 0.5 m/s: a jump
    assert node.map_clears == 1 and len(node.map.frames) == 0
    rec.feed(topics.DETECTIONS, _dets(0.2, [((1.0, 0.0), 2, 0.9)]))
    rec.t = 0.3
    rec.feed(topics.LOCAL_ODOM, _pose(0.3, 0.65, yaw=0.05))  # 2.9 deg in 0.1 s with yaw rate 0
    assert node.map_clears == 2
    rec.feed(topics.DETECTIONS, _dets(0.3, [((1.0, 0.0), 2, 0.9)]))
    rec.t = 1.6
    rec.feed(topics.LOCAL_ODOM, _pose(1.6, 1.3, yaw=0.05))  # a 1.3 s gap: the history is broken
    assert node.map_clears == 3
    rec.feed(topics.DETECTIONS, _dets(1.6, [((1.0, 0.0), 2, 0.9)]))
    rec.t = 1.0  # the clock went backwards
    node.on_timer()
    assert node.map_clears == 4 and not node.poses and rec.last(topics.SPRAY_COMMAND).reasons[0] == LOCALIZATION_INVALID


def test_spray_node_refuses_bad_local_poses():
    node, rec = _node()
    rec.t = 0.5
    rec.feed(topics.LOCAL_ODOM, _pose(0.4, 0.0))
    assert node.pose_valid
    bads = (_pose(0.42, float("nan")), _pose(0.44, 0.02, frame="map"), _pose(0.9, 0.0))  # NaN, wrong frame, future
    for k, bad in enumerate(bads):
        rec.feed(topics.LOCAL_ODOM, _pose(0.41 + 0.02 * k, 0.005 + 0.01 * k))
        assert node.pose_valid
        rec.feed(topics.LOCAL_ODOM, bad)
        assert not node.pose_valid
    zero_q = _pose(0.48, 0.04)
    zero_q.pose.pose.orientation.w = 0.0
    rec.feed(topics.LOCAL_ODOM, _pose(0.47, 0.035))
    assert node.pose_valid
    rec.feed(topics.LOCAL_ODOM, zero_q)
    assert not node.pose_valid
    node.on_timer()
    assert rec.last(topics.SPRAY_COMMAND).reasons == [LOCALIZATION_INVALID] * BOOM.nozzle_count



@pytest.mark.parametrize("skew", [1e-6, 0.05])
def test_spray_node_with_sensor_stamps_ahead_of_its_clock(skew):
    """Poses and frames stamped 20 ms after the node's clock: refused by default (every nozzle closed,
    localization invalid); with spray.max_clock_skew_s = 0.05 the weed is sprayed and the weed next to
    rice is still vetoed (the ground map keeps frames stamped within the tolerance)."""
    weed, rice = (0.9, 0.05), (0.9, 0.09)
    seen = lambda t: abs(weed[0] - 0.5 * t - 1.0) < 0.55  # noqa: E731
    params = SprayNodeParams(boom=BOOM, discrimination=DiscriminationParams(rice_margin_m=0.03), max_clock_skew_s=skew)
    alone = _frames_every(0.1, lambda t: [((weed[0] - 0.5 * t, weed[1]), 2, 0.9)] if seen(t) else [])
    node, out = _drive(params, alone, t_end=2.4, ahead_s=0.02)
    opened = {int(k) for _, o, _ in out for k in np.flatnonzero(o)}
    if skew < 0.02:
        assert not opened and all(r[0] == LOCALIZATION_INVALID for _, _, r in out)
        return
    assert opened == {3} and node.frames_used > 5
    pair = _frames_every(0.1, lambda t: [((weed[0] - 0.5 * t, weed[1]), 2, 0.95),
                                         ((rice[0] - 0.5 * t, rice[1]), 1, 0.26)] if seen(t) else [])
    _, out = _drive(params, pair, t_end=2.4, ahead_s=0.02)
    assert not any(o.any() for _, o, _ in out) and any(VETO in r for _, _, r in out)


def test_a_pose_refused_ahead_of_the_clock_still_blocks_frames_across_it():
    """With stamps ahead of the node's clock (tolerated skew), a refused pose's stamp is still a gap: a
    frame stamped at it is not placed across it."""
    node, rec = _node(SprayNodeParams(boom=BOOM, max_frame_age_s=0.5, max_clock_skew_s=0.05))
    for k in range(6):  # poses 30 ms ahead of the clock
        rec.t = 0.1 + 0.02 * k
        rec.feed(topics.LOCAL_ODOM, _pose(rec.t + 0.03, 0.5 * (rec.t + 0.03)))
    rec.t = 0.22
    bad = _pose(0.25, float("nan"))  # refused (non-finite), stamped ahead of the clock
    rec.feed(topics.LOCAL_ODOM, bad)
    rec.feed(topics.LOCAL_ODOM, _pose(0.27, 0.5 * 0.27))
    assert node.pose_valid
    rec.feed(topics.DETECTIONS, _dets(0.25, [((1.0, 0.0), 2, 0.9)]))
    assert node.frames_used == 0 and node.frames_dropped.get("localization invalid", 0) == 1


def test_spray_node_clock_skew_tolerance():
    """A pose stamped 5 ms ahead of the node's clock (sensor stamps from another computer) is refused by
    default and accepted with spray.max_clock_skew_s = 0.01; 20 ms ahead is refused by both."""
    for skew, ok_5ms in ((1e-6, False), (0.01, True)):
        node, rec = _node(SprayNodeParams(boom=BOOM, max_frame_age_s=0.5, max_clock_skew_s=skew))
        rec.t = 0.5
        rec.feed(topics.LOCAL_ODOM, _pose(0.4, 0.0))
        rec.feed(topics.LOCAL_ODOM, _pose(0.505, 0.05))
        assert node.pose_valid is ok_5ms
        rec.feed(topics.LOCAL_ODOM, _pose(0.41, 0.005))
        rec.feed(topics.LOCAL_ODOM, _pose(0.52, 0.06))
        assert not node.pose_valid

def test_spray_node_closes_while_reversing():
    weed = (0.2, 0.05)
    node, rec = _node(SprayNodeParams(boom=BOOM, discrimination=DiscriminationParams(rice_margin_m=0.0)))
    for i in range(60):  # reversing at 0.5 m/s from x = 1.0: the boom passes back over the weed
        t = i * 0.02
        rec.t = t
        x = 1.0 - 0.5 * t
        rec.feed(topics.LOCAL_ODOM, _pose(t, x, v=-0.5))
        rec.feed(topics.DETECTIONS, _dets(t, [((weed[0] - x, weed[1]), 2, 0.95)] if abs(weed[0] - x - 1.0) < 0.5 else []))
        node.on_timer()
        cmd = rec.last(topics.SPRAY_COMMAND)
        assert not any(cmd.nozzle_open) and cmd.reasons[0] == REVERSING


def test_boom_wider_than_the_view_is_refused():
    with pytest.raises(ConfigError, match="nozzle_count"):
        SprayNode(SprayNodeParams(boom=BoomParams(nozzle_count=14)), CAM)  # 1.4 m + margins > 1.4 m view
    with pytest.raises(ConfigError, match="horizon"):
        SprayNode(SprayNodeParams(), CameraParams(pitch_deg=20, hfov_deg=90))


def test_sim_camera_renders_plants_on_the_correct_side():
    from agrinav.sim.camera import CameraSensor
    from agrinav.sim.field import Field, FieldParams

    fld = Field.generate(FieldParams(row_count=2, row_length_m=0.1, weed_density_per_m2=0.0), seed=0)
    fld.plants_x = np.array([1.5, 1.0])  # one hill left of the vehicle, one right (base_link = map here)
    fld.plants_y = np.array([0.35, -0.30])
    for name in ("radius", "height", "kind", "row"):
        setattr(fld, name, getattr(fld, name)[:2])
    sensor = CameraSensor(fld, CameraParams(), seed=0)
    img, boxes, labels, ids = sensor.render(0, 0.0, 0.0, 0.0)
    cam = GroundCamera(CameraParams())
    fp = cam.box_footprints(boxes)
    for k, pid in enumerate(ids):
        lo, hi = fp[k, :, 1].min(), fp[k, :, 1].max()
        assert lo <= fld.plants_y[pid] <= hi  # the box projects back over the plant's base
        assert fp[k, :, 0].min() <= fld.plants_x[pid] <= fp[k, :, 0].max()
    assert sorted(ids.tolist()) == [0, 1]


def test_weed_detection_node_keeps_the_image_header_and_rejects_bad_images():
    calls = []

    def predict(img):
        calls.append(img.shape)
        return {"boxes": np.array([[1.0, 2.0, 11.0, 22.0]]), "scores": np.array([0.8]), "labels": np.array([2])}

    node = WeedDetectionNode(predict)
    rec = Recorder()
    node.attach(rec)
    img = np.zeros((32, 48, 3), np.uint8)
    rec.feed(topics.CAMERA_IMAGE, Image(header=Header(3.25, "camera"), height=32, width=48, data=img))
    msg = rec.last(topics.DETECTIONS)
    assert msg.header.stamp == 3.25 and msg.header.frame_id == "camera"
    d = msg.detections[0]
    assert d.bbox.xyxy() == pytest.approx((1.0, 2.0, 11.0, 22.0))
    assert d.results[0].class_id == "2" and d.results[0].score == pytest.approx(0.8)
    for bad in (Image(header=Header(4.0, "camera"), height=32, width=48, encoding="bgr8", data=img),
                Image(header=Header(4.0, "camera"), height=30, width=48, data=img),
                Image(header=Header(4.0, "camera"), height=32, width=48, data=img.astype(np.float32))):
        rec.feed(topics.CAMERA_IMAGE, bad)
    assert len(rec.published[topics.DETECTIONS]) == 1 and len(calls) == 1
    assert sum(node.rejected.values()) == 3
    # the class names, once, with the first image's header (vision_msgs LabelInfo)
    (info,) = rec.published[topics.LABEL_INFO]
    assert info.header.stamp == 3.25 and [(c.class_id, c.class_name) for c in info.class_map] == [(1, "rice"), (2, "weed")]



def test_weed_detection_node_refuses_an_image_of_another_size_than_the_calibration():
    """The boom projects boxes with camera.width x height's intrinsics: a camera driver sending another
    size would place every box wrong, so such a frame gives no detections (no spray), with a reason."""
    calls = []
    node = WeedDetectionNode(lambda img: calls.append(img) or {"boxes": np.zeros((0, 4)), "scores": np.zeros(0),
                                                               "labels": np.zeros(0), "num_candidates": 0},
                             image_size=(48, 32))
    rec = Recorder()
    node.attach(rec)
    rec.feed(topics.CAMERA_IMAGE, Image(header=Header(1.0, "camera"), height=32, width=48,
                                        data=np.zeros((32, 48, 3), np.uint8)))
    rec.feed(topics.CAMERA_IMAGE, Image(header=Header(2.0, "camera"), height=48, width=64,
                                        data=np.zeros((48, 64, 3), np.uint8)))
    assert len(calls) == 1 and len(rec.published[topics.DETECTIONS]) == 1
    (why,) = node.rejected
    assert "image 64 x 48 px" in why and "48 x 32 px" in why


def test_the_stack_gives_the_detector_the_camera_calibration_size():
    from agrinav import stack
    from agrinav.scenario import load_scenario

    sc = load_scenario("spec", ["camera.width=320", "camera.height=320", "detection.model=oracle"])
    assert stack.build_nodes(sc, ["camera", "weed_detection"])["weed_detection"].image_size == (320, 320)

@pytest.mark.parametrize("out, why", [
    ({"boxes": np.zeros((2, 4)), "scores": np.array([0.5]), "labels": np.array([1, 2])},
     "detector output arrays differ in length"),
    ({"boxes": np.zeros((1, 4)), "scores": np.array([0.5]), "labels": np.array([np.nan])}, "non-finite detector output"),
    ({"boxes": np.zeros((3, 4)), "scores": np.full(3, 0.1), "labels": np.ones(3), "num_candidates": 3},
     "detection cap reached"),  # reached the cap of 3
    # more candidates before NMS than the limit of 50: some were dropped unseen
    ({"boxes": np.zeros((1, 4)), "scores": np.array([0.5]), "labels": np.array([1]), "num_candidates": 51},
     "candidate limit reached"),
    ({"boxes": np.zeros((1, 4)), "scores": np.array([0.5]), "labels": np.array([1])},
     "detector output without its candidate count"),
])
def test_weed_detection_node_publishes_nothing_for_suspect_output(out, why):
    node = WeedDetectionNode(lambda img: out, max_detections=3, max_candidates=50)
    rec = Recorder()
    node.attach(rec)
    rec.feed(topics.CAMERA_IMAGE, Image(header=Header(1.0, "camera"), height=16, width=16,
                                        data=np.zeros((16, 16, 3), np.uint8)))
    assert topics.DETECTIONS not in rec.published and node.rejected == {why: 1}


def test_weed_detection_node_runs_every_candidate_through_nms():
    # frame 4 of synthetic:999 has about 4,800 (anchor, class) pairs above the node's thresholds, more than
    # the detector's default pre-NMS budget (3,000), fewer than the node's limit: a capped run would drop
    # low-score rice unseen
    import torch

    from agrinav.nodes.weed_detection import WeedDetectionParams
    from agrinav.perception.data import open_dataset
    from agrinav.perception.detect import load_detector, preprocess
    from agrinav.perception.models import BUNDLED_PATH
    from agrinav.perception.models.postprocess import DEFAULT_PRE_NMS_TOP_K

    if not BUNDLED_PATH.is_file():
        pytest.skip(f"no bundled weights at {BUNDLED_PATH}")
    img = open_dataset("synthetic:999:5").load_image(4)
    params = WeedDetectionParams()
    node = WeedDetectionNode.from_params(params)
    rec = Recorder()
    node.attach(rec)
    rec.feed(topics.CAMERA_IMAGE, Image(header=Header(1.0, "camera"), height=img.shape[0], width=img.shape[1],
                                        data=img))
    (pub,) = rec.published[topics.DETECTIONS]
    det = load_detector("bundled")
    x = torch.from_numpy(preprocess(img, det.input_size))[None]
    outs = det.raw_outputs(x)
    thr = {1: params.rice_threshold, 2: params.weed_threshold}
    pairs = int((torch.sigmoid(outs["cls_logits"][0]) > torch.tensor([thr[1], thr[2]])).sum())
    capped = det.model.postprocess(outs, score_thresholds=thr, max_detections=params.max_detections)[0]
    every = det.model.postprocess(outs, score_thresholds=thr, max_detections=params.max_detections,
                                  pre_nms_top_k=None)[0]
    assert every["num_candidates"] == capped["num_candidates"] == pairs
    assert DEFAULT_PRE_NMS_TOP_K < pairs <= params.max_candidates, "frame 4 no longer denser than the default budget"
    assert len(pub.detections) == len(every["scores"]) > len(capped["scores"])
    assert sum(d.results[0].class_id == "1" for d in pub.detections) == int((every["labels"] == 1).sum())
    # the same frame with a limit below its candidate count is refused, not published capped
    small = WeedDetectionNode.from_params(WeedDetectionParams(max_candidates=pairs - 1))
    rec2 = Recorder()
    small.attach(rec2)
    rec2.feed(topics.CAMERA_IMAGE, Image(header=Header(1.0, "camera"), height=img.shape[0], width=img.shape[1],
                                         data=img))
    assert topics.DETECTIONS not in rec2.published and small.rejected == {"candidate limit reached": 1}


def test_local_odometry_is_continuous_while_gnss_corrects_the_map_pose():
    from agrinav.geo import LocalFrame
    from agrinav.msgs import Imu, NavSatFix
    from agrinav.nodes.localization import LocalizationNode

    frame = LocalFrame(10.0, 105.7, 2.0)
    node = LocalizationNode(frame=frame)
    rec = Recorder()
    node.attach(rec)
    v = 0.5
    for k in range(0, 1000):  # 20 s of IMU at 50 Hz, odometry at 25 Hz, a fix each second 0.4 m off the track
        t = round(0.02 * k, 6)
        rec.t = t
        imu = Imu(header=Header(t, "imu_link"), orientation=quaternion_from_yaw(0.0))
        imu.orientation_covariance[:] = np.diag([1e-4] * 3).ravel()
        imu.angular_velocity_covariance[:] = np.diag([2.5e-5] * 3).ravel()
        rec.feed(topics.IMU, imu)
        if k % 2 == 0:
            od = Odometry(header=Header(t, "odom"))
            od.twist.twist.linear.x = v
            od.twist.covariance[:] = np.diag([4e-4, 4e-4, 1e-6, 1e-6, 1e-6, 1e-4]).ravel()
            rec.feed(topics.ODOM, od)
        if k % 50 == 0:
            lat, lon, alt = frame.to_geodetic(v * t + (0.4 if k >= 500 else 0.0), 0.0, 0.0)
            f = NavSatFix(header=Header(t, "gnss_link"), latitude=lat, longitude=lon, altitude=alt)
            f.position_covariance[:] = np.diag([0.01, 0.01, 0.04]).ravel()
            rec.feed(topics.FIX, f)
    local = rec.published[topics.LOCAL_ODOM]
    pose = rec.published[topics.LOCALIZATION_POSE]
    assert local[-1].header.frame_id == "odom" and len(local) == len(pose)
    lx = np.array([m.pose.pose.position.x for m in local])
    px = np.array([m.pose.pose.position.x for m in pose])
    steps_local, steps_map = np.diff(lx), np.diff(px)
    assert steps_map.max() > 0.05  # the fixes 0.4 m ahead pull the map pose forward in jumps ...
    assert steps_local.max() < 2 * v * 0.02 and steps_local.min() > -1e-9  # ... the odom pose only moves at v
    assert lx[-1] == pytest.approx(v * 0.02 * 999, rel=0.05)


def test_spray_bench_structure_and_oracle_safety(tmp_path):
    from agrinav.bench import spray as bspray

    r = bspray.bench_spray(dataset="synthetic:5:3", progress=False)
    assert r["frames"] == 3 and len(r["rows"]) == len(bspray.RICE_THRESHOLDS) * len(bspray.WEED_GATES) * len(
        bspray.MARGINS)
    for o in r["oracle"] + r["oracle_by_pitch"]:
        assert o["rice_plants_sprayed"] == 0  # true boxes: the veto never lets rice be sprayed
    # the 0.1 m pitch is the default cells' oracle at the default margin; each finer grid splits the cells
    # of the coarser one, and a cell the veto opens opens every part of it: finer nozzles free at least as much
    default = next(o for o in r["oracle"] if o["rice_margin_m"] == bspray.VETO_MARGIN_M)
    pitches = {o["pitch_m"]: o for o in r["oracle_by_pitch"]}
    assert pitches[0.1]["weeds_hit"] == default["weeds_hit"] and pitches[0.1]["rice_plants"] == default["rice_plants"]
    assert pitches[0.1]["weeds_hit"] <= pitches[0.05]["weeds_hit"] <= pitches[0.025]["weeds_hit"]
    strict = [row for row in r["rows"] if row["rice_threshold"] == 0.05 and row["rice_margin_m"] == 0.05]
    loose = [row for row in r["rows"] if row["rice_threshold"] == 0.25 and row["rice_margin_m"] == 0.0]
    for a, b in zip(strict, loose):  # same weed gate: a stricter veto never sprays more
        assert a["weed_gate"] == b["weed_gate"] and a["sprayed_fraction"] <= b["sprayed_fraction"] + 1e-12
    tw = r["rice_twins"]  # every rice box the detector returns scores >= the lowest rice threshold
    assert tw[f"twin_rice_score_at_least_{min(bspray.RICE_THRESHOLDS)}"] == tw["with_rice_box_iou_0.5"]
    bspray.write(r, tmp_path)
    assert "rice plants sprayed" in (tmp_path / "BENCH_SPRAY.md").read_text()
    assert "| 0.025 | 0 / " in (tmp_path / "BENCH_SPRAY.md").read_text()


def test_spray_bench_twin_score_summary():
    from agrinav.bench import spray as bspray

    s = bspray._twin_score_summary([0.06, 0.3, 0.12])
    assert s["twin_rice_score_median"] == pytest.approx(0.12)
    assert (s["twin_rice_score_at_least_0.05"], s["twin_rice_score_at_least_0.1"],
            s["twin_rice_score_at_least_0.25"]) == (3, 2, 1)
    empty = bspray._twin_score_summary([])
    assert empty["twin_rice_score_median"] is None and empty["twin_rice_score_at_least_0.05"] == 0
    md = bspray.spray_markdown({"machine": "m", "model": "x", "dataset": "d", "frames": 0, "cell_m": 0.1,
                                "max_range_m": 3.0, "rows": [], "oracle": [],
                                "rice_twins": {"weed_detections_above_0.5": 3, "with_rice_box_iou_0.5": 3, **s}})
    assert "median 0.120; 3 at >= 0.05, 2 at >= 0.1, 1 at >= 0.25." in md


def _node_with_poses(stamps=(0.0, 0.02, 0.04), max_pose_wait_s=0.2):
    """A boom node that has received local poses at ``stamps`` (driving at 0.5 m/s), each on time."""
    node, rec = _node(SprayNodeParams(boom=BOOM, max_frame_age_s=0.5, max_pose_wait_s=max_pose_wait_s))
    for t in stamps:
        rec.t = t
        rec.feed(topics.LOCAL_ODOM, _pose(t, 0.5 * t))
    return node, rec


def test_spray_node_holds_a_frame_until_its_pose_arrives():
    """Over DDS the image and the local pose come from different processes: a frame newer than the
    pose history waits (max_pose_wait_s) for its pose, is placed then, and is dropped if none comes."""
    node, rec = _node_with_poses()
    rec.feed(topics.DETECTIONS, _dets(0.02, []))  # an earlier frame: perception is fresh
    rec.t = 0.2
    rec.feed(topics.DETECTIONS, _dets(0.12, [((1.0, 0.0), 2, 0.9)]))  # newer than the last pose (0.04)
    assert node.frames_used == 1 and len(node.pending) == 1 and not node.frames_dropped
    assert len(node.map.frames) == 1 and (node.map.det.labels == 2).sum() == 0  # nothing of it on the map yet
    rec.feed(topics.LOCAL_ODOM, _pose(0.14, 0.07))  # the pose past the frame's stamp arrives
    assert node.frames_used == 2 and not node.pending and (node.map.det.labels == 2).sum() == 1
    # placed at the pose interpolated at its own stamp (x = 0.06 m), not at the newest pose
    np.testing.assert_allclose(node.map.frames[1], node.view + np.array([0.06, 0.0]), atol=1e-9)
    assert node.map.frame_t[1] == pytest.approx(0.12)
    # a frame whose pose never comes is dropped once it waited max_pose_wait_s
    rec.t = 0.3
    rec.feed(topics.DETECTIONS, _dets(0.25, [((1.0, 0.0), 2, 0.9)]))
    assert len(node.pending) == 1
    rec.t = 0.46
    node.on_timer()
    assert not node.pending and node.frames_dropped == {"no pose at the image stamp": 1}
    assert node.frames_used == 2


def test_spray_node_never_places_a_frame_across_a_refused_pose():
    node, rec = _node_with_poses()
    rec.t = 0.1
    rec.feed(topics.DETECTIONS, _dets(0.1, [((1.0, 0.0), 2, 0.9)]))  # waits for its pose
    assert len(node.pending) == 1
    rec.feed(topics.LOCAL_ODOM, _pose(0.06, float("nan")))  # refused: the waiting frame goes with it
    assert not node.pending and node.frames_dropped == {"localization invalid": 1}
    rec.feed(topics.DETECTIONS, _dets(0.1, [((1.0, 0.0), 2, 0.9)]))  # while refused: dropped, not queued
    assert not node.pending and node.frames_dropped == {"localization invalid": 2}
    rec.t = 0.12
    rec.feed(topics.LOCAL_ODOM, _pose(0.08, 0.04))  # valid again
    rec.feed(topics.DETECTIONS, _dets(0.05, [((1.0, 0.0), 2, 0.9)]))  # between 0.04 and 0.08: across the refusal
    assert node.frames_used == 0 and node.frames_dropped == {"localization invalid": 3}
    rec.feed(topics.DETECTIONS, _dets(0.09, [((1.0, 0.0), 2, 0.9)]))  # after the refusal: placed
    assert node.frames_used == 1


def test_spray_node_pending_frames_and_time_going_back_or_overflow():
    params = SprayNodeParams(boom=BOOM, max_frame_age_s=0.5, max_pose_wait_s=0.25)
    node, rec = _node(params)
    rec.t = 0.0
    rec.feed(topics.LOCAL_ODOM, _pose(0.0, 0.0))
    for k in range(10):  # ten frames waiting: the queue keeps 8, the two oldest are dropped and counted
        rec.t = 0.1 + 0.01 * k
        rec.feed(topics.DETECTIONS, _dets(0.1 + 0.01 * k, [((1.0, 0.0), 2, 0.9)]))
    assert len(node.pending) == 8 and node.frames_dropped == {"no pose at the image stamp": 2}
    rec.t = 0.05  # time goes backwards: everything held is forgotten
    node.on_timer()
    assert not node.pending and not node.poses and node.frames_used == 0


def test_spray_node_refusal_with_an_unusable_stamp_blocks_its_whole_interval():
    """Poses arrive 0.03 s late; one with a NaN stamp is refused at 0.075: a frame stamped between the
    last good pose and the next one must not be placed across it (its stamp says nothing)."""
    params = SprayNodeParams(boom=BOOM, max_frame_age_s=0.5, max_pose_wait_s=0.2)
    node, rec = _node(params)
    for t in (0.0, 0.02, 0.04):
        rec.t = t + 0.03
        rec.feed(topics.LOCAL_ODOM, _pose(t, 0.5 * t))
    rec.t = 0.075
    rec.feed(topics.LOCAL_ODOM, _pose(float("nan"), 0.03))
    rec.t = 0.09
    rec.feed(topics.LOCAL_ODOM, _pose(0.06, 0.03))
    rec.feed(topics.DETECTIONS, _dets(0.05, [((1.0, 0.0), 2, 0.9)]))
    assert node.frames_used == 0 and node.frames_dropped == {"localization invalid": 1}


def test_spray_node_never_extrapolates_a_frame_back_across_a_history_break():
    node, rec = _node_with_poses()
    rec.t = 0.1
    rec.feed(topics.DETECTIONS, _dets(0.1, [((1.0, 0.0), 2, 0.9)]))  # waits for the pose after 0.1
    assert len(node.pending) == 1
    rec.t = 0.12
    rec.feed(topics.LOCAL_ODOM, _pose(0.12, 1.06))  # a 1 m jump: the history restarts at 0.12
    assert node.map_clears == 1 and node.frames_used == 0
    assert node.frames_dropped == {"localization invalid": 1}  # not placed 1 m off by extrapolating back
    rec.feed(topics.DETECTIONS, _dets(0.12, [((1.0, 0.0), 2, 0.9)]))  # at the new pose itself: fine
    assert node.frames_used == 1


def test_spray_node_closes_every_nozzle_when_deciding_fails(monkeypatch):
    import agrinav.nodes.spray as S

    node, rec = _node()
    rec.t = 0.0
    rec.feed(topics.LOCAL_ODOM, _pose(0.0, 0.0))
    rec.feed(topics.DETECTIONS, _dets(0.0, []))

    def broken(*a, **k):
        raise RuntimeError("bug in the decision")

    monkeypatch.setattr(S, "spray_command", broken)
    node.on_timer()
    cmd = rec.last(topics.SPRAY_COMMAND)
    assert not any(cmd.nozzle_open) and set(cmd.reasons) == {S.NODE_ERROR}


def _late_and_out_of_order_run(rice, weed_offset, pose_latency, frame_latency, refuse_every, seed,
                               node_margin=0.05, t_end=4.0):
    """Drive past a rice plant with a weed next to it and one clear of it, poses and frames arriving late
    and out of order, every ``refuse_every``-th pose refused. -> (open nozzle-commands, the smallest
    distance of an open nozzle's landing patch to the rice plant's true footprint)."""
    rng = np.random.default_rng(seed)
    params = SprayNodeParams(boom=BOOM, discrimination=DiscriminationParams(rice_margin_m=node_margin, weed_gate=0.3),
                             max_frame_age_s=0.5)
    node, rec = _node(params)
    v = 0.5
    cam = GroundCamera(CAM)
    rice_w = np.array(rice)
    weeds_w = [rice_w + np.array(weed_offset), rice_w + np.array([0.0, 0.3])]  # one next to it, one clear
    events = []  # (arrival time, order, kind, payload)
    n_pose = int(t_end * 100)
    for i in range(n_pose + 1):  # poses at 100 Hz, each late by pose_latency (+ jitter)
        t = i / 100.0
        msg = _pose(float("nan") if refuse_every and i % refuse_every == 0 else t, v * t)
        events.append((t + pose_latency + rng.uniform(0, 0.005), len(events), "pose", msg))
    for i in range(int(t_end * 10) + 1):  # frames at 10 Hz: boxes of what is in view, true base_link positions
        t = i / 10.0
        items = []
        for (x, y), label, score in [(rice_w, 1, 0.3)] + [(w, 2, 0.9) for w in weeds_w]:
            u, vv = cam.ground_to_pixel(np.array([[x - v * t, y]]))[0]
            if 4 <= u <= CAM.width - 4 and 4 <= vv <= CAM.height - 4:
                items.append(((x - v * t, y), label, score))
        events.append((t + frame_latency + rng.uniform(0, 0.02), len(events), "frame", _dets(t, items)))
    for i in range(int(t_end * 20) + 1):  # boom commands at 20 Hz
        events.append((i / 20.0 + 1e-4, len(events), "cmd", None))
    events.sort(key=lambda e: (e[0], e[1]))
    px = cam.ground_to_pixel(np.array([[1.0, 0.0]]))[0]  # the 6 px box of _dets, on the ground
    half = np.abs(cam.pixel_to_ground(np.array([px + 3.0])) - np.array([1.0, 0.0]))[0]
    rice_fp = R(rice_w[0] - half[0], rice_w[0] + half[0], rice_w[1] - half[1], rice_w[1] + half[1])[0]
    opened, closest = 0, math.inf
    for t_arr, _, kind, msg in events:
        rec.t = t_arr
        if kind == "pose":
            rec.feed(topics.LOCAL_ODOM, msg)
        elif kind == "frame":
            rec.feed(topics.DETECTIONS, msg)
        else:
            node.on_timer()
            cmd = rec.last(topics.SPRAY_COMMAND)
            if not any(cmd.nozzle_open):
                continue
            # where the open nozzles' liquid lands, in the true frame: the node's stretched patch at the
            # pose it used (exact here: constant speed, interpolated poses)
            last = node.poses[-1]
            local = nozzle_footprints(BOOM, v, t_arr - last[0], 0.0) + np.array([v * last[0], 0.0])
            for k in np.flatnonzero(cmd.nozzle_open):
                opened += 1
                closest = min(closest, _rect_distance(local[k], rice_fp))
    return opened, closest


def test_boom_sprays_the_clear_weed_and_keeps_off_the_rice_with_late_messages():
    opened, closest = _late_and_out_of_order_run((1.2, 0.0), (0.06, 0.0), 0.03, 0.15, 0, seed=1)
    assert opened > 0 and closest > 0.05  # the clear weed is sprayed, nothing within the margin of the rice
    # the same run with no margin in the node sprays next to the rice: the check above can fail
    opened0, closest0 = _late_and_out_of_order_run((1.2, 0.0), (0.06, 0.0), 0.03, 0.15, 0, seed=1, node_margin=0.0)
    assert closest0 < 0.05


@settings(max_examples=30, deadline=None)
@given(rice=st.tuples(st.floats(0.9, 1.4), st.floats(-0.25, 0.25)),
       weed_offset=st.tuples(st.floats(-0.12, 0.12), st.floats(-0.12, 0.12)),
       pose_latency=st.sampled_from([0.0, 0.01, 0.03, 0.08]),
       frame_latency=st.floats(0.0, 0.25),
       refuse_every=st.sampled_from([0, 0, 23, 57]),
       seed=st.integers(0, 2**16))
def test_boom_never_opens_near_rice_whatever_the_delivery_order(rice, weed_offset, pose_latency, frame_latency,
                                                                refuse_every, seed):
    """The node as a whole, with poses and frames arriving late and out of order (as over DDS), some
    poses refused: no open nozzle ever comes within the rice margin of the rice plant's true footprint."""
    _, closest = _late_and_out_of_order_run(rice, weed_offset, pose_latency, frame_latency, refuse_every, seed)
    assert closest > 0.05 - 1e-6


def test_agrinav_bench_passes_its_model_to_the_detection_and_spray_benchmarks(tmp_path, monkeypatch, capsys):
    """``agrinav bench detection|spray --model M`` benchmarks M (default: the bundled model)."""
    from agrinav import cli
    from agrinav.bench import spray as bspray
    from agrinav.perception import bench as pbench

    seen = []
    monkeypatch.setattr(pbench, "bench_detection", lambda out_dir, model: seen.append(("detection", model, out_dir)))
    monkeypatch.setattr(bspray, "bench_spray", lambda model, dataset: seen.append(("spray", model, dataset)) or {})
    monkeypatch.setattr(bspray, "write", lambda r, out: None)
    monkeypatch.setattr(bspray, "spray_markdown", lambda r: "")
    assert cli.main(["bench", "detection", "--model", "bundled-accurate", "--out", str(tmp_path)]) == 0
    assert cli.main(["bench", "spray", "--quick", "--model", "my.onnx", "--out", str(tmp_path)]) == 0
    assert cli.main(["bench", "spray", "--out", str(tmp_path)]) == 0
    assert seen == [("detection", "bundled-accurate", tmp_path), ("spray", "my.onnx", "synthetic:999:20"),
                    ("spray", "bundled", "synthetic:999:200")]
    # the detection benchmark exports the weights itself: an .onnx is refused before any benchmark runs
    capsys.readouterr()
    for what in ("detection", "all"):
        assert cli.main(["bench", what, "--model", "my.onnx", "--out", str(tmp_path)]) == 2
        assert "my.onnx is an ONNX file" in capsys.readouterr().err
    assert len(seen) == 3


def test_veto_causes_sorts_the_rice_boxes_near_found_weeds():
    from agrinav.labels import RICE, WEED
    from agrinav.report.spray import veto_cause_flags, veto_causes
    from agrinav.spray.geometry import rectangles

    def sq(cx, cy, h=0.05):
        return rectangles(cx - h, cx + h, cy - h, cy + h)[0]

    # truth: weed 0 at the origin; weed 1 far away; weed 2 found only by a box at the gate (0.5: not above);
    # weed 3 found by a box below the gate; a rice plant 3 cm beside weed 0 (inside the 5 cm margin)
    gt_boxes = np.array([[0, 0, 10, 10], [50, 50, 60, 60], [70, 70, 80, 80], [90, 90, 100, 100], [20, 0, 30, 10]],
                        float)
    gt_labels = np.array([WEED, WEED, WEED, WEED, RICE])
    gt_fp = np.array([sq(0, 0), sq(5, 0), sq(9, 0), sq(12, 0), sq(0.13, 0)])
    pred_boxes = np.array([[0, 0, 10, 10], [50, 50, 60, 60], [70, 70, 80, 80], [90, 90, 100, 100],  # weed boxes
                           [0, 0, 10, 9],          # rice twin on weed 0
                           [20, 0, 30, 10],        # rice box on the rice plant
                           [20, 0, 30, 4],         # loose box on the rice plant (IoU 0.4), beside weed 1
                           [300, 300, 310, 310],   # a false rice box beside weed 1
                           [400, 400, 410, 410]],  # a false rice box 6 cm from weed 1: outside the margin
                          float)
    pred_labels = np.array([WEED, WEED, WEED, WEED, RICE, RICE, RICE, RICE, RICE])
    pred_scores = np.array([0.9, 0.8, 0.5, 0.3, 0.1, 0.6, 0.07, 0.2, 0.9])
    pred_fp = np.array([sq(0, 0), sq(5, 0), sq(9, 0), sq(12, 0), sq(0, 0), sq(0.13, 0), sq(5, -0.12), sq(5, 0.12),
                        sq(5.16, 0)])
    weeds, f = veto_cause_flags(pred_boxes, pred_labels, pred_scores, pred_fp, gt_boxes, gt_labels, gt_fp)
    assert weeds.tolist() == [0, 1, 2, 3]
    assert f["found"].tolist() == [True, True, False, False]  # the boom's gate: above 0.5
    assert f["twin"].tolist() == [True, False, False, False]
    assert f["real_rice"].tolist() == [True, False, False, False]
    assert f["loose_rice"].tolist() == [False, True, False, False]
    assert f["other"].tolist() == [False, True, False, False]
    assert f["true_rice_near"].tolist() == [True, False, False, False]
    c = veto_causes(pred_boxes, pred_labels, pred_scores, pred_fp, gt_boxes, gt_labels, gt_fp)
    assert c == {"found": 2, "near": 2, "twin": 1, "real_rice": 1, "loose_rice": 1, "other": 1, "true_rice_near": 1,
                 "cnn_only": 1}  # weed 1: only the CNN's boxes are near it
    # a box that is both a twin and on real rice counts as a twin only
    both = np.array([[0, 0, 10, 10]], float)
    _, f2 = veto_cause_flags(np.r_[pred_boxes[:1], both], np.array([WEED, RICE]), np.array([0.9, 0.3]),
                             np.array([sq(0, 0), sq(0, 0)]), np.r_[gt_boxes[:1], both], np.array([WEED, RICE]),
                             np.array([sq(0, 0), sq(0, 0)]))
    assert f2["twin"].tolist() == [True] and not f2["real_rice"].any()
    # without rice boxes nothing is near, and the true rice still is
    c3 = veto_causes(pred_boxes[:4], pred_labels[:4], pred_scores[:4], pred_fp[:4], gt_boxes, gt_labels, gt_fp)
    assert c3["found"] == 2 and c3["near"] == 0 and c3["true_rice_near"] == 1 and c3["cnn_only"] == 0


def test_a_score_that_is_not_a_number_is_a_malformed_detection_not_a_crash():
    """None, a string or a bool as a hypothesis score (another publisher's) reads as NaN, which the frame
    check refuses like a score outside [0, 1]; it used to raise TypeError out of the callback."""
    from agrinav.msgs import types as T
    from agrinav.nodes.spray import detection_hypotheses

    box = T.BoundingBox2D.from_xyxy(8, 8, 12, 12)
    for bad in (None, "0.9", True):
        msg = T.Detection2DArray(T.Header(1.0, "camera"), [T.Detection2D(T.Header(1.0, "camera"),
                                                                           [T.ObjectHypothesisWithPose("2", bad)], box, "")])
        boxes, hyps = detection_hypotheses(msg)
        assert math.isnan(hyps[0][0][1])
        assert "score" in sort_boxes(boxes, hyps, 100, 100).problem


def test_the_summary_counts_only_weeds_under_the_boom_as_under_the_boom():
    """A weed hit beside the swath is not one of the weeds under the boom (the summary printed 11 of 15
    under the boom while its outcomes added up to 10 sprayed of 15)."""
    from agrinav.report.spray import sprayed_text

    sp = {"weeds_sprayed": 11, "weeds_under_boom_sprayed": 10, "weeds_under_boom": 15}
    assert sprayed_text(sp) == "10 of 15 weeds under the boom sprayed (1 more hit beside it)"
    assert sprayed_text({**sp, "weeds_sprayed": 10}) == "10 of 15 weeds under the boom sprayed"
